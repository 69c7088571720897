"""Bus admittance matrix of a balanced network (single-phase equivalent, per unit).

Per-unit system: power base ``base_kva`` (three-phase), voltage base = the nominal
line-to-line voltage ``kv`` of each bus, so ``z_base = kv**2 / (base_kva / 1000)`` [ohm]
and ``i_base = base_kva / (sqrt(3) kv)`` [A].

Branch models
-------------
- Line: pi-model, series impedance ``(r + j x) * length`` [ohm], total shunt susceptance
  ``b_us_per_km * length`` [uS], half at each end. Both ends must have the same ``kv``.
- Transformer: series impedance only (no magnetizing branch, no phase shift, nominal ratio
  = ratio of the bus voltages, so it is 1:1 in per unit):
  ``|z| = vk_pct / 100``, ``r = vkr_pct / 100``, ``x = sqrt(|z|^2 - r^2)`` on the transformer
  rating ``s_kva``, referred to the system base by ``* base_kva / s_kva``. Its "ampacity" is
  the rated current at the HV side, ``s_kva / (sqrt(3) kv_hv)`` [A], so that loading % is
  ``S / s_kva``. ``from`` = HV, ``to`` = LV.

Branch currents are the currents entering the branch at its ``from`` end:
``I_b = yf_from[b] * E[from] + yf_to[b] * E[to]`` (per unit), ``i_a = |I_b| * i_base_a[b]``.

Converter losses (paper Part I, Sec. III: "virtual resistances ... a virtual line for each
EVCS/BESS"): a resource with ``r_loss_ohm > 0`` (``resources.bess[]``; any resource that has
the field) is connected through a virtual bus ``"<id>:conv"`` and a virtual resistive line
``"<id>:r_loss"`` (R = r_loss_ohm, X = 0, ampacity = rated current ``s_kva / (sqrt(3) kv)``).
Virtual buses and lines are appended AFTER the configured ones (so the configured buses keep
their order and indices); the resource's power is then injected at the virtual bus:
always use ``Network.resource_bus[resource_id]`` to place a resource's injection.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from evdispatch.errors import ConfigError

__all__ = [
    "Network",
    "build_network",
    "network_from_arrays",
    "nominal_injections",
    "line_series_pu",
    "trafo_series_pu",
]

SQRT3 = float(np.sqrt(3.0))


@dataclass(frozen=True)
class Network:
    """Network admittance data in per unit (immutable).

    Attributes
    ----------
    bus_ids : list of str
        Bus identifiers in configuration order (the order of every bus axis).
    slack : int
        Index of the slack bus (the GCP), whose voltage is fixed.
    pq : ndarray of int
        Indices of the non-slack (PQ) buses, increasing.
    ybus : scipy.sparse.csr_matrix
        Bus admittance matrix [pu], complex, shape (n_bus, n_bus).
    base_kva : float
        Three-phase power base [kVA].
    v_slack_pu : float
        Slack voltage magnitude [pu] (angle 0).
    bus_kv : ndarray
        Nominal line-to-line voltage of each bus [kV].
    branch_ids, branch_from, branch_to : list of str, ndarray of int, ndarray of int
        Branch identifiers and terminal bus indices (lines first, then transformers).
    branch_kind : list of str
        ``"line"`` or ``"trafo"`` per branch.
    ampacity_a : ndarray
        Current limit per branch at its from side [A].
    i_base_a : ndarray
        Current base per branch at its from side [A].
    yf_from, yf_to : ndarray of complex
        From-end current coefficients: ``I_b = yf_from * E_from + yf_to * E_to`` [pu].
    z_series_pu, b_shunt_pu : ndarray
        Series impedance [pu] (complex) and total shunt susceptance [pu] per branch.
    resource_bus : dict of str to int
        Bus index at which each resource (load, PV, BESS, EVCS id) injects; a virtual
        converter bus for resources with a loss resistance.
    """

    bus_ids: list[str]
    slack: int
    pq: np.ndarray
    ybus: sp.csr_matrix
    base_kva: float
    v_slack_pu: float
    bus_kv: np.ndarray
    branch_ids: list[str]
    branch_from: np.ndarray
    branch_to: np.ndarray
    branch_kind: list[str]
    ampacity_a: np.ndarray
    i_base_a: np.ndarray
    yf_from: np.ndarray
    yf_to: np.ndarray
    z_series_pu: np.ndarray
    b_shunt_pu: np.ndarray
    resource_bus: dict = field(default_factory=dict)
    _index: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_bus(self) -> int:
        return len(self.bus_ids)

    @property
    def n_branch(self) -> int:
        return len(self.branch_ids)

    def bus_index(self, bus_id: str) -> int:
        """Index of bus ``bus_id`` on every bus axis; raises ``KeyError`` if unknown."""
        try:
            return self._index[bus_id]
        except KeyError:
            raise KeyError(f"unknown bus {bus_id!r}") from None

    def branch_index(self, branch_id: str) -> int:
        """Index of branch ``branch_id`` on every branch axis."""
        return self.branch_ids.index(branch_id)

    def ybus_dense(self) -> np.ndarray:
        """Dense copy of ``ybus`` [pu] (cached)."""
        cached = self._index.get("__ybus_dense__")
        if cached is None:
            cached = self.ybus.toarray()
            self._index["__ybus_dense__"] = cached
        return cached


def line_series_pu(r_ohm_per_km, x_ohm_per_km, b_us_per_km, length_km, kv, base_kva):
    """Per-unit series impedance and total shunt susceptance of lines.

    Parameters
    ----------
    r_ohm_per_km, x_ohm_per_km : array_like
        Series resistance and reactance [ohm/km].
    b_us_per_km : array_like
        Shunt susceptance [uS/km] (total, split half/half on the two ends).
    length_km : array_like
        Length [km].
    kv : array_like
        Nominal voltage of the line [kV].
    base_kva : float
        Power base [kVA].

    Returns
    -------
    z_pu : ndarray of complex
        Series impedance [pu].
    b_pu : ndarray
        Total shunt susceptance [pu].
    """
    length_km = np.asarray(length_km, dtype=float)
    z_base = np.asarray(kv, dtype=float) ** 2 / (base_kva / 1000.0)
    z_ohm = (np.asarray(r_ohm_per_km, float) + 1j * np.asarray(x_ohm_per_km, float)) * length_km
    b_s = np.asarray(b_us_per_km, dtype=float) * 1e-6 * length_km
    return z_ohm / z_base, b_s * z_base


def trafo_series_pu(s_kva, vk_pct, vkr_pct, base_kva):
    """Per-unit series impedance of two-winding transformers on the system base.

    Parameters
    ----------
    s_kva : array_like
        Rated power [kVA].
    vk_pct : array_like
        Short-circuit voltage [% of rated voltage].
    vkr_pct : array_like
        Real part of the short-circuit voltage [%] (copper losses).
    base_kva : float
        System power base [kVA].

    Returns
    -------
    ndarray of complex
        Series impedance [pu on the system base].
    """
    s_kva = np.asarray(s_kva, dtype=float)
    zk = np.asarray(vk_pct, dtype=float) / 100.0
    rk = np.asarray(vkr_pct, dtype=float) / 100.0
    xk = np.sqrt(np.maximum(zk**2 - rk**2, 0.0))
    return (rk + 1j * xk) * (base_kva / s_kva)


def network_from_arrays(
    bus_ids: Sequence[str],
    bus_kv,
    slack: int,
    base_kva: float,
    branch_ids: Sequence[str],
    branch_from,
    branch_to,
    z_series_pu,
    b_shunt_pu,
    ampacity_a,
    v_slack_pu: float = 1.0,
    branch_kind: Sequence[str] | None = None,
    resource_bus: dict | None = None,
) -> Network:
    """Build a :class:`Network` from per-unit branch data (pure).

    Parameters
    ----------
    bus_ids : sequence of str
        Bus identifiers (n_bus).
    bus_kv : array_like
        Nominal voltage per bus [kV].
    slack : int
        Index of the slack bus.
    base_kva : float
        Power base [kVA].
    branch_ids : sequence of str
        Branch identifiers (n_branch).
    branch_from, branch_to : array_like of int
        Terminal bus indices per branch.
    z_series_pu : array_like of complex
        Series impedance per branch [pu], non-zero.
    b_shunt_pu : array_like
        Total shunt susceptance per branch [pu] (half at each end).
    ampacity_a : array_like
        Current limit per branch at the from side [A].
    v_slack_pu : float, default 1.0
        Slack voltage magnitude [pu].
    branch_kind : sequence of str, optional
        ``"line"``/``"trafo"``/``"r_loss"`` per branch (informative).
    resource_bus : dict of str to int, optional
        Bus index of each resource.

    Returns
    -------
    Network
    """
    bus_ids = [str(b) for b in bus_ids]
    n = len(bus_ids)
    if len(set(bus_ids)) != n:
        raise ValueError("duplicate bus ids")
    if not 0 <= slack < n:
        raise ValueError(f"slack index {slack} out of range")
    f = np.asarray(branch_from, dtype=np.int64)
    t = np.asarray(branch_to, dtype=np.int64)
    z = np.asarray(z_series_pu, dtype=complex)
    b = np.asarray(b_shunt_pu, dtype=float)
    if np.any(z == 0):
        raise ValueError("branch series impedance must be non-zero")
    ys = 1.0 / z
    ysh = 0.5j * b
    rows = np.concatenate([f, t, f, t])
    cols = np.concatenate([f, t, t, f])
    vals = np.concatenate([ys + ysh, ys + ysh, -ys, -ys])
    # Always store the diagonal (also of isolated buses) so the sparsity pattern is complete.
    rows = np.concatenate([rows, np.arange(n)])
    cols = np.concatenate([cols, np.arange(n)])
    vals = np.concatenate([vals, np.zeros(n, dtype=complex)])
    ybus = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    ybus.sum_duplicates()
    ybus.sort_indices()
    bus_kv = np.asarray(bus_kv, dtype=float)
    i_base = base_kva / (SQRT3 * bus_kv[f]) if len(f) else np.zeros(0)
    kinds = list(branch_kind) if branch_kind is not None else ["line"] * len(f)
    pq = np.array([i for i in range(n) if i != slack], dtype=np.int64)
    net = Network(
        bus_ids=bus_ids,
        slack=int(slack),
        pq=pq,
        ybus=ybus,
        base_kva=float(base_kva),
        v_slack_pu=float(v_slack_pu),
        bus_kv=bus_kv,
        branch_ids=[str(x) for x in branch_ids],
        branch_from=f,
        branch_to=t,
        branch_kind=kinds,
        ampacity_a=np.asarray(ampacity_a, dtype=float),
        i_base_a=np.asarray(i_base, dtype=float),
        yf_from=ys + ysh,
        yf_to=-ys,
        z_series_pu=z,
        b_shunt_pu=b,
        resource_bus=dict(resource_bus or {}),
    )
    net._index.update({bid: i for i, bid in enumerate(bus_ids)})
    return net


def build_network(cfg) -> Network:
    """Build the :class:`Network` of a site configuration.

    Parameters
    ----------
    cfg : SiteConfig
        Validated configuration (``evdispatch.controller.config.load_config``); only ``cfg.grid`` is
        read (any object with the same attributes works, e.g. in tests).

    Returns
    -------
    Network
        Buses in configuration order; branches = lines (config order) then transformers.
    """
    grid = cfg.grid
    base_kva = float(grid.base_kva)
    bus_ids = [b.id for b in grid.buses]
    index = {b: i for i, b in enumerate(bus_ids)}
    kv = np.array([float(b.kv) for b in grid.buses])
    slacks = [i for i, b in enumerate(grid.buses) if getattr(b, "slack", False)]
    if len(slacks) != 1:
        raise ConfigError([f"grid.buses: expected exactly one slack bus, found {len(slacks)}"])
    slack = slacks[0]
    v_slack = getattr(grid.buses[slack], "v_pu", None)
    v_slack = 1.0 if v_slack is None else float(v_slack)

    problems = []
    ids, fr, to, zs, bs, amp, kinds = [], [], [], [], [], [], []
    for k, ln in enumerate(grid.lines):
        i, j = index.get(ln.from_bus), index.get(ln.to_bus)
        if i is None or j is None:
            problems.append(f"grid.lines[{k}]: unknown bus in {ln.from_bus!r}-{ln.to_bus!r}")
            continue
        if not np.isclose(kv[i], kv[j]):
            problems.append(
                f"grid.lines[{k}] ({ln.id}): ends at different voltages {kv[i]} kV / {kv[j]} kV"
            )
            continue
        z, b = line_series_pu(
            ln.r_ohm_per_km, ln.x_ohm_per_km, ln.b_us_per_km or 0.0, ln.length_km, kv[i], base_kva
        )
        ids.append(ln.id), fr.append(i), to.append(j), zs.append(complex(z)), bs.append(float(b))
        amp.append(float(ln.ampacity_a)), kinds.append("line")
    for k, tr in enumerate(getattr(grid, "transformers", None) or []):
        i, j = index.get(tr.hv), index.get(tr.lv)
        if i is None or j is None:
            problems.append(f"grid.transformers[{k}]: unknown bus in {tr.hv!r}-{tr.lv!r}")
            continue
        z = trafo_series_pu(tr.s_kva, tr.vk_pct, tr.vkr_pct, base_kva)
        ids.append(tr.id), fr.append(i), to.append(j), zs.append(complex(z)), bs.append(0.0)
        amp.append(float(tr.s_kva) / (SQRT3 * kv[i])), kinds.append("trafo")
    # resources; converter loss resistances as virtual buses + lines (appended)
    kv = list(kv)
    resource_bus = {}
    res = getattr(cfg, "resources", None)
    for kind in ("loads", "pv", "bess", "evcs"):
        for k, r in enumerate(getattr(res, kind, None) or []):
            i = index.get(r.bus)
            if i is None:
                problems.append(f"resources.{kind}[{k}].bus: unknown bus {r.bus!r}")
                continue
            r_loss = float(getattr(r, "r_loss_ohm", 0.0) or 0.0)
            if r_loss <= 0:
                resource_bus[r.id] = i
                continue
            vb = f"{r.id}:conv"
            bus_ids.append(vb)
            kv.append(kv[i])
            index[vb] = len(bus_ids) - 1
            z_base = kv[i] ** 2 / (base_kva / 1000.0)
            s_kva = getattr(r, "s_kva", None)
            ids.append(f"{r.id}:r_loss"), fr.append(i), to.append(index[vb])
            zs.append(complex(r_loss / z_base)), bs.append(0.0), kinds.append("r_loss")
            amp.append(float(s_kva) / (SQRT3 * kv[i]) if s_kva else float("inf"))
            resource_bus[r.id] = index[vb]
    if problems:
        raise ConfigError(problems)
    return network_from_arrays(
        bus_ids,
        kv,
        slack,
        base_kva,
        ids,
        fr,
        to,
        zs,
        bs,
        amp,
        v_slack_pu=v_slack,
        branch_kind=kinds,
        resource_bus=resource_bus,
    )


def nominal_injections(cfg, net: Network) -> tuple[np.ndarray, np.ndarray]:
    """Per-bus injections with every resource at its nominal value (load convention).

    Loads at ``p_peak_kw`` (``q_peak_kvar`` or 0), PV at ``-kwp``, BESS at 0, EVCS at
    ``p_max_kw`` (all at unity power factor unless a load gives ``q_peak_kvar``).

    Returns
    -------
    p_kw, q_kvar : ndarray, (n_bus,)
        [kW], [kvar].
    """
    p = np.zeros(net.n_bus)
    q = np.zeros(net.n_bus)
    res = cfg.resources

    def at(r):
        if r.id in net.resource_bus:
            return net.resource_bus[r.id]
        return net.bus_index(r.bus)

    for ld in res.loads:
        i = at(ld)
        p[i] += ld.p_peak_kw
        q[i] += ld.q_peak_kvar or 0.0
    for pv in res.pv:
        p[at(pv)] -= pv.kwp
    for ev in res.evcs:
        p[at(ev)] += ev.p_max_kw
    return p, q
