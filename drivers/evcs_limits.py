"""What every EV-charger driver does to a set-point before it reaches the wire, whatever the
transport (CAN or OCPP): keep the station's own plugs and each limit inside its rating."""

from __future__ import annotations

import logging

from evdispatch.messages import EvcsSetpoint

log = logging.getLogger(__name__)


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
