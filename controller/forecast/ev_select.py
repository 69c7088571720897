"""The EV model's choices made by a station's own training days (inner folds).

What the model of a station may vary, the candidates (:func:`candidates`):

- the variant: ``univariate``, ``multivariate`` or ``mixed`` (:class:`VariantModel`);
- the transform of the features that have options (:data:`TRANSFORM_OPTIONS`: the stay as
  log or as is, the arrival as is or as the logit of the share of the day);
- the order rule of the marginal and of the joint GMMs: the one-standard-error rule or the
  plain minimum of the CV MAE (the orders themselves come from the paper's G-fold CV on
  the training sessions, :func:`~evdispatch.controller.forecast.ev_variants.plan_orders`);
- the session-count model (:data:`COUNT_MODELS`): the empirical counts of the fine day
  type, of the day-type group or of all days.

The choice: the training days are split into :data:`INNER_FOLDS` folds by day (seeded);
every candidate is refitted on the other folds' sessions at the orders of the plan and
generates the sessions of each fold's days (the fold's size and mix of day types, times
:data:`PER_SESSION`); the criterion is the mean over folds of the sum over the checked
features (arrival, departure, stay, energy demand) of the two-sample KS distance scaled by
``sqrt(n m / (n + m))``, the statistic behind the held-out KS p-value. The choice is the
first candidate within one standard error of the smallest (:func:`one_se_pick`; the
former fixed model comes first, so it is kept unless the folds show a better one). The
count model is chosen the same way on the folds' daily counts. Nothing but the training
history enters, so the held-out days of a validation cannot change the choice, and the
same seed gives the same choice.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np
import pandas as pd

from evdispatch.controller.forecast.ev_data import FEATURES
from evdispatch.controller.forecast.ev_variants import (
    TRANSFORM_OPTIONS,
    TRANSFORMS,
    VARIANTS,
    OrderPlan,
    VariantModel,
    fit_at_orders,
)

#: Folds of the training days for the choice.
INNER_FOLDS = 3
#: Generated sessions per observed session of an inner fold (the criterion's sample noise
#: then stays below the differences between candidates).
PER_SESSION = 3
#: Session-count models: the empirical daily counts of the day's fine type (``type``), of
#: its day-type group (``group``) or of every day (``pooled``).
COUNT_MODELS: tuple[str, ...] = ("group", "type", "pooled")
#: Fewest training rows of a group in an inner fold; below, the group is fitted on all its rows.
MIN_ROWS = 20
#: Session quantities of the criterion (as checked by ``validate-forecast``).
CHECKED: tuple[str, ...] = ("arrival_h", "departure_h", "stay_h", "e_need_kwh")


@dataclass(frozen=True)
class FitChoice:
    """One candidate of the session model (see the module docstring).

    Attributes
    ----------
    variant : str
        One of :data:`VARIANTS`.
    transforms : tuple of (feature, transform)
        Transforms of the features with options; the others keep :data:`TRANSFORMS`.
    marginal_se, joint_se : float
        Standard-error factors of the order rules (1: one-standard-error, 0: minimum).
    """

    variant: str = "multivariate"
    transforms: tuple[tuple[str, str], ...] = ()
    marginal_se: float = 1.0
    joint_se: float = 0.0

    def transform_map(self) -> dict[str, str]:
        return dict(self.transforms)

    @property
    def fit_key(self) -> tuple:
        """What the fitted blocks depend on (the variant only picks among them)."""
        return (self.transforms, self.marginal_se, self.joint_se)

    def to_dict(self) -> dict:
        return {"variant": self.variant, "transforms": dict(self.transforms),
                "marginal_se": self.marginal_se, "joint_se": self.joint_se}


def candidates(features: tuple[str, ...]) -> list[FitChoice]:
    """Every candidate for the modelled ``features``, the default (:class:`FitChoice`) first."""
    opt = [f for f in features if f in TRANSFORM_OPTIONS]
    out = []
    for combo in product(*(TRANSFORM_OPTIONS[f] for f in opt)):
        trans = tuple(zip(opt, combo, strict=True))
        for mse in (1.0, 0.0):
            out.append(FitChoice("univariate", trans, mse, 0.0))
            for variant in ("multivariate", "mixed"):
                for jse in (0.0, 1.0):
                    out.append(FitChoice(variant, trans, mse, jse))
    default = FitChoice("multivariate", tuple((f, TRANSFORMS[f]) for f in opt), 1.0, 0.0)
    out.remove(default)
    return [default, *out]


def inner_folds(days, k: int = INNER_FOLDS, seed: int = 0) -> list[tuple[set, set]]:
    """``k`` (train days, test days) pairs; every day is tested once (seeded permutation)."""
    days = sorted(days)
    perm = np.random.default_rng(seed).permutation(len(days))
    parts = np.array_split(perm, k)
    out = []
    for g in range(k):
        test = {days[i] for i in parts[g]}
        out.append(({d for d in days if d not in test}, test))
    return out


def ks_z(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample KS distance times ``sqrt(n m / (n + m))`` (0 for an empty sample).

    The scaling makes folds of different sizes comparable: it is the statistic whose
    distribution under the null hypothesis does not depend on the sample sizes.
    """
    a = np.sort(np.asarray(a, float))
    b = np.sort(np.asarray(b, float))
    if a.size == 0 or b.size == 0:
        return 0.0
    grid = np.concatenate([a, b])
    d = np.max(np.abs(np.searchsorted(a, grid, "right") / a.size
                      - np.searchsorted(b, grid, "right") / b.size))
    return float(d * np.sqrt(a.size * b.size / (a.size + b.size)))


def checked_columns(x: np.ndarray) -> dict[str, np.ndarray]:
    """Arrival [h], departure [h since the arrival day's midnight], stay [h] and energy
    demand [kWh] of session rows (n, len(FEATURES))."""
    ix = {f: i for i, f in enumerate(FEATURES)}
    a, s = x[:, ix["arrival_h"]], x[:, ix["stay_h"]]
    e = (x[:, ix["soc_target"]] - x[:, ix["soc_arrival"]]) * x[:, ix["e_kwh"]]
    return {"arrival_h": a, "departure_h": a + s, "stay_h": s, "e_need_kwh": e}


@dataclass
class GroupData:
    """One day-type group's training rows as the fit sees them (dequantized, subsampled)."""

    x: np.ndarray
    days: np.ndarray
    plan: OrderPlan


def choose_session_model(
    groups: dict[str, GroupData],
    day_type_group: dict[str, str],
    sessions: pd.DataFrame,
    days,
    seed: int,
    cands: list[FitChoice] | None = None,
) -> tuple[FitChoice, list[dict]]:
    """The candidate with the smallest inner-fold criterion (module docstring).

    Parameters
    ----------
    groups : dict
        Group key -> :class:`GroupData` of the training history.
    day_type_group : dict
        Fine day type -> group key.
    sessions : DataFrame
        The training history's sessions (``day``, ``day_type`` and :data:`FEATURES`).
    days : iterable of dates
        The training history's observed days.
    seed : int
        Seed of the folds, the fits and the generated samples.
    cands : list of FitChoice, optional
        Default :func:`candidates` of the groups' features.

    Returns
    -------
    (FitChoice, list of dict)
        The choice and one row per candidate (``criterion`` and its parts per feature).
    """
    if cands is None:
        cands = candidates(next(iter(groups.values())).plan.features)
    cells = {c: [] for c in cands}  # the KS z of every (fold, feature), per candidate
    folds = inner_folds(days, INNER_FOLDS, seed)
    for fold, (_train_days, test_days) in enumerate(folds):
        test = sessions[sessions["day"].isin(test_days)]
        if test.empty:
            continue
        obs = checked_columns(test[list(FEATURES)].to_numpy(float))
        need = test.groupby("day_type").size()
        fitted: dict[tuple, dict[str, dict[str, VariantModel]]] = {}
        caches = {key: {} for key in groups}
        for c in cands:
            if c.fit_key not in fitted:
                fitted[c.fit_key] = {}
                for key, g in groups.items():
                    keep = ~np.isin(g.days, list(test_days))
                    if keep.sum() < MIN_ROWS:  # a group with too few other days keeps all
                        keep[:] = True
                    fitted[c.fit_key][key] = fit_at_orders(
                        g.x[keep], g.plan, c.transform_map(), c.marginal_se, c.joint_se,
                        seed, caches[key])
            # the same random stream for every candidate of a variant (common random
            # numbers): the criterion then differs by the fit, not by the draw
            rng = np.random.default_rng([seed, fold, VARIANTS.index(c.variant)])
            gen = [fitted[c.fit_key][day_type_group[t]][c.variant].sample(
                int(n) * PER_SESSION, rng) for t, n in need.items()]
            cols = checked_columns(np.vstack(gen))
            cells[c] += [ks_z(obs[f], cols[f]) for f in CHECKED]
    z = np.array([cells[c] for c in cands])  # (candidate, fold x feature)
    pick = one_se_pick(z)
    nf = len(CHECKED)
    rows = [{**c.to_dict(), "criterion": float(z[i].mean() * nf),
             **{f"ks_z_{f}": float(z[i, j::nf].mean()) for j, f in enumerate(CHECKED)},
             "chosen": i == pick} for i, c in enumerate(cands)]
    return cands[pick], rows


def one_se_pick(z: np.ndarray) -> int:
    """The first candidate whose mean criterion is within one standard error of the best.

    ``z`` (candidates, cells): the criterion of every candidate in the same cells (inner
    fold x feature). The standard error is that of the mean paired difference to the best
    candidate over the cells. Taking the first such candidate (the former model comes
    first) keeps a choice that the inner folds cannot tell apart from the best, so that a
    candidate does not win on the noise of the folds (there are tens of candidates).
    """
    z = np.asarray(z, dtype=float)
    mean = z.mean(axis=1)
    best = int(np.argmin(mean))
    diff = z - z[best]
    se = diff.std(axis=1, ddof=1) / np.sqrt(z.shape[1]) if z.shape[1] > 1 else 0.0 * mean
    return int(np.flatnonzero(mean - mean[best] <= se + 1e-12)[0])


def count_distribution(day_counts: pd.DataFrame, model: str, day_type: str,
                       group_types: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Empirical daily session counts (values, probabilities) of a count model.

    ``type`` takes the days of ``day_type`` (the group's days when there is none), ``group``
    the days of ``group_types``, ``pooled`` every day.
    """
    if model == "pooled":
        sel = day_counts
    elif model == "type" and (day_counts["day_type"] == day_type).any():
        sel = day_counts[day_counts["day_type"] == day_type]
    else:
        sel = day_counts[day_counts["day_type"].isin(group_types)]
        if sel.empty:
            sel = day_counts
    vals, cnt = np.unique(sel["n_sessions"].to_numpy(dtype=int), return_counts=True)
    return vals, cnt / cnt.sum()


def choose_count_model(day_counts: pd.DataFrame, group_types: dict[str, list[str]],
                       days, seed: int) -> tuple[str, list[dict]]:
    """The session-count model of :data:`COUNT_MODELS` with the smallest inner-fold KS.

    Parameters
    ----------
    day_counts : DataFrame
        The training history's station-days (``day``, ``day_type``, ``n_sessions``).
    group_types : dict
        Fine day type -> the day types whose data its group is fitted on.
    days, seed
        As :func:`choose_session_model` (the same folds).
    """
    cells = {m: [] for m in COUNT_MODELS}
    folds = inner_folds(days, INNER_FOLDS, seed)
    for fold, (_train_days, test_days) in enumerate(folds):
        test = day_counts[day_counts["day"].isin(test_days)]
        train = day_counts[~day_counts["day"].isin(test_days)]
        if test.empty or train.empty:
            continue
        obs = test["n_sessions"].to_numpy(float)
        for m in COUNT_MODELS:
            rng = np.random.default_rng([seed, fold, COUNT_MODELS.index(m)])
            gen = []
            for t, n in test.groupby("day_type").size().items():
                vals, probs = count_distribution(train, m, t, group_types[t])
                gen.append(rng.choice(vals, size=int(n) * PER_SESSION, p=probs))
            cells[m].append(ks_z(obs, np.concatenate(gen)))
    z = np.array([cells[m] for m in COUNT_MODELS])
    pick = one_se_pick(z) if z.size else 0
    rows = [{"counts": m, "criterion": float(z[i].mean()) if z.size else 0.0,
             "chosen": i == pick} for i, m in enumerate(COUNT_MODELS)]
    return COUNT_MODELS[pick], rows
