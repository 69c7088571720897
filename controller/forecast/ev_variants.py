"""EV model variants: per-feature marginals, their dependence, physical bounds and scores.

The features are fitted in a model space (:data:`TRANSFORMS`, or a transform of
:data:`TRANSFORM_OPTIONS` chosen by the site's data); a :class:`VariantModel` holds one
1-D GMM per free feature and GMMs over the normal scores of groups of features (the
dependence). :func:`plan_orders` cross-validates every order once, :func:`fit_at_orders`
fits the three variants of the paper at those orders, :func:`score_samples` scores
generated against observed sessions (A, B, R, E and KS). Which variant, transforms and
order rules a station gets is chosen in :mod:`~evdispatch.controller.forecast.ev_select`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from evdispatch.controller.forecast import metrics
from evdispatch.controller.forecast.ev_data import E_KWH_RANGE, FEATURES, derive_fleet
from evdispatch.controller.forecast.ev_data import FEATURE_INDEX as _IX
from evdispatch.controller.forecast.ev_gmm import (
    GmmBlock,
    _gmm1_cdf,
    _gmm1_grid,
    _quantiles_at,
    fit_gmm,
    order_from_table,
    select_order,
)
from evdispatch.errors import DataError

VARIANTS = ("multivariate", "univariate", "mixed")
MIN_STAY_H = 2.0 / 60.0
MAX_STAY_H = 48.0
P_MIN_KW = 1.0


@dataclass
class VariantModel:
    """One fitted variant: per-feature marginal GMMs, a dependence structure, fixed features.

    Every free feature has a 1-D GMM ``marginals[f]`` (in the transformed space of
    :data:`TRANSFORMS`, order by CV). The variants differ in the dependence of the features:
    the normal scores ``u_f = Phi^-1(F_f(x_f))`` are modelled by GMMs ``joint`` over groups
    of features (a feature in no group has independent ``u_f ~ N(0, 1)``):

    - ``univariate``: no group, all features independent;
    - ``multivariate``: one GMM over all free features (order by CV);
    - ``mixed``: one GMM per group of features correlated with Pearson ``|r| >= tol``.

    Fitting the joint GMM on normal scores rather than on the raw features lets all three
    variants share the same accurate marginals, so they differ only where the paper's
    variants differ: in the correlation between features.

    A history that measures only arrival, stay and energy (``derive="acn-fleet"``) is
    modelled on :data:`DERIVED_MODEL_FEATURES`; the capacity, SoCs and EV power of a sample
    are then derived from its energy and stay as the reader derives them from the data
    (:func:`~evdispatch.controller.forecast.ev_data.derive_fleet`), so the energy keeps the
    distribution fitted to it.
    """

    name: str
    marginals: dict[str, GmmBlock]
    joint: list[GmmBlock] = field(default_factory=list)
    fixed: dict[str, float] = field(default_factory=dict)
    features: tuple[str, ...] = FEATURES
    derive: str | None = None
    transforms: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        self._grids: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.transforms = {f: self.transforms.get(f, TRANSFORMS[f]) for f in self.features}

    @property
    def order_label(self) -> str:
        """Orders as text: the joint GMM order(s), or the marginal orders (univariate)."""
        if self.name == "univariate" or not self.joint:
            return ",".join(f"{f}:{b.order}" for f, b in self.marginals.items())
        if len(self.joint) == 1 and len(self.joint[0].features) == len(self.marginals):
            return str(self.joint[0].order)
        return ",".join("+".join(b.features) + f":{b.order}" for b in self.joint)

    def _inverse_marginal(self, f: str, p: np.ndarray) -> np.ndarray:
        if f not in self._grids:
            self._grids[f] = _gmm1_grid(self.marginals[f])
        grid, cdf = self._grids[f]
        return np.interp(p, cdf, grid)

    def sample_raw(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Unchecked samples in feature units; SoCs censored to [0, 1]."""
        from scipy.special import ndtr

        cols: dict[str, np.ndarray] = {}
        scores: dict[str, np.ndarray] = {}
        for b in self.joint:
            u = b.sample(n, rng)
            for j, f in enumerate(b.features):
                scores[f] = u[:, j]
        for f, m in self.marginals.items():
            if self.name == "univariate" or f not in scores:
                z = m.sample(n, rng)[:, 0]
            else:
                z = self._inverse_marginal(f, ndtr(scores[f]))
            cols[f] = inverse_transform(self.transforms[f], z)
        for f, v in self.fixed.items():
            cols[f] = np.full(n, v)
        if self.derive == "acn-fleet":
            e_kwh, soc_a, soc_t, p_max = derive_fleet(cols["e_need_kwh"], cols["stay_h"], rng)
            cols.update(e_kwh=e_kwh, soc_arrival=soc_a, soc_target=soc_t, p_max_kw=p_max)
        out = np.column_stack([cols[f] for f in FEATURES])
        for f in ("soc_arrival", "soc_target"):
            out[:, _IX[f]] = np.clip(out[:, _IX[f]], 0.0, 1.0)
        return out

    def sample(self, n: int, rng: np.random.Generator, max_rounds: int = 30) -> np.ndarray:
        """``n`` sessions' features within the physical bounds, shape (n, len(FEATURES))."""
        out = np.empty((0, len(FEATURES)))
        need = n
        for _ in range(max_rounds):
            if need <= 0:
                break
            cand = self.sample_raw(int(need * 1.3) + 8, rng)
            ok = _within_bounds(cand)
            out = np.vstack([out, cand[ok][:need]])
            need = n - out.shape[0]
        if need > 0:
            out = np.vstack([out, _clip_bounds(self.sample_raw(need, rng))])
        return out[:n]

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "transforms": dict(self.transforms),
            "marginals": {f: b.to_dict() for f, b in self.marginals.items()},
            "joint": [b.to_dict() for b in self.joint],
            "fixed": dict(self.fixed),
            "features": list(self.features),
            "derive": self.derive,
        }

    @classmethod
    def from_dict(cls, d: dict) -> VariantModel:
        name = str(d["name"])
        if name not in VARIANTS:
            raise DataError(f"unknown EV model variant {name!r}")
        derive = d.get("derive")
        if derive not in DERIVATIONS:
            raise DataError(f"EV variant {name}: unknown derivation {derive!r}")
        feats = tuple(d.get("features", DERIVATIONS[derive]))
        if feats != DERIVATIONS[derive]:
            raise DataError(f"EV variant {name}: features {list(feats)} with derivation "
                            f"{derive!r} (expected {list(DERIVATIONS[derive])})")
        trans = {str(f): str(t) for f, t in d.get("transforms", {}).items()}
        bad = {f: t for f, t in trans.items()
               if f not in feats or t not in TRANSFORM_OPTIONS.get(f, (TRANSFORMS[f],))}
        if bad:
            raise DataError(f"EV variant {name}: unknown transform(s) {bad} (allowed: "
                            f"{ {f: TRANSFORM_OPTIONS.get(f, (TRANSFORMS[f],)) for f in feats} })")
        marg = {str(f): GmmBlock.from_dict(b) for f, b in d["marginals"].items()}
        joint = [GmmBlock.from_dict(b) for b in d.get("joint", [])]
        fixed = {str(k): float(v) for k, v in d.get("fixed", {}).items()}
        if sorted([*marg, *fixed]) != sorted(feats) or set(marg) & set(fixed):
            raise DataError(f"EV variant {name}: features {[*marg, *fixed]} != {list(feats)}")
        in_joint = [f for b in joint for f in b.features]
        if len(in_joint) != len(set(in_joint)) or not set(in_joint) <= set(marg):
            raise DataError(f"EV variant {name}: bad joint feature groups {in_joint}")
        if any(b.means.shape[1] != 1 for b in marg.values()):
            raise DataError(f"EV variant {name}: marginal GMMs must be 1-D")
        return cls(name, marg, joint, fixed, feats, derive, trans)



#: Per-feature transform under which the GMMs are fitted: ``log`` for the positive, skewed
#: features (so samples are positive and the right tails are fitted with few components),
#: ``identity`` for the time of day and the SoCs (the SoCs are censored to [0, 1] when
#: sampling: a sample above 1 is a full battery, which reproduces the point mass of
#: sessions charged to 100 %). (Representing the target SoC by the log energy demand was
#: tried: it fits a synthetic energy better but the DESL held-out energy KS worse, because
#: the censoring at full battery then cuts the energy of too many samples.)
TRANSFORMS: dict[str, str] = {
    "arrival_h": "identity",
    "stay_h": "log",
    "soc_arrival": "identity",
    "soc_target": "identity",
    "e_kwh": "log",
    "p_max_kw": "log",
    "e_need_kwh": "log",
}
#: Transforms a site's own data may choose instead of the default (``evdispatch.controller.
#: forecast.ev_select``): the stay untransformed (a workplace stay of 5-9 h is nearly
#: symmetric, where the log skews it to the left), the arrival as the logit of the share
#: of the day (samples stay inside the day, and a peak near midnight keeps its shape).
TRANSFORM_OPTIONS: dict[str, tuple[str, ...]] = {
    "arrival_h": ("identity", "logit-day"),
    "stay_h": ("log", "identity"),
}
_DAY_H = 24.0


def forward_transform(name: str, x: np.ndarray) -> np.ndarray:
    """Model-space values of feature values ``x`` under the transform ``name``."""
    x = np.asarray(x, dtype=float)
    if name == "log":
        return np.log(np.maximum(x, 1e-9))
    if name == "logit-day":
        share = np.clip(x / _DAY_H, 1e-5, 1.0 - 1e-5)
        return np.log(share / (1.0 - share))
    if name == "identity":
        return x
    raise DataError(f"unknown EV feature transform {name!r}")


def inverse_transform(name: str, z: np.ndarray) -> np.ndarray:
    """Feature values of model-space values ``z`` (inverse of :func:`forward_transform`)."""
    z = np.asarray(z, dtype=float)
    if name == "log":
        return np.exp(np.clip(z, -50.0, 50.0))
    if name == "logit-day":
        return _DAY_H / (1.0 + np.exp(-np.clip(z, -50.0, 50.0)))
    if name == "identity":
        return z
    raise DataError(f"unknown EV feature transform {name!r}")


#: Modelled features of a history that measures only arrival, stay and delivered energy.
DERIVED_MODEL_FEATURES: tuple[str, ...] = ("arrival_h", "stay_h", "e_need_kwh")
#: Derivation (``EvHistory.derived``) -> modelled features.
DERIVATIONS: dict[str | None, tuple[str, ...]] = {None: FEATURES,
                                                  "acn-fleet": DERIVED_MODEL_FEATURES}
_LOG_COLS = [i for i, f in enumerate(FEATURES) if TRANSFORMS[f] == "log"]


def model_columns(x: np.ndarray, features: tuple[str, ...]) -> np.ndarray:
    """Columns of the modelled ``features`` [feature units] of session rows (n, len(FEATURES))."""
    cols = []
    for f in features:
        if f == "e_need_kwh":
            cols.append((x[:, _IX["soc_target"]] - x[:, _IX["soc_arrival"]]) * x[:, _IX["e_kwh"]])
        else:
            cols.append(x[:, _IX[f]])
    return np.column_stack(cols)


def to_model_space(x: np.ndarray) -> np.ndarray:
    """Forward :data:`TRANSFORMS` of session features (n, len(FEATURES))."""
    x = np.asarray(x, dtype=float)
    z = x.copy()
    z[:, _LOG_COLS] = np.log(np.maximum(x[:, _LOG_COLS], 1e-9))
    return z


def from_model_space(z: np.ndarray) -> np.ndarray:
    """Inverse :data:`TRANSFORMS` (n, len(FEATURES)); the target SoC is not clipped here."""
    x = np.array(z, dtype=float, copy=True)
    x[:, _LOG_COLS] = np.exp(np.clip(x[:, _LOG_COLS], -50.0, 50.0))
    return x


def _within_bounds(x: np.ndarray) -> np.ndarray:
    a = x[:, _IX["arrival_h"]]
    s = x[:, _IX["stay_h"]]
    sa = x[:, _IX["soc_arrival"]]
    st = x[:, _IX["soc_target"]]
    e = x[:, _IX["e_kwh"]]
    p = x[:, _IX["p_max_kw"]]
    return (
        (a >= 0)
        & (a < 24)
        & (s >= MIN_STAY_H)
        & (s <= MAX_STAY_H)
        & (sa >= 0)
        & (st <= 1)
        & (st >= sa)
        & (e >= E_KWH_RANGE[0])
        & (e <= E_KWH_RANGE[1])
        & (p >= P_MIN_KW)
    )


def _clip_bounds(x: np.ndarray) -> np.ndarray:
    x = x.copy()
    x[:, _IX["arrival_h"]] = np.clip(x[:, _IX["arrival_h"]], 0.0, 24.0 - 1e-6)
    x[:, _IX["stay_h"]] = np.clip(x[:, _IX["stay_h"]], MIN_STAY_H, MAX_STAY_H)
    x[:, _IX["soc_arrival"]] = np.clip(x[:, _IX["soc_arrival"]], 0.0, 1.0)
    x[:, _IX["soc_target"]] = np.clip(x[:, _IX["soc_target"]], x[:, _IX["soc_arrival"]], 1.0)
    x[:, _IX["e_kwh"]] = np.clip(x[:, _IX["e_kwh"]], *E_KWH_RANGE)
    x[:, _IX["p_max_kw"]] = np.maximum(x[:, _IX["p_max_kw"]], P_MIN_KW)
    return x


#: Features scored by A, B, R, E and KS: the session features plus the energy demand and the
#: departure (arrival + stay [h since the local midnight of the arrival day]), which only a
#: model of the joint distribution gets right.
SCORE_FEATURES: tuple[str, ...] = (*FEATURES, "e_need_kwh", "departure_h")


def _score_columns(x: np.ndarray) -> np.ndarray:
    e_need = (x[:, _IX["soc_target"]] - x[:, _IX["soc_arrival"]]) * x[:, _IX["e_kwh"]]
    return np.column_stack([x, e_need, x[:, _IX["arrival_h"]] + x[:, _IX["stay_h"]]])


def score_samples(x_obs: np.ndarray, x_gen: np.ndarray, weights=(1.0, 1.0, 1.0)) -> dict:
    """A, B, R, E and per-feature KS p-values of generated against observed sessions.

    Observation ``x`` and forecast ``y`` vectors of a feature are paired by quantile: ``x``
    is the sorted observations (K values) and ``y`` the quantiles of the generated sample at
    the same plotting positions ``(k + 0.5) / K``. KS is the two-sample test between the
    observations and the whole generated sample.

    Parameters
    ----------
    x_obs, x_gen : ndarray, shape (n, len(FEATURES))
        Observed and generated session features.
    weights : (w1, w2, w3)
        Weights of E.

    Returns
    -------
    dict
        ``A, B, R, E`` [%], ``ks_p`` (dict feature -> p-value, over :data:`SCORE_FEATURES`),
        ``ks_p_min`` and ``ks_passed`` (number of features with p >= 0.05).
    """
    so = _score_columns(np.asarray(x_obs, float))
    sg = _score_columns(np.asarray(x_gen, float))
    k = so.shape[0]
    xs, ys, ks = [], [], {}
    for j, name in enumerate(SCORE_FEATURES):
        xo = np.sort(so[:, j])
        xs.append(xo)
        ys.append(_quantiles_at(sg[:, j], k))
        ks[name] = metrics.ks_test(so[:, j], sg[:, j])[1]
    res = metrics.error_e(xs, ys, weights)
    pvals = np.array(list(ks.values()))
    res["ks_p"] = ks
    res["ks_p_min"] = float(np.nanmin(pvals)) if np.isfinite(pvals).any() else float("nan")
    res["ks_passed"] = int(np.sum(pvals >= 0.05))
    return res


def dequantize(
    x: np.ndarray, resolution: dict[str, float], rng: np.random.Generator
) -> np.ndarray:
    """Spread values recorded on a grid (e.g. whole minutes, whole percent) uniformly
    within +-half a step, so that a continuous density is fitted and tested against
    continuous values rather than spikes. Only values lying on the grid are moved; SoCs of
    exactly 0 or 1 (real point masses: empty, full) are kept.

    Parameters
    ----------
    x : ndarray, shape (n, len(FEATURES))
    resolution : dict
        Feature -> grid step [feature units].
    rng : numpy Generator
    """
    x = np.array(x, dtype=float, copy=True)
    for f, q in resolution.items():
        if f not in _IX or not q > 0:
            continue
        col = x[:, _IX[f]]
        on_grid = np.abs(col / q - np.round(col / q)) < 1e-6
        if f.startswith("soc"):
            on_grid &= (col > 0) & (col < 1)
        jit = rng.uniform(-0.5 * q, 0.5 * q, size=col.size)
        col = np.where(on_grid, col + jit, col)
        if f == "stay_h":
            col = np.maximum(col, MIN_STAY_H)
        if f.startswith("soc"):
            col = np.clip(col, 0.0, 1.0)
        x[:, _IX[f]] = col
    sa, st = _IX["soc_arrival"], _IX["soc_target"]
    x[:, st] = np.maximum(x[:, st], x[:, sa])
    return x


def _split_by_correlation(x: np.ndarray, names: list[str], tol: float) -> list[list[str]]:
    """Connected groups of features with Pearson ``|r| >= tol`` (singletons included)."""
    d = len(names)
    if d == 1:
        return [names]
    r = np.corrcoef(x, rowvar=False)
    adj = np.abs(r) >= tol
    seen = [False] * d
    groups = []
    for i in range(d):
        if seen[i]:
            continue
        stack, comp = [i], []
        seen[i] = True
        while stack:
            u = stack.pop()
            comp.append(u)
            for v in range(d):
                if not seen[v] and adj[u, v]:
                    seen[v] = True
                    stack.append(v)
        groups.append([names[j] for j in sorted(comp)])
    return groups



@dataclass
class OrderPlan:
    """What a day-type group's fit decides once on its training sessions.

    The constants, the CV order table of every free feature's marginal under each of its
    allowed transforms (:data:`TRANSFORM_OPTIONS`), the feature groups of the joint GMMs
    (all free features for ``multivariate``; Pearson-linked groups for ``mixed``) and their
    CV order tables. A choice of transforms and order rules
    (:mod:`~evdispatch.controller.forecast.ev_select`) then fixes every order without a new
    cross-validation, so that many candidates can be refitted on inner folds cheaply.
    """

    features: tuple[str, ...]
    derive: str | None
    const: dict[str, float]
    free: list[str]
    marg_tables: dict[tuple[str, str], list]
    mixed: list[tuple[str, ...]]
    joint_tables: dict[tuple[str, ...], list]


def plan_orders(
    x: np.ndarray, orders, folds: int, corr_tol: float, seed: int, derive: str | None = None
) -> OrderPlan:
    """CV order tables of one group's sessions x (n, len(FEATURES)) (see :class:`OrderPlan`).

    The joint tables are computed on the normal scores of the default transforms with the
    one-standard-error marginal orders: the normal scores ``Phi^-1(F(x))`` of a well-fitted
    marginal do not depend on the transform, so the joint orders carry over.
    """
    from scipy.special import ndtri

    feats = DERIVATIONS[derive]
    xf = model_columns(x, feats)
    sd = xf.std(axis=0)
    const = {
        f: float(xf[0, i])
        for i, f in enumerate(feats)
        if sd[i] <= 1e-9 * max(1.0, abs(xf[0, i]))
    }
    free = [f for f in feats if f not in const]
    tables: dict[tuple[str, str], list] = {}
    u = np.empty((x.shape[0], len(free)))
    for j, f in enumerate(free):
        raw = xf[:, [feats.index(f)]]
        for tr in TRANSFORM_OPTIONS.get(f, (TRANSFORMS[f],)):
            _, tables[(f, tr)] = select_order(forward_transform(tr, raw), orders=orders,
                                              folds=folds, seed=seed)
        col = forward_transform(TRANSFORMS[f], raw)
        blk = fit_gmm(col, order_from_table(tables[(f, TRANSFORMS[f])], 1.0), seed=seed,
                      features=(f,))
        u[:, j] = ndtri(np.clip(_gmm1_cdf(blk, col[:, 0]), 1e-6, 1 - 1e-6))
    mixed: list[tuple[str, ...]] = []
    joint_tables: dict[tuple[str, ...], list] = {}
    if len(free) >= 2:
        mixed = [tuple(g) for g in _split_by_correlation(u, free, corr_tol) if len(g) >= 2]
        for names in [tuple(free), *mixed]:
            if names not in joint_tables:
                cols = [free.index(f) for f in names]
                _, joint_tables[names] = select_order(u[:, cols], orders=orders, folds=folds,
                                                      seed=seed, se_factor=0.0)
    return OrderPlan(feats, derive, const, free, tables, mixed, joint_tables)


def fit_at_orders(
    x: np.ndarray,
    plan: OrderPlan,
    transforms: dict[str, str],
    marginal_se: float,
    joint_se: float,
    seed: int,
    cache: dict | None = None,
) -> dict[str, VariantModel]:
    """The three variants fitted on x (n, len(FEATURES)) at the orders of ``plan``.

    Parameters
    ----------
    transforms : dict
        Feature -> transform (default :data:`TRANSFORMS` for a feature not in it).
    marginal_se, joint_se : float
        Standard-error factors of the order rule (:func:`order_from_table`) of the
        marginal and the joint GMMs (1: one-standard-error rule, 0: the plain minimum).
    cache : dict, optional
        Blocks already fitted on the same x (shared between candidates).

    Returns
    -------
    dict
        Variant name -> :class:`VariantModel`.
    """
    from scipy.special import ndtri

    cache = {} if cache is None else cache
    n = x.shape[0]
    feats = plan.features
    trans = {f: transforms.get(f, TRANSFORMS[f]) for f in feats}
    xf = model_columns(x, feats)
    marg: dict[str, GmmBlock] = {}
    u = np.empty((n, len(plan.free)))
    for j, f in enumerate(plan.free):
        col = forward_transform(trans[f], xf[:, [feats.index(f)]])
        k = min(order_from_table(plan.marg_tables[(f, trans[f])], marginal_se), n)
        key = ("m", f, trans[f], k)
        if key not in cache:
            blk = fit_gmm(col, k, seed=seed, features=(f,))
            score = ndtri(np.clip(_gmm1_cdf(blk, col[:, 0]), 1e-6, 1 - 1e-6))
            cache[key] = (blk, score)
        marg[f], u[:, j] = cache[key]
    marg_key = tuple((f, trans[f], marg[f].order) for f in plan.free)

    def joint(names: tuple[str, ...]) -> GmmBlock:
        k = min(order_from_table(plan.joint_tables[names], joint_se), n)
        key = ("j", marg_key, names, k)
        if key not in cache:
            cols = [plan.free.index(f) for f in names]
            cache[key] = fit_gmm(u[:, cols], k, seed=seed, features=names)
        return cache[key]

    const, der = dict(plan.const), plan.derive
    out = {"univariate": VariantModel("univariate", marg, [], const, feats, der, trans)}
    multi = [joint(tuple(plan.free))] if len(plan.free) >= 2 else []
    out["multivariate"] = VariantModel("multivariate", marg, multi, const, feats, der, trans)
    out["mixed"] = VariantModel("mixed", marg, [joint(g) for g in plan.mixed], const, feats,
                                der, trans)
    return out
