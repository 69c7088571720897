"""The inputs of the day-ahead scenario LP as pure arrays (paper Sec. III-B).

Sign convention: LOAD convention everywhere. A positive BESS power charges the battery
(``soc_t = soc_{t-1} + p_t dt / E``), EV plug powers are >= 0 (no V2G), the GCP power
``p0 > 0`` is an import.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

#: Lazily generated constraint families, in the order used by the diagnostics.
LAZY_FAMILIES = ("bess_polygon", "voltage", "current", "gcp_polygon", "gcp_pf")
#: The lazy families of the grid (all but the converter polygons).
GRID_FAMILIES = LAZY_FAMILIES[1:]

#: Relative feasibility tolerance of the lazy-row check (HiGHS' primal tolerance is 1e-7).
FEAS_TOL = 1e-6


@dataclass(frozen=True)
class BessParams:
    """One battery. ``bus`` indexes the controllable-bus axis of :class:`GridModel`."""

    id: str
    bus: int
    e_kwh: float
    s_kva: float
    soc_min: float
    soc_max: float
    soc_init: float


@dataclass(frozen=True)
class EvcsParams:
    """One charging station: station power limit [kW] and the number of plugs ``n_plugs``."""

    id: str
    bus: int
    p_max_kw: float
    n_plugs: int
    max_active_plugs: int


@dataclass(frozen=True)
class EvWindow:
    """One EV session discretized on the plan's slots.

    ``k0 .. k1-1`` are the slots it is connected in; ``p_max_kw`` (k1-k0,) is the slot-average
    power cap [kW] (the EV/plug limit times the connected fraction of the slot).
    """

    station: int
    plug: str
    k0: int
    k1: int
    p_max_kw: np.ndarray
    e_kwh: float
    soc_arrival: float
    soc_target: float
    session_index: int = -1


@dataclass
class GridModel:
    """Affine (LOPF) model of the grid quantities in the controllable injections.

    For every (scenario s, slot t) a quantity X is ``X = X_c + dX_dp @ P_c + dX_dq @ Q_c``
    where ``P_c, Q_c`` [kW, kvar] are the controllable injections (load convention) summed per
    controllable bus (axis ``n_c``, buses ``ctrl_bus``). Constants are the value at zero
    controllable injection. Shapes: ``p0_c`` (S, T) [kW], ``dp0_dp`` (S, T, n_c) [kW/kW],
    ``v_c`` (S, T, n_v) [pu], ``dv_dp`` (S, T, n_v, n_c) [pu/kW], ``i_c`` (S, T, n_br) [A],
    ``di_dp`` (S, T, n_br, n_c) [A/kW].
    """

    ctrl_bus: list[str]
    p0_c: np.ndarray
    q0_c: np.ndarray
    dp0_dp: np.ndarray
    dp0_dq: np.ndarray
    dq0_dp: np.ndarray
    dq0_dq: np.ndarray
    v_c: np.ndarray | None = None
    dv_dp: np.ndarray | None = None
    dv_dq: np.ndarray | None = None
    v_min_pu: np.ndarray | None = None
    v_max_pu: np.ndarray | None = None
    i_c: np.ndarray | None = None
    di_dp: np.ndarray | None = None
    di_dq: np.ndarray | None = None
    i_max_a: np.ndarray | None = None
    gcp_s_max_kva: float = np.inf
    gcp_pf_min: float = 0.0
    #: sign of p0 at the operating point (S, T), selects the PF wedge when gcp_pf_min > 0
    p0_sign: np.ndarray | None = None

    @classmethod
    def lossless(cls, p_unc_kw, q_unc_kvar, n_c, gcp_s_max_kva=np.inf, gcp_pf_min=0.0):
        """Copper-plate model: p0 = sum of all injections (no voltage/current rows)."""
        p_unc_kw = np.asarray(p_unc_kw, float)
        S, T = p_unc_kw.shape
        one = np.ones((S, T, n_c))
        zero = np.zeros((S, T, n_c))
        return cls(
            ctrl_bus=[str(c) for c in range(n_c)],
            p0_c=p_unc_kw,
            q0_c=np.asarray(q_unc_kvar, float),
            dp0_dp=one,
            dp0_dq=zero,
            dq0_dp=zero.copy(),
            dq0_dq=one.copy(),
            gcp_s_max_kva=gcp_s_max_kva,
            gcp_pf_min=gcp_pf_min,
        )


@dataclass(frozen=True)
class Alphas:
    """Objective weights (cfg.dayahead.weights)."""

    disp: float = 1.0
    q: float = 0.01
    evcs: float = 1.0
    bess: float = 0.01
    #: per kvar of battery reactive power (ours, not the paper's): without it the batteries'
    #: q is free and the LP degenerate (two batteries can exchange reactive power at no cost)
    bess_q: float = 0.0

    @classmethod
    def of(cls, weights) -> Alphas:
        """The weights of an object with one attribute per field (``cfg.dayahead.weights``)."""
        return cls(**{f.name: float(getattr(weights, f.name)) for f in fields(cls)})


@dataclass(frozen=True)
class TrustRegion:
    """A box around a previous solution on the controllable injection columns.

    Sequential linear programming: the LOPF is exact at its operating point and its error grows
    with the square of the distance from it, so the LOPF iterations bound how far the
    injections may move from the previous LP solution. ``center[s]`` is that solution's
    column vector of scenario ``s`` (the block layout does not change between LOPF
    iterations); every injection column stays within ``frac`` of its device rating (BESS
    ``s_kva``, the plug's ``p_max_kw``) of the center.
    """

    center: list
    frac: float


@dataclass
class ProblemData:
    """Everything the LP needs, as arrays. ``weights`` (S,) sum to one.

    The objective is the scenario expectation of
    ``alpha_disp sum_t |p_disp - p0| + alpha_q sum_t |q0| + alpha_bess sum_t |p_bess|
    + alpha_bess_q sum_t |q_bess| + alpha_evcs (sum_ev shortfall_kwh / dt_h + 1/((T-1) L) sum |delta p_ev|)``:
    the SoC shortfall at departure is turned into an equivalent power (kWh per slot, the paper's
    "terms of the same nature"), the charging-power variation carries the paper's
    ``1/((T-1) L_i)`` factor. ``ev_shortfall_cost``, ``ev_shortfall_per_plug`` and
    ``ev_cost_scale`` give the paper's own scalings of the EV terms instead
    (``cfg.dayahead.formulation``).
    """

    dt_s: float
    weights: np.ndarray
    alphas: Alphas
    bess: list[BessParams]
    evcs: list[EvcsParams]
    ev: list[list[EvWindow]]
    grid: GridModel
    p_disp_max_kw: float = 1e4
    polygon_sides: int = 16
    bess_soc_terminal: bool = True
    #: the terminal SoC floor instead of each battery's soc_init (None: soc_init), so that a
    #: day that starts high may end lower (no ratchet over consecutive days)
    bess_soc_terminal_ref: float | None = None
    #: cost of a unit of EV SoC short at departure, times alpha_evcs: "energy" = E / dt_h (the
    #: kWh short per slot, ours), "soc" = 1 / dt_h (the paper's 3600 / dt, no battery energy)
    ev_shortfall_cost: str = "energy"
    #: the shortfall cost divided by the station's plug count L_i (the paper's)
    ev_shortfall_per_plug: bool = False
    #: factor on the EV terms alone (the paper's 1 / |Omega| beside grid and BESS sums)
    ev_cost_scale: float = 1.0
    #: constraint families switched off (used by the infeasibility diagnosis)
    disabled: frozenset = frozenset()
    #: optional fixed dispatch plan (T,) (e.g. evaluation of the "no control" DP)
    p_disp_fixed: np.ndarray | None = None
    #: optional trust region on the injections (LOPF iterations after the first)
    trust: TrustRegion | None = None

    @property
    def n_scenarios(self) -> int:
        return int(np.asarray(self.weights).shape[0])

    @property
    def n_slots(self) -> int:
        return int(self.grid.p0_c.shape[1])

    @property
    def dt_h(self) -> float:
        return self.dt_s / 3600.0
