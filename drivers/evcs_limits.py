"""The limits of EV charging that hold whatever the transport (CAN or OCPP): the IEC 61851
minimum current, and what every charger driver does to a set-point before it reaches the
wire (keep the station's own plugs and each limit inside its rating). Neutral ground of the
drivers: the site schema takes the minimum from here, not from a family's codec."""

from __future__ import annotations

import logging

from evdispatch.messages import EvcsSetpoint

log = logging.getLogger(__name__)

#: Lowest current an AC charger can signal to the EV (IEC 61851 PWM) [A per phase].
MIN_CURRENT_A = 6.0


def clamp_plug_limits(setpoint: EvcsSetpoint, plug_max_kw: dict[str, float],
                      device_id: str) -> EvcsSetpoint | None:
    """The set-point with each limit in [0, plug rating] [kW] and unknown plugs dropped
    (logged); the same object when nothing changed, None when no plug of the station is left."""
    limits = {}
    for plug, value in setpoint.limits_kw.items():
        if plug not in plug_max_kw:
            log.warning("%s: set-point for unknown plug %r ignored", device_id, plug)
            continue
        limits[plug] = min(max(float(value), 0.0), plug_max_kw[plug])
    if not limits:
        return None
    if limits == dict(setpoint.limits_kw):
        return setpoint
    return setpoint.model_copy(update={"limits_kw": limits})
