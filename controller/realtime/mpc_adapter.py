"""The MPC as the cycle's controller: :class:`CycleInputs` in, :class:`Decision` out.

:class:`MpcController` turns the cycle's snapshot, estimate and forecast into the MPC's
plain-data :class:`~evdispatch.controller.realtime.types.MpcInputs` (a stale device as None),
runs :meth:`~evdispatch.controller.realtime.mpc.Mpc.step`, and hands back its set-points
with the statistics of :meth:`~evdispatch.controller.realtime.types.MpcDecision.to_message`.
"""

from __future__ import annotations

from evdispatch.controller.realtime.control import CycleInputs, Decision
from evdispatch.controller.realtime.mpc import Mpc
from evdispatch.controller.realtime.types import (
    BessInput,
    MpcInputs,
    PlanView,
    PlugInput,
    plug_key,
)
from evdispatch.physics.network import build_network

#: Plug states with an EV on the plug.
_CONNECTED = ("preparing", "charging", "suspended")


def bess_inputs(cfg, snap) -> dict[str, BessInput | None]:
    """Each BESS's state from the snapshot (None when stale or without a SoC)."""
    out = {}
    for b in cfg.resources.bess:
        m = snap.bess.get(b.id)
        out[b.id] = None if m is None or m.soc is None else BessInput(
            soc=m.soc, p_kw=m.p_kw or 0.0, q_kvar=m.q_kvar or 0.0,
            p_charge_max_kw=m.p_charge_max_kw, p_discharge_max_kw=m.p_discharge_max_kw,
            s_max_kva=m.s_max_kva)
    return out


def plug_inputs(cfg, snap) -> dict[str, PlugInput | None]:
    """Each plug's state from the snapshot by :func:`plug_key` (None when its station is
    stale; not connected when the station does not report it)."""
    out = {}
    for st in cfg.resources.evcs:
        m = snap.evcs.get(st.id)
        states = {} if m is None else {p.plug: p for p in m.plugs}
        for p in st.plugs:
            s = states.get(p.id)
            if m is None:
                out[plug_key(st.id, p.id)] = None
            elif s is None:
                out[plug_key(st.id, p.id)] = PlugInput(connected=False)
            else:
                out[plug_key(st.id, p.id)] = PlugInput(
                    connected=s.status in _CONNECTED, p_kw=max(0.0, s.p_kw or 0.0),
                    limit_kw=s.limit_kw, departure=s.departure, e_ev_kwh=s.e_ev_kwh,
                    soc=s.soc, soc_target=s.soc_target, p_ev_max_kw=s.p_ev_max_kw)
    return out


class MpcController:
    """The cycle's :class:`~evdispatch.controller.realtime.control.Controller` around
    :class:`~evdispatch.controller.realtime.mpc.Mpc`.

    Parameters
    ----------
    cfg : SiteConfig
    mpc : Mpc, optional
        Built from ``cfg`` when not given.
    """

    name = "mpc"

    def __init__(self, cfg, mpc: Mpc | None = None):
        self.cfg = cfg
        self.mpc = mpc if mpc is not None else Mpc(cfg, net=build_network(cfg))

    def mpc_inputs(self, inputs: CycleInputs) -> MpcInputs:
        """The :class:`MpcInputs` of one cycle."""
        snap = inputs.snapshot
        return MpcInputs(t=snap.t, plan=PlanView.from_message(inputs.plan),
                         e_slot_kwh=inputs.e_slot_kwh, bess=bess_inputs(self.cfg, snap),
                         plugs=plug_inputs(self.cfg, snap), grid=inputs.grid,
                         forecast=inputs.forecast)

    def solve(self, inputs: CycleInputs) -> Decision:
        dec = self.mpc.step(self.mpc_inputs(inputs))
        stats = dec.to_message()
        if not dec.ok:
            return Decision(status=f"{dec.status}:{dec.stats.status} {dec.detail}".strip(),
                            stats=stats)
        bess = {b: (float(p), float(q)) for b, (p, q) in dec.bess.items()}
        evcs = {st: {p: float(v) for p, v in lim.items()} for st, lim in dec.limits_kw.items()}
        return Decision(bess, evcs, "ok", stats)


def mpc_controller(cfg) -> MpcController:
    """Factory of the daemon's controller: the MPC of the site."""
    return MpcController(cfg)
