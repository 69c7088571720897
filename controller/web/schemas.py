"""A JSON Schema (draft 2020-12) of every ``/api/v1`` response; the tests check the answers
against them, and ``docs/api.md`` points here as the machine-readable contract."""

from __future__ import annotations

NUM = {"type": ["number", "null"]}
STR = {"type": ["string", "null"]}
TIME = {"type": ["string", "null"], "format": "date-time"}
BOOL = {"type": ["boolean", "null"]}


def _obj(props: dict, required=None, extra: bool = False) -> dict:
    return {"type": "object", "properties": props,
            "required": list(props) if required is None else required,
            "additionalProperties": extra}


SETPOINT = {"type": "object", "required": ["device", "valid_until"], "properties": {
    "device": {"type": "string"}, "p_kw": NUM, "q_kvar": NUM, "valid_until": TIME,
    "limits_kw": {"type": "object", "additionalProperties": NUM}},
    "additionalProperties": False}

CYCLE = {"type": ["object", "null"], "properties": {
    "ts": TIME, "controller": {"type": "string"}, "status": {"type": "string"},
    "solve_s": NUM, "fallback": {"type": "boolean"}, "fallback_reason": STR, "p_ref_kw": NUM,
    "setpoints": {"type": "array", "items": SETPOINT},
    "override_setpoints": {"type": "array", "items": SETPOINT},
    "excluded": {"type": "object", "additionalProperties": {"type": "string"}},
    "counters": {"type": "object", "additionalProperties": {"type": "integer"}}},
    "required": ["ts", "controller", "status", "solve_s", "fallback", "fallback_reason",
                 "setpoints"], "additionalProperties": False}

DEVICE = _obj({"id": {"type": "string"}, "driver": {"type": "string"}, "alive": BOOL,
               "age_s": NUM, "valid": BOOL, "stale": {"type": "boolean"}, "health": STR,
               "health_detail": {"type": "string"}, "restarts": {"type": ["integer", "null"]},
               "reconnects": {"type": ["integer", "null"]}, "fail_safe": {"type": "boolean"},
               "ts": TIME})

BESS = _obj({k: NUM for k in ("p_kw", "q_kvar", "soc", "soc_min", "soc_max", "soc_plan",
                              "e_kwh", "s_kva", "p_charge_max_kw", "p_discharge_max_kw",
                              "p_setpoint_kw")} | {"id": {"type": "string"},
                                                   "stale": {"type": "boolean"}})

PLUG = _obj({"station": {"type": "string"}, "plug": {"type": "string"}, "status": STR,
             "p_kw": NUM, "limit_kw": NUM, "p_max_kw": NUM, "soc": NUM, "soc_target": NUM,
             "departure": TIME, "session_id": STR, "e_delivered_kwh": NUM,
             "stale": {"type": "boolean"}})

OVERRIDE = _obj({"id": {"type": "integer"}, "kind": {"enum": ["bess", "plug", "mode"]},
                 "device": STR, "plug": STR, "p_kw": NUM, "mode": STR, "created": TIME,
                 "until": TIME, "ttl_left_s": {"type": "number", "minimum": 0},
                 "by": {"type": "string"}, "reason": {"type": "string"}})

STATE = _obj({
    "v": {"const": 1}, "ts": TIME, "seq": {"type": "integer", "minimum": 0},
    "source": {"enum": ["daemon", "store"]}, "site": STR, "timezone": {"type": "string"},
    "period_s": {"type": "number"}, "stale_after_s": {"type": "number"},
    "gcp": _obj({"device": STR, "p_kw": NUM, "q_kvar": NUM, "ts": TIME, "age_s": NUM}),
    "plan": {"type": ["object", "null"], "properties": {"day": {"type": "string"},
                                                        "slots": {"type": "integer"}}},
    "slot": {"oneOf": [{"type": "null"}, _obj({
        "index": {"type": "integer"}, "start": TIME, "dt_s": {"type": "number"},
        "p_plan_kw": NUM, "e_plan_kwh": NUM, "e_plan_so_far_kwh": NUM, "e_measured_kwh": NUM,
        "t_left_s": NUM})]},
    "cycle": CYCLE, "cycle_age_s": NUM,
    "bess": {"type": "array", "items": BESS}, "plugs": {"type": "array", "items": PLUG},
    "devices": {"type": "array", "items": DEVICE},
    "overrides": {"type": "array", "items": OVERRIDE},
})

PLAN = _obj({"v": {"const": 1}, "day": {"type": "string", "format": "date"}, "t0": TIME,
             "dt_s": {"type": "number", "exclusiveMinimum": 0},
             "slots": {"type": "integer", "enum": [276, 288, 300]}, "status": {"type": "string"},
             "p_plan_kw": {"type": "array", "items": NUM},
             "p_band_lo_kw": {"type": "array", "items": NUM},
             "p_band_hi_kw": {"type": "array", "items": NUM},
             "p_bess_plan_kw": {"type": "object", "additionalProperties": {"type": "array"}},
             "p_evcs_plan_kw": {"type": "object", "additionalProperties": {"type": "array"}}})

PLAN_DAYS = _obj({"v": {"const": 1}, "days": {"type": "array", "items": {"type": "string"}},
                  "data_from": TIME, "data_to": TIME})

TIMESERIES = _obj({
    "v": {"const": 1}, "from": TIME, "to": TIME, "step_s": {"type": "number", "minimum": 1},
    "series": {"type": "array", "items": _obj({
        "name": {"type": "string"}, "unit": {"type": "string"},
        "t_s": {"type": "array", "items": {"type": "number"}, "maxItems": 5000},
        "values": {"type": "array", "items": {"type": "number"}, "maxItems": 5000}})}})

SESSION = _obj({"station": {"type": "string"}, "plug": {"type": "string"},
                "session_id": {"type": "string"}, "start": TIME, "end": TIME,
                "soc_first": NUM, "soc_last": NUM, "soc_target": NUM, "e_delivered_kwh": NUM,
                "e_ev_kwh": NUM, "departure": TIME, "p_max_seen_kw": NUM})
SESSIONS = _obj({"v": {"const": 1}, "from": TIME, "to": TIME,
                 "sessions": {"type": "array", "items": SESSION}})

EVENTS = _obj({"v": {"const": 1}, "events": {"type": "array", "items": _obj({
    "t_s": {"type": "number"}, "ts": TIME, "kind": {"type": "string"},
    "component": {"type": "string"}, "reason": {"type": "string"}})}})

DEVICES = _obj({"v": {"const": 1}, "ts": TIME, "stale_after_s": {"type": "number"},
                "devices": {"type": "array", "items": DEVICE}})

OVERRIDES = _obj({"v": {"const": 1}, "writable": {"type": "boolean"},
                  "overrides": {"type": "array", "items": OVERRIDE}})
OVERRIDE_POSTED = _obj({"v": {"const": 1}, "override": {"oneOf": [{"type": "null"},
                                                                   OVERRIDE]}})
OVERRIDE_ENDED = _obj({"v": {"const": 1}, "ended": OVERRIDE})

HEALTHZ = {"type": "object", "required": ["status", "source"], "properties": {
    "status": {"enum": ["ok", "stale"]}, "source": {"enum": ["daemon", "store"]},
    "last_cycle_age_s": NUM, "period_s": {"type": "number"}}, "additionalProperties": False}

ERROR = {"type": "object", "required": ["error"], "properties": {
    "error": {"type": "string"}, "field": {"type": "string"}}, "additionalProperties": False}

#: Route -> schema of its 2xx JSON answer.
SCHEMAS = {
    "/api/v1/state": STATE,
    "/api/v1/plan": PLAN,
    "/api/v1/plan/days": PLAN_DAYS,
    "/api/v1/timeseries": TIMESERIES,
    "/api/v1/ev/sessions": SESSIONS,
    "/api/v1/events": EVENTS,
    "/api/v1/devices": DEVICES,
    "/api/v1/overrides": OVERRIDES,
    "/healthz": HEALTHZ,
}
