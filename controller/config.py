"""Typed, validated site configuration (the YAML schema of ARCHITECTURE.md section 5).

The schema is a contract that every tool and test relies on:

- unknown keys are errors, and so are missing required keys and wrong types;
- cross references (a line's buses, a resource's bus, a device's resource) must resolve;
- exactly one slack bus (the grid connection point, GCP), unique ids, positive ratings,
  a connected network.

All problems of a file are collected and reported at once by :class:`~evdispatch.errors.ConfigError`,
each as ``<yaml path>: <what is wrong> (got <value>; expected <what>)``, e.g.
``grid.lines[3].to: unknown bus 'B99' (expected one of B01, B02, ...)``.

Units are in the field names (``kv``, ``s_kva``, ``r_ohm_per_km``, ...). Sign convention
for every power of the project: load convention, positive = consumption or charging.
"""

from __future__ import annotations

import re
from collections import deque
from datetime import time as dt_time
from pathlib import Path
from typing import Annotated, Any, Literal, Union
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator

from evdispatch.drivers import device_models
from evdispatch.drivers.config import raw_entries
from evdispatch.drivers.evcs_limits import MIN_CURRENT_A
from evdispatch.errors import ConfigError
from evdispatch.messages import DeviceKind

__all__ = [
    "SiteConfig",
    "load_config",
    "parse_config",
    "ConfigError",
]

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]
Ident = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-/]+$")]


class _Model(BaseModel):
    """Base of every config model: unknown keys are errors, values are not coerced silently."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True, frozen=True)


# --------------------------------------------------------------------------- site


class Site(_Model):
    id: Ident
    timezone: str = "UTC"
    latitude: Annotated[float, Field(ge=-90, le=90)]
    longitude: Annotated[float, Field(ge=-180, le=180)]
    altitude_m: float = 0.0

    @field_validator("timezone")
    @classmethod
    def _known_timezone(cls, value: str) -> str:
        try:
            ZoneInfo(value)
        except (ZoneInfoNotFoundError, ValueError) as exc:
            raise ValueError("unknown IANA time zone (expected e.g. Europe/Zurich)") from exc
        return value


# --------------------------------------------------------------------------- grid


class Limits(_Model):
    v_min_pu: PositiveFloat = 0.95
    v_max_pu: PositiveFloat = 1.05
    gcp_s_max_kva: PositiveFloat
    gcp_pf_min: Fraction = 0.0


class Bus(_Model):
    id: Ident
    kv: PositiveFloat
    slack: bool = False
    v_pu: PositiveFloat = 1.0


class Line(_Model):
    id: Ident
    from_bus: Ident = Field(alias="from")
    to_bus: Ident = Field(alias="to")
    r_ohm_per_km: PositiveFloat
    x_ohm_per_km: NonNegFloat
    b_us_per_km: NonNegFloat = 0.0
    length_km: PositiveFloat
    ampacity_a: PositiveFloat


class Transformer(_Model):
    id: Ident
    hv: Ident
    lv: Ident
    s_kva: PositiveFloat
    vk_pct: PositiveFloat
    vkr_pct: PositiveFloat
    ampacity_a: PositiveFloat | None = None  # default: rated current on the hv side


class Grid(_Model):
    base_kva: PositiveFloat = 1000.0
    f_hz: PositiveFloat = 50.0
    limits: Limits
    buses: Annotated[list[Bus], Field(min_length=2)]
    lines: list[Line] = []
    transformers: list[Transformer] = []


# --------------------------------------------------------------------------- resources


class Load(_Model):
    id: Ident
    bus: Ident
    p_peak_kw: PositiveFloat
    q_peak_kvar: float | None = None
    history: Annotated[str, Field(pattern=r"^simbench:[A-Za-z0-9\-]+$")] | None = None


class PV(_Model):
    id: Ident
    bus: Ident
    kwp: PositiveFloat
    tilt_deg: Annotated[float, Field(ge=0, le=90)] = 20.0
    azimuth_deg: Annotated[float, Field(ge=0, lt=360)] = 180.0
    history: str | None = None


class Bess(_Model):
    id: Ident
    bus: Ident
    e_kwh: PositiveFloat
    s_kva: PositiveFloat
    soc_min: Fraction = 0.1
    soc_max: Fraction = 0.9
    soc_init: Fraction = 0.5
    r_loss_ohm: NonNegFloat = 0.0


class Plug(_Model):
    id: Ident
    p_max_kw: PositiveFloat
    #: AC plug: the phases it charges on; IEC 61851-1 then forbids a limit between 0 and
    #: 6 A per phase (the EV cannot follow it). None: a DC plug, no such minimum.
    phases: Annotated[int, Field(ge=1, le=3)] | None = None
    #: phase voltage of an AC plug [V]
    voltage_v: PositiveFloat = 230.0

    @property
    def p_min_kw(self) -> float:
        """Smallest charging limit above 0 the plug can signal [kW] (0 for a DC plug)."""
        if self.phases is None:
            return 0.0
        return MIN_CURRENT_A * self.phases * self.voltage_v / 1000.0


class EvHistorySource(_Model):
    """Where an EV station's session history is and how it is written.

    ``format``: ``desl-level3`` (the DESL ``sessions.csv`` or its folder), ``acn`` (an
    ACN-Data site folder of ``*.csv[.gz]`` windows, or one file), ``sessions-csv`` (the
    generic sessions CSV of ``evdispatch.controller.forecast.ev_sources``). ``path``:
    relative to the site file's folder, or to the data folder with the prefix ``data:``
    (e.g. ``data:acn-caltech-sessions``). ``tz``: zone of the history's site (its local days
    and clock hours; default per format). ``windows``: ACN files to use, each as the two
    dates of its file name (``2019-05-01_2019-08-31``); default every file.
    """

    format: Literal["desl-level3", "acn", "sessions-csv"]
    path: Annotated[str, Field(min_length=1)]
    tz: str | None = None
    windows: list[Annotated[str, Field(pattern=r"^\d{4}-\d{2}-\d{2}_\d{4}-\d{2}-\d{2}$")]] | None = None

    @field_validator("tz")
    @classmethod
    def _known_tz(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                ZoneInfo(value)
            except (ZoneInfoNotFoundError, ValueError) as exc:
                raise ValueError("unknown IANA time zone (expected e.g. US/Pacific)") from exc
        return value


class Evcs(_Model):
    id: Ident
    bus: Ident
    max_active_plugs: Annotated[int, Field(ge=1)]
    p_max_kw: PositiveFloat
    plugs: Annotated[list[Plug], Field(min_length=1)]
    # the two names are the shipped histories; an object names any history source
    history: Literal["desl-level3", "acn-caltech"] | EvHistorySource | None = None
    #: Per-plug limit the charger falls back to when its controller is silent [kW]
    #: (chargers ship with 0 A or the 6 A minimum; 0 kW is the conservative one).
    failsafe_limit_kw: NonNegFloat = 0.0
    #: Silence of the controller (heartbeat, limits) before the fail-safe applies [s].
    failsafe_timeout_s: PositiveFloat = 30.0


class Resources(_Model):
    loads: list[Load] = []
    pv: list[PV] = []
    bess: list[Bess] = []
    evcs: list[Evcs] = []


# --------------------------------------------------------------------------- devices


# Each device family owns its configuration model (pydantic only, no protocol library); the
# driver registry lists them.
_DEVICE_MODELS = device_models()
Device = Annotated[Union[_DEVICE_MODELS], Field(discriminator="driver")]  # noqa: UP007

#: Driver name -> its device model (the tags pydantic puts in error locations).
DEVICE_MODELS = {m.model_fields["driver"].annotation.__args__[0]: m for m in _DEVICE_MODELS}
DRIVER_NAMES = tuple(DEVICE_MODELS)


# --------------------------------------------------------------------------- bus, stages


class ZenohConfig(_Model):
    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = []
    connect: list[str] = []
    multicast: bool = False


class BusAuth(_Model):
    """zenoh user/password authentication and an access-control list made from the site
    (see :func:`evdispatch.bus.access_control`); off by default (loopback simulation)."""

    enabled: bool = False
    credentials_file: str | None = None  # "user:password" lines, relative to the site file
    controller: Ident = "controller"
    commanders: list[Ident] = []  # tools besides the controller that may put on cmd/**


class BusConfig(_Model):
    prefix: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")] = "site"
    zenoh: ZenohConfig = ZenohConfig()
    auth: BusAuth = BusAuth()


class ScenarioCounts(_Model):
    ev: Annotated[int, Field(ge=1, le=100)] = 5
    load: Annotated[int, Field(ge=1, le=100)] = 5
    pv: Annotated[int, Field(ge=1, le=100)] = 3


class Weights(_Model):
    disp: NonNegFloat = 1.0
    q: NonNegFloat = 0.01
    evcs: NonNegFloat = 1.0
    bess: NonNegFloat = 0.01
    bess_q: NonNegFloat = 0.001


#: The day-ahead LP's formulation choices per ``dayahead.profile``: ``paper`` is the paper's
#: Sec. III-B/C as written, ``evdispatch`` our defaults (docs/dayahead.md, "The formulation
#: against the paper's", says what each departure is and why).
FORMULATION_PROFILES = {
    "evdispatch": {"bess_soc_terminal": "at_least_init", "ev_shortfall_cost": "energy",
                   "ev_shortfall_per_plug": False, "ev_cost_over_scenarios": False,
                   "scenario_weights": "probability", "bess_q_cost": True},
    "paper": {"bess_soc_terminal": "free", "ev_shortfall_cost": "soc",
              "ev_shortfall_per_plug": True, "ev_cost_over_scenarios": True,
              "scenario_weights": "uniform", "bess_q_cost": False},
}


class Formulation(_Model):
    """The resolved formulation choices of the day-ahead LP (profile, then overrides)."""

    #: ``at_least_init``: each battery ends the day at or above max(soc_min, soc_init) (ours);
    #: ``free``: only the SoC window (the paper's); ``at_least_reference``: at or above
    #: ``dayahead.bess_soc_reference`` whatever the day started from (no ratchet over days)
    bess_soc_terminal: Literal["at_least_init", "at_least_reference", "free"]
    #: cost of a unit of SoC short at departure: ``energy`` alpha_evcs * E / dt (the kWh short
    #: per slot, ours), ``soc`` alpha_evcs * 3600 / dt (the paper's factor, no battery energy)
    ev_shortfall_cost: Literal["energy", "soc"]
    #: the shortfall term divided by the station's plug count L_i (the paper's)
    ev_shortfall_per_plug: bool
    #: the EV terms divided by |Omega| while the grid and BESS terms are summed over the
    #: scenarios (the paper's scalings as written; ours: one expectation for all terms)
    ev_cost_over_scenarios: bool
    #: the scenarios' weight in the objective: their ``probability`` (ours) or ``uniform``
    #: (the paper's plain sums over Omega)
    scenario_weights: Literal["probability", "uniform"]
    #: ``weights.bess_q`` is applied (ours; the paper has no cost on battery reactive power)
    bess_q_cost: bool


class DayAhead(_Model):
    #: the formulation's defaults (:data:`FORMULATION_PROFILES`); each setting below that is
    #: given overrides its profile's value
    profile: Literal["evdispatch", "paper"] = "evdispatch"
    bess_soc_terminal: Literal["at_least_init", "at_least_reference", "free"] | None = None
    #: the end-of-day SoC floor of ``bess_soc_terminal: at_least_reference`` (each battery's
    #: SoC window clips it)
    bess_soc_reference: Fraction = 0.5
    ev_shortfall_cost: Literal["energy", "soc"] | None = None
    ev_shortfall_per_plug: bool | None = None
    ev_cost_over_scenarios: bool | None = None
    scenario_weights: Literal["probability", "uniform"] | None = None
    bess_q_cost: bool | None = None
    scenarios: ScenarioCounts = ScenarioCounts()
    dt_s: Literal[300, 600, 900, 1800, 3600] = 300
    run_at: Annotated[str, Field(pattern=r"^([01]\d|2[0-3]):[0-5]\d$")] = "22:00"
    solver: Literal["highs"] = "highs"
    weights: Weights = Weights()
    lopf_tol_pu: PositiveFloat = 1.0e-4
    lopf_max_iter: Annotated[int, Field(ge=1, le=50)] = 10
    #: trust region of the LOPF iterations after the first: the injections stay within this
    #: fraction of their rating of the previous solution, halved at every iteration;
    #: null = no trust region
    lopf_trust_frac: Annotated[float, Field(gt=0.0, le=1.0)] | None = 0.5

    @property
    def formulation(self) -> Formulation:
        """The formulation choices: the profile's, overridden by each setting given."""
        given = {k: getattr(self, k) for k in Formulation.model_fields
                 if getattr(self, k) is not None}
        return Formulation(**{**FORMULATION_PROFILES[self.profile], **given})

    @property
    def run_at_time(self) -> dt_time:
        hh, mm = self.run_at.split(":")
        return dt_time(int(hh), int(mm))


class RealTime(_Model):
    period_s: PositiveFloat = 30.0
    horizon_s: PositiveFloat = 3600.0
    stale_after_s: PositiveFloat = 5.0
    #: short-term forecast of the uncontrollable injections over the horizon: held as
    #: measured ("persistence", tracked best on the validation days closed loop,
    #: docs/benchmarks/realtime-choices.md), or decaying toward the plan's day-ahead baseline
    forecast: Literal["blend", "persistence"] = "persistence"
    #: a first-step AC charging limit between 0 and the IEC 61851 minimum goes to the nearer
    #: of the two ("nearest", as good or better on the validation days), or up to the minimum
    #: when the EV still needs energy and the batteries can take the difference ("energy")
    iec_rounding: Literal["energy", "nearest"] = "nearest"
    #: QP solver of the MPC: PIQP (interior point, steady iteration count) or OSQP (ADMM)
    solver: Literal["piqp", "osqp"] = "piqp"
    #: the MPC solves in a process of its own ("process"): the solvers hold Python's GIL for
    #: the whole solve, which in the daemon's thread ("thread") stalls every driver meanwhile
    solve_in: Literal["process", "thread"] = "process"
    #: deadline of one MPC solve [s]; a later solve is replaced by the fallback
    solve_timeout_s: PositiveFloat = 10.0
    #: proportional gain of the fallback (BESS follows the residual tracking error) [-]
    fallback_gain: Annotated[float, Field(gt=0.0, le=2.0)] = 1.0
    #: drivers run inside the daemon ("in_process") or as their own processes ("attach")
    drivers: Literal["in_process", "attach"] = "in_process"
    #: the store (SQLite); null: evdispatch.db in $STATE_DIRECTORY, else in
    #: $XDG_STATE_HOME/evdispatch (~/.local/state/evdispatch)
    db_path: str | None = None
    #: rows of the store older than this are deleted [days]
    retention_days: PositiveFloat = 30.0
    #: READY=1 waits this long for every device to answer, then starts degraded [s]
    ready_timeout_s: PositiveFloat = 60.0
    #: cycles in a row that may raise before the watchdog is no longer kicked (systemd then
    #: restarts the daemon); each failed cycle takes the fallback
    max_failed_cycles: Annotated[int, Field(ge=1)] = 3


class Web(_Model):
    """The daemon's page and HTTP API (``controller/web``); ``web: null`` turns it off."""

    #: host:port to serve on (loopback by default: reads are open to whoever reaches it)
    listen: Annotated[str, Field(pattern=r"^[^\s:]+:\d{1,5}$|^\[[0-9a-fA-F:]+\]:\d{1,5}$")] = \
        "127.0.0.1:8080"
    #: no write routes at all (overrides)
    read_only: bool = False
    #: file with ``name:token`` lines (mode 0600) for the write routes; null: no writes;
    #: relative to the site file; ``$CREDENTIALS_DIRECTORY`` (systemd) is searched first
    token_file: str | None = None
    #: live-stream events queued per browser tab before a slow tab is dropped
    client_queue: Annotated[int, Field(ge=4, le=10000)] = 64


class SiteConfig(_Model):
    """The whole site: network, resources, devices, bus and the two control stages."""

    site: Site
    grid: Grid
    resources: Resources = Resources()
    devices: list[Device] = []
    bus: BusConfig = BusConfig()
    dayahead: DayAhead = DayAhead()
    realtime: RealTime = RealTime()
    web: Web | None = Web()

    _path: Path | None = PrivateAttr(default=None)

    @property
    def path(self) -> Path | None:
        """The YAML file this configuration was read from (None when built in memory)."""
        return self._path

    @property
    def tz(self) -> ZoneInfo:
        """The site's time zone (for day types and for "the day" of a plan)."""
        return ZoneInfo(self.site.timezone)

    @property
    def slack_bus(self) -> Bus:
        return next(b for b in self.grid.buses if b.slack)

    def resolve(self, relpath: str | Path) -> Path:
        """A path relative to the config file's folder (or absolute as given)."""
        p = Path(relpath).expanduser()
        if p.is_absolute() or self._path is None:
            return p
        return (self._path.parent / p).resolve()

    @property
    def models_dir(self) -> Path:
        """The fitted forecast models of this site: ``models/`` beside its YAML file."""
        return self.resolve("models")

    def device(self, device_id: str):
        """The device entry with this id; KeyError naming the known ids otherwise."""
        for dev in self.devices:
            if dev.id == device_id:
                return dev
        known = ", ".join(d.id for d in self.devices) or "none"
        raise KeyError(f"no device {device_id!r} in the configuration (known: {known})")

    def devices_of(self, kind: DeviceKind | str) -> list:
        """The device entries of one kind (``"bess"``, ``"evcs"``, ``"pmu"``), whatever
        their protocol, in file order."""
        kind = DeviceKind(kind)
        return [d for d in self.devices if d.kind == kind]

    @property
    def gcp_pmu(self):
        """The PMU device at the slack bus (the GCP meter), or None."""
        slack = self.slack_bus.id
        return next((d for d in self.devices_of(DeviceKind.PMU) if d.bus == slack), None)

    def resource(self, resource_id: str):
        """The load, PV, BESS or EVCS with this id; KeyError otherwise."""
        for group in (self.resources.loads, self.resources.pv, self.resources.bess,
                      self.resources.evcs):
            for res in group:
                if res.id == resource_id:
                    return res
        raise KeyError(f"no resource {resource_id!r} in the configuration")

    def summary(self) -> str:
        """One line: buses, lines, transformers, resources by kind, devices."""
        r = self.resources
        return (
            f"site {self.site.id}: {len(self.grid.buses)} buses, {len(self.grid.lines)} lines, "
            f"{len(self.grid.transformers)} transformers; resources: {len(r.loads)} loads, "
            f"{len(r.pv)} pv, {len(r.bess)} bess, {len(r.evcs)} evcs; "
            f"{len(self.devices)} devices"
        )


# --------------------------------------------------------------------------- loading


def load_config(path: str | Path) -> SiteConfig:
    """Read and validate a site YAML file.

    Raises
    ------
    ConfigError
        With every problem found in the file (YAML syntax, schema, cross references,
        topology), each naming its YAML path.
    """
    path = Path(path)
    raw = _read_yaml(path, chain=())
    cfg = parse_config(raw, source=str(path))
    cfg._path = path.resolve()
    return cfg


def _read_yaml(path: Path, chain: tuple[Path, ...]) -> Any:
    """Parse one YAML file, resolving ``extends: other.yaml`` (relative to the file).

    The extending file is deep-merged over its base: mappings merge key by key, any other
    value (lists included) replaces the base's value. So ``ell-sim.yaml`` can be the ELL site
    with only its ``devices`` and ``bus`` sections changed.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"cannot read the file: {exc.strerror or exc}"], str(path)) from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError([f"{where}invalid YAML: {problem}"], str(path)) from None
    if not (isinstance(raw, dict) and "extends" in raw):
        return raw
    base_name = raw.pop("extends")
    if not isinstance(base_name, str):
        raise ConfigError([f"extends: expected a file name (got {_show(base_name)})"], str(path))
    base_path = (path.parent / base_name).resolve()
    if base_path in chain or base_path == path.resolve():
        raise ConfigError([f"extends: circular reference to {base_name!r}"], str(path))
    if not base_path.exists():
        raise ConfigError([f"extends: no such file {base_name!r} (looked in {path.parent})"],
                          str(path))
    base = _read_yaml(base_path, chain + (path.resolve(),))
    return _deep_merge(base, raw)


def _deep_merge(base: Any, over: Any) -> Any:
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for key, value in over.items():
            out[key] = _deep_merge(base.get(key), value) if key in base else value
        return out
    return over


def parse_config(raw: Any, source: str | None = None) -> SiteConfig:
    """Validate an already parsed YAML document (a dict); see :func:`load_config`."""
    if not isinstance(raw, dict):
        raise ConfigError(
            [f"<root>: expected a mapping with keys site, grid, ... (got {_show(raw)})"], source
        )
    problems: list[str] = []
    cfg = None
    try:
        cfg = SiteConfig.model_validate(raw)
    except ValidationError as exc:
        problems.extend(_format_pydantic(exc))
    problems.extend(_semantic_problems(raw))
    if problems:
        raise ConfigError(_dedupe(problems), source)
    assert cfg is not None
    return cfg


# --------------------------------------------------------------------------- messages


def _yaml_path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            # pydantic puts the discriminator value of a tagged union in the location
            if part in DRIVER_NAMES:
                continue
            out += ("." if out else "") + str(part)
    return out or "<root>"


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _format_pydantic(exc: ValidationError) -> list[str]:
    problems = []
    for err in exc.errors(include_url=False):
        loc = err["loc"]
        path = _yaml_path(loc)
        kind = err["type"]
        value = err.get("input")
        if kind == "extra_forbidden":
            problems.append(f"{path}: unknown key (got {_show(value)}; check the spelling)")
        elif kind == "missing":
            problems.append(f"{path}: missing required key")
        elif kind == "union_tag_invalid":
            problems.append(
                f"{path}: unknown driver {_show(err['ctx'].get('tag'))} "
                f"(expected one of {err['ctx'].get('expected_tags')})"
            )
        elif kind == "union_tag_not_found":
            problems.append(f"{path}.driver: missing required key "
                            f"(expected {', '.join(DRIVER_NAMES[:-1])} or {DRIVER_NAMES[-1]})")
        else:
            msg = err["msg"]
            if msg.startswith("Value error, "):
                msg = msg[len("Value error, "):]
            problems.append(f"{path}: {msg[0].lower() + msg[1:]} (got {_show(value)})")
    return problems


def _dedupe(items: list[str]) -> list[str]:
    seen, out = set(), []
    for item in items:
        if item not in seen:
            seen.add(item)
            out.append(item)
    return out


# --------------------------------------------------------------------------- semantics


_entries = raw_entries


def _num(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _duplicates(items: list[tuple[str, dict]], what: str) -> list[str]:
    """An id used twice among ``items`` ((path, entry) pairs), at its second use."""
    out, first = [], {}
    for path, item in items:
        ident = item.get("id")
        if not isinstance(ident, str):
            continue
        if ident in first:
            out.append(f"{path}.id: duplicate {what} id {ident!r} (already used at "
                       f"{first[ident]})")
        else:
            first[ident] = path
    return out


class _Topology:
    """The raw document's buses and branches, and the problems found in them."""

    def __init__(self, raw: dict):
        self.raw = raw
        self.buses = _entries(raw, "grid", "buses")
        self.bus_ids = list(dict.fromkeys(b.get("id") for _, b in self.buses
                                          if isinstance(b.get("id"), str)))
        self.bus_kv = {b.get("id"): _num(b.get("kv")) for _, b in self.buses}
        self.known = ", ".join(self.bus_ids[:12]) + (", ..." if len(self.bus_ids) > 12 else "")
        self.slack = [(p, b) for p, b in self.buses if b.get("slack") is True]
        self.problems: list[str] = []
        self.edges: list[tuple[str, str]] = []

    def bus_ref(self, path: str, key: str, value: Any) -> bool:
        if isinstance(value, str) and value not in self.bus_kv:
            self.problems.append(f"{path}.{key}: unknown bus {value!r} "
                                 f"(expected one of {self.known})")
            return False
        return isinstance(value, str)

    def drain(self) -> list[str]:
        """The problems found so far (and forget them)."""
        out, self.problems = self.problems, []
        return out

    def check_slack(self) -> None:
        if self.buses and len(self.slack) != 1:
            where = ", ".join(f"{p} ({b.get('id')})" for p, b in self.slack) or "none"
            self.problems.append(f"grid.buses: exactly one slack bus (the GCP) is required "
                                 f"(got {len(self.slack)}: {where})")

    def check_lines(self) -> None:
        kv = self.bus_kv
        for path, line in _entries(self.raw, "grid", "lines"):
            a, b = line.get("from"), line.get("to")
            if not self.bus_ref(path, "from", a) & self.bus_ref(path, "to", b):
                continue
            if a == b:
                self.problems.append(f"{path}: line connects bus {a!r} to itself")
            elif kv.get(a) and kv.get(b) and kv[a] != kv[b]:
                self.problems.append(f"{path}: line joins buses of different voltage ({a} "
                                     f"{kv[a]} kV, {b} {kv[b]} kV); use a transformer")
            self.edges.append((a, b))

    def check_transformers(self) -> None:
        kv = self.bus_kv
        for path, trafo in _entries(self.raw, "grid", "transformers"):
            hv, lv = trafo.get("hv"), trafo.get("lv")
            if self.bus_ref(path, "hv", hv) & self.bus_ref(path, "lv", lv):
                if hv == lv:
                    self.problems.append(f"{path}: transformer connects bus {hv!r} to itself")
                elif kv.get(hv) and kv.get(lv) and kv[hv] < kv[lv]:
                    self.problems.append(f"{path}: hv bus {hv!r} ({kv[hv]} kV) is below lv "
                                         f"bus {lv!r} ({kv[lv]} kV)")
                self.edges.append((hv, lv))
            vk, vkr = _num(trafo.get("vk_pct")), _num(trafo.get("vkr_pct"))
            if vk is not None and vkr is not None and vk > 0 and vkr > vk:
                self.problems.append(f"{path}.vkr_pct: must not exceed vk_pct "
                                     f"(got {vkr} > {vk})")

    def check_connected(self) -> None:
        n_branches = (len(_entries(self.raw, "grid", "lines"))
                      + len(_entries(self.raw, "grid", "transformers")))
        # A branch with a bad bus reference already has its message; the islands it leaves
        # would only repeat it.
        if len(self.slack) != 1 or not self.bus_ids or len(self.edges) != n_branches:
            return
        root = self.slack[0][1].get("id")
        adj: dict[str, set[str]] = {b: set() for b in self.bus_ids}
        for a, b in self.edges:
            adj.setdefault(a, set()).add(b)
            adj.setdefault(b, set()).add(a)
        seen, todo = {root}, deque([root])
        while todo:
            for nxt in adj.get(todo.popleft(), ()):
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        islands = [b for b in self.bus_ids if b not in seen]
        if islands:
            self.problems.append(f"grid: network is not connected: no path from the slack "
                                 f"bus {root!r} to {', '.join(islands)}")


def _limit_problems(raw: dict) -> list[str]:
    limits = raw.get("grid", {}).get("limits") if isinstance(raw.get("grid"), dict) else None
    if not isinstance(limits, dict):
        return []
    lo, hi = _num(limits.get("v_min_pu")), _num(limits.get("v_max_pu"))
    if lo is not None and hi is not None and lo >= hi:
        return [f"grid.limits: v_min_pu must be below v_max_pu (got {lo} >= {hi})"]
    return []


def _resource_problems(raw: dict, topo: _Topology) -> list[str]:
    """Resources on known buses, BESS SoC windows (defaults from :class:`Bess`), plugs."""
    out: list[str] = []
    for kind in ("loads", "pv", "bess", "evcs"):
        for path, res in _entries(raw, "resources", kind):
            topo.bus_ref(path, "bus", res.get("bus"))
    soc = {k: Bess.model_fields[k].default for k in ("soc_min", "soc_max", "soc_init")}
    for path, bess in _entries(raw, "resources", "bess"):
        lo, hi, init = (_num(bess.get(k, soc[k])) for k in ("soc_min", "soc_max", "soc_init"))
        if None not in (lo, hi, init) and not (lo <= init <= hi and lo < hi):
            out.append(f"{path}: need soc_min <= soc_init <= soc_max and soc_min < soc_max "
                       f"(got {lo}, {init}, {hi})")
    for path, evcs in _entries(raw, "resources", "evcs"):
        plugs = _entries(evcs, "plugs")
        out += _duplicates([(f"{path}.{p}", d) for p, d in plugs], "plug")
        n_active = evcs.get("max_active_plugs")
        if isinstance(n_active, int) and plugs and n_active > len(plugs):
            out.append(f"{path}.max_active_plugs: more active plugs than plugs "
                       f"(got {n_active}, {len(plugs)} plugs)")
    return out


def _device_problems(raw: dict) -> list[str]:
    """Each device against its resource and its family's own site checks."""
    out: list[str] = []
    res_ids = {kind: {r.get("id") for _, r in _entries(raw, "resources", kind)}
               for kind in (DeviceKind.BESS, DeviceKind.EVCS)}
    for path, dev in _entries(raw, "devices"):
        drv = dev.get("driver")
        model = DEVICE_MODELS.get(drv) if isinstance(drv, str) else None
        if model is None:
            continue
        if model.kind in res_ids and isinstance(dev.get("id"), str):
            ids = res_ids[model.kind]
            if dev["id"] not in ids:
                choices = ", ".join(sorted(i for i in ids if isinstance(i, str)))
                out.append(f"{path}.id: {drv} device {dev['id']!r} has no "
                           f"resources.{model.kind} entry of that id (expected one of "
                           f"{choices or 'none'})")
        out.extend(model.site_problems(path, dev, raw))
    return out


def _bus_problems(raw: dict) -> list[str]:
    bus_cfg = raw.get("bus")
    if not (isinstance(bus_cfg, dict) and isinstance(bus_cfg.get("zenoh"), dict)):
        return []
    out = []
    for key in ("listen", "connect"):
        for i, ep in enumerate(bus_cfg["zenoh"].get(key) or []):
            if isinstance(ep, str) and not re.match(r"^(tcp|udp|tls|quic|unixsock-stream)/", ep):
                out.append(f"bus.zenoh.{key}[{i}]: not a zenoh endpoint (got {ep!r}; "
                           "expected e.g. tcp/127.0.0.1:7447)")
    return out


def _semantic_problems(raw: dict) -> list[str]:
    """Cross-reference and topology checks on the raw document (so they run even when the
    schema check found problems elsewhere: all findings of a file are reported at once)."""
    topo = _Topology(raw)
    problems = _duplicates(topo.buses, "bus")
    problems += _duplicates(_entries(raw, "grid", "lines")
                            + _entries(raw, "grid", "transformers"), "branch")
    problems += _duplicates([e for kind in ("loads", "pv", "bess", "evcs")
                             for e in _entries(raw, "resources", kind)], "resource")
    problems += _duplicates(_entries(raw, "devices"), "device")
    topo.check_slack()
    topo.check_lines()
    topo.check_transformers()
    topo.check_connected()
    problems += topo.drain()
    problems += _limit_problems(raw)
    resources = _resource_problems(raw, topo)  # its bus references go to topo first
    problems += topo.drain() + resources
    problems += _device_problems(raw)
    problems += _bus_problems(raw)
    return problems
