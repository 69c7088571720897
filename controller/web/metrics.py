"""``/metrics``: the site's domain values in Prometheus text format (own registry).

Gauges are set from one state document at scrape time (a scrape costs one state build, the
cycle nothing); the solve-time histogram and the fallback counter are fed by the daemon's
after-cycle hook. Names carry their unit (``_kw``, ``_kwh``, ``_seconds``).
"""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)


class Metrics:
    """The collectors of one web app."""

    def __init__(self):
        r = self.registry = CollectorRegistry()
        self.gcp_p_kw = Gauge("evdispatch_gcp_p_kw", "GCP active power, import > 0 [kW]",
                              registry=r)
        self.plan_p_kw = Gauge("evdispatch_plan_p_kw", "Dispatch plan of the current slot [kW]",
                               registry=r)
        self.deviation_kw = Gauge("evdispatch_gcp_deviation_kw",
                                  "GCP power minus the plan's [kW]", registry=r)
        self.slot_error_kwh = Gauge("evdispatch_slot_energy_error_kwh",
                                    "GCP energy so far in the slot minus the plan's so far [kWh]",
                                    registry=r)
        self.solve_s = Histogram("evdispatch_mpc_solve_seconds", "MPC solve time [s]",
                                 buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5,
                                          5.0, 10.0), registry=r)
        self.fallbacks = Counter("evdispatch_mpc_fallbacks", "Cycles that took the fallback",
                                 registry=r)
        self.cycles = Counter("evdispatch_cycles", "Control cycles run", registry=r)
        self.device_up = Gauge("evdispatch_device_up", "Fresh valid data from the device (1/0)",
                               ["device"], registry=r)
        self.device_age_s = Gauge("evdispatch_device_data_age_seconds",
                                  "Age of the device's newest data [s]", ["device"],
                                  registry=r)
        self.plug_p_kw = Gauge("evdispatch_ev_plug_p_kw", "EV plug power [kW]",
                               ["station", "plug"], registry=r)
        self.bess_soc = Gauge("evdispatch_bess_soc", "BESS state of charge [0..1]", ["device"],
                              registry=r)
        self.bess_p_kw = Gauge("evdispatch_bess_p_kw", "BESS power, charging > 0 [kW]",
                               ["device"], registry=r)
        self.overrides = Gauge("evdispatch_overrides_active", "Active operator overrides",
                               registry=r)
        self.clients = Gauge("evdispatch_web_stream_clients", "Open live streams", registry=r)
        self.dropped = Gauge("evdispatch_web_stream_dropped",
                             "Stream clients dropped for not keeping up", registry=r)

    def observe_cycle(self, res) -> None:
        self.cycles.inc()
        if res.fallback_reason is not None:
            self.fallbacks.inc()
        elif res.solve_s is not None:
            self.solve_s.observe(max(0.0, float(res.solve_s)))

    def update(self, hub) -> None:
        """Set the gauges from the hub's current state."""
        doc = hub.state()
        _set(self.gcp_p_kw, doc["gcp"]["p_kw"])
        slot = doc["slot"] or {}
        _set(self.plan_p_kw, slot.get("p_plan_kw"))
        g, p = doc["gcp"]["p_kw"], slot.get("p_plan_kw")
        _set(self.deviation_kw, None if g is None or p is None else g - p)
        e, e_plan = slot.get("e_measured_kwh"), slot.get("e_plan_so_far_kwh")
        _set(self.slot_error_kwh, None if e is None or e_plan is None else e - e_plan)
        for d in doc["devices"]:
            self.device_up.labels(d["id"]).set(0.0 if d["stale"] or not d["valid"] else 1.0)
            _set(self.device_age_s.labels(d["id"]), d["age_s"])
        for pl in doc["plugs"]:
            _set(self.plug_p_kw.labels(pl["station"], pl["plug"]), pl["p_kw"])
        for b in doc["bess"]:
            _set(self.bess_soc.labels(b["id"]), b["soc"])
            _set(self.bess_p_kw.labels(b["id"]), b["p_kw"])
        self.overrides.set(len(doc["overrides"]))
        self.clients.set(len(hub.clients))
        self.dropped.set(hub.counters.get("dropped", 0))

    def render(self, hub) -> tuple[bytes, str]:
        self.update(hub)
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


def _set(gauge, value) -> None:
    gauge.set(float("nan") if value is None else float(value))
