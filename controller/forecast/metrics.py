"""Forecast-quality metrics of the paper (Part I, Tables II and III) and the two-sample KS test.

Notation (paper): ``x`` is the observation vector, ``y`` the forecast vector (same length K),
and the forecast error is ``eps_k = y_k - x_k``.

Accuracy metrics (Table III-a): MAPE, sMAPE, MSA. Bias metrics (Table III-b): MPE, MdLQ,
SSPB. Correlation: PLCC (Pearson). Aggregates (Table II) over M features:

- ``A = 1/M sum_m (|MAPE_m| + |sMAPE_m| + |MSA_m|) / 3``  (accuracy)
- ``B = 1/M sum_m (|MPE_m| + |SSPB_m|) / 2``             (bias)
- ``R = 1/M sum_m |100 (1 - PLCC_m)|``                   (correlation)
- ``E = w1 A + w2 B + w3 R``                              (eq. 1; the paper uses w = 1, 1, 1)

All percentages are in [%].

Behaviour on zeros and empty input (one rule set, everywhere):

- Inputs are flattened; ``x`` and ``y`` must have the same number of elements, otherwise
  ``ValueError``. Non-finite pairs (NaN or inf in x or y) are ignored.
- Ratio metrics (MAPE, MPE) are undefined where ``x_k = 0``: such pairs are excluded.
- sMAPE: a pair with ``|x_k| + |y_k| = 0`` is a perfect forecast and contributes 0 (it is
  kept in the count K).
- Log metrics (MSA, MdLQ, SSPB) need ``x_k > 0`` and ``y_k > 0``; other pairs are excluded.
- PLCC needs at least two pairs and non-constant x and y; otherwise it is NaN.
- When no pair is left, a metric returns ``nan`` (never raises, never returns a stand-in 0).
- The aggregates A, B, R ignore features whose metric is NaN (``nanmean``); if every feature
  is NaN the aggregate is NaN.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "mape",
    "smape",
    "msa",
    "mpe",
    "mdlq",
    "sspb",
    "plcc",
    "accuracy_a",
    "bias_b",
    "correlation_r",
    "error_e",
    "ks_test",
]


def _pairs(x, y) -> tuple[np.ndarray, np.ndarray]:
    """Flatten ``x`` and ``y``, check equal size, drop non-finite pairs."""
    xa = np.asarray(x, dtype=float).ravel()
    ya = np.asarray(y, dtype=float).ravel()
    if xa.size != ya.size:
        raise ValueError(f"x and y must have the same number of elements ({xa.size} != {ya.size})")
    keep = np.isfinite(xa) & np.isfinite(ya)
    return xa[keep], ya[keep]


def _positive_pairs(x, y) -> tuple[np.ndarray, np.ndarray]:
    xa, ya = _pairs(x, y)
    keep = (xa > 0) & (ya > 0)
    return xa[keep], ya[keep]


def mape(x, y) -> float:
    """Mean absolute percentage error ``100/K sum |(y_k - x_k) / x_k|``.

    Parameters
    ----------
    x : array_like
        Observations [any unit].
    y : array_like
        Forecasts [same unit as x].

    Returns
    -------
    float
        MAPE [%]; pairs with ``x_k = 0`` are excluded; ``nan`` if none is left.
    """
    xa, ya = _pairs(x, y)
    keep = xa != 0
    if not keep.any():
        return float("nan")
    return float(100.0 * np.mean(np.abs((ya[keep] - xa[keep]) / xa[keep])))


def smape(x, y, signed: bool = False) -> float:
    """Symmetric mean absolute percentage error.

    ``100/K sum |y_k - x_k| / (0.5 (|x_k| + |y_k|))`` (the usual definition, in [0, 200] %).
    The paper's Table III prints the numerator without the absolute value; ``signed=True``
    gives that literal form ``100/K sum (y_k - x_k) / (0.5 (x_k + y_k))``, which is a bias
    measure rather than an accuracy measure, hence not the default.

    Parameters
    ----------
    x : array_like
        Observations.
    y : array_like
        Forecasts.
    signed : bool, default False
        Use the paper's literal signed form.

    Returns
    -------
    float
        sMAPE [%]; a pair with zero denominator is a perfect forecast (term 0); ``nan`` for
        empty input.
    """
    xa, ya = _pairs(x, y)
    if xa.size == 0:
        return float("nan")
    if signed:
        num = ya - xa
        den = 0.5 * (xa + ya)
    else:
        num = np.abs(ya - xa)
        den = 0.5 * (np.abs(xa) + np.abs(ya))
    terms = np.zeros_like(xa)
    nz = den != 0
    terms[nz] = num[nz] / den[nz]
    return float(100.0 * np.mean(terms))


def msa(x, y) -> float:
    """Median symmetric accuracy ``100 (exp(Mdn |ln(y_k / x_k)|) - 1)``.

    Returns
    -------
    float
        MSA [%]; only pairs with ``x_k > 0`` and ``y_k > 0``; ``nan`` if none.
    """
    xa, ya = _positive_pairs(x, y)
    if xa.size == 0:
        return float("nan")
    return float(100.0 * (np.exp(np.median(np.abs(np.log(ya / xa)))) - 1.0))


def mpe(x, y) -> float:
    """Mean percentage error ``100/K sum (y_k - x_k) / x_k``.

    Returns
    -------
    float
        MPE [%]; pairs with ``x_k = 0`` excluded; ``nan`` if none.
    """
    xa, ya = _pairs(x, y)
    keep = xa != 0
    if not keep.any():
        return float("nan")
    return float(100.0 * np.mean((ya[keep] - xa[keep]) / xa[keep]))


def mdlq(x, y) -> float:
    """Median log accuracy ratio ``Mdn(ln(y_k / x_k))``.

    Returns
    -------
    float
        MdLQ [-]; only pairs with ``x_k > 0`` and ``y_k > 0``; ``nan`` if none.
    """
    xa, ya = _positive_pairs(x, y)
    if xa.size == 0:
        return float("nan")
    return float(np.median(np.log(ya / xa)))


def sspb(x, y) -> float:
    """Symmetric signed percentage bias ``100 sgn(MdLQ) (exp(|MdLQ|) - 1)``.

    Returns
    -------
    float
        SSPB [%]; ``nan`` where MdLQ is ``nan``.
    """
    q = mdlq(x, y)
    if not np.isfinite(q):
        return float("nan")
    return float(100.0 * np.sign(q) * (np.exp(abs(q)) - 1.0))


def plcc(x, y) -> float:
    """Pearson linear correlation coefficient of x and y.

    Returns
    -------
    float
        PLCC in [-1, 1]; ``nan`` with fewer than two pairs or a constant vector.
    """
    xa, ya = _pairs(x, y)
    if xa.size < 2:
        return float("nan")
    dx = xa - xa.mean()
    dy = ya - ya.mean()
    den = np.sqrt(np.sum(dx * dx) * np.sum(dy * dy))
    if den == 0 or not np.isfinite(den):
        return float("nan")
    return float(np.clip(np.sum(dx * dy) / den, -1.0, 1.0))


def _nanmean(values: list[float]) -> float:
    arr = np.asarray(values, dtype=float)
    if arr.size == 0 or not np.isfinite(arr).any():
        return float("nan")
    return float(np.nanmean(arr))


def _check_features(xs: Sequence, ys: Sequence) -> None:
    if len(xs) != len(ys):
        raise ValueError(f"need as many forecast features as observed ones ({len(xs)} != {len(ys)})")


def accuracy_a(xs: Sequence, ys: Sequence) -> float:
    """Accuracy ``A = 1/M sum_m (|MAPE_m| + |sMAPE_m| + |MSA_m|) / 3`` (Table II).

    Parameters
    ----------
    xs : sequence of array_like
        Observation vector of each of the M features.
    ys : sequence of array_like
        Forecast vector of each feature (paired with ``xs``).

    Returns
    -------
    float
        A [%]. Per feature, the mean is over the metrics that are defined (finite); features
        with none defined are ignored.
    """
    _check_features(xs, ys)
    per = []
    for x, y in zip(xs, ys, strict=True):
        per.append(_nanmean([abs(mape(x, y)), abs(smape(x, y)), abs(msa(x, y))]))
    return _nanmean(per)


def bias_b(xs: Sequence, ys: Sequence) -> float:
    """Bias ``B = 1/M sum_m (|MPE_m| + |SSPB_m|) / 2`` (Table II) [%]."""
    _check_features(xs, ys)
    per = [_nanmean([abs(mpe(x, y)), abs(sspb(x, y))]) for x, y in zip(xs, ys, strict=True)]
    return _nanmean(per)


def correlation_r(xs: Sequence, ys: Sequence) -> float:
    """Correlation ``R = 1/M sum_m |100 (1 - PLCC_m)|`` (Table II) [%]."""
    _check_features(xs, ys)
    per = [abs(100.0 * (1.0 - plcc(x, y))) for x, y in zip(xs, ys, strict=True)]
    return _nanmean(per)


def error_e(
    xs: Sequence, ys: Sequence, weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
) -> dict[str, float]:
    """The weighted error ``E = w1 A + w2 B + w3 R`` (paper eq. 1) with its parts.

    Parameters
    ----------
    xs, ys : sequence of array_like
        Observation and forecast vectors per feature.
    weights : (float, float, float), default (1, 1, 1)
        ``(w1, w2, w3)``; the paper found all-ones best.

    Returns
    -------
    dict
        ``{"A": ..., "B": ..., "R": ..., "E": ...}`` [%]; E is ``nan`` if a weighted part is.
    """
    a = accuracy_a(xs, ys)
    b = bias_b(xs, ys)
    r = correlation_r(xs, ys)
    w1, w2, w3 = weights
    e = w1 * a + w2 * b + w3 * r
    return {"A": a, "B": b, "R": r, "E": float(e)}


def ks_test(x, y) -> tuple[float, float]:
    """Two-sample Kolmogorov-Smirnov test (``scipy.stats.ks_2samp``, two-sided).

    The null hypothesis is that x and y come from the same continuous distribution; it is
    rejected at 5 % when the p-value is below 0.05. Non-finite values are dropped; the two
    samples may have different sizes.

    Returns
    -------
    (float, float)
        ``(statistic, p_value)``; ``(nan, nan)`` if either sample is empty.
    """
    xa = np.asarray(x, dtype=float).ravel()
    ya = np.asarray(y, dtype=float).ravel()
    xa = xa[np.isfinite(xa)]
    ya = ya[np.isfinite(ya)]
    if xa.size == 0 or ya.size == 0:
        return float("nan"), float("nan")
    from scipy import stats  # only here: importing scipy.stats takes seconds

    res = stats.ks_2samp(xa, ya)
    return float(res.statistic), float(res.pvalue)
