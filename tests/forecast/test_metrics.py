"""Metrics of the paper's Tables II-III against hand-computed values."""

import math

import numpy as np
import pytest

from evdispatch.controller.forecast import metrics as m

# x = observation, y = forecast, eps = y - x = [1, 0, -2]
X = [1.0, 2.0, 4.0]
Y = [2.0, 2.0, 2.0]


def test_accuracy_metrics_by_hand():
    # MAPE = 100/3 (1/1 + 0/2 + 2/4) = 50
    assert m.mape(X, Y) == pytest.approx(50.0)
    # sMAPE = 100/3 (1/1.5 + 0 + 2/3) = 44.444...
    assert m.smape(X, Y) == pytest.approx(100.0 / 3.0 * (2.0 / 3.0 + 2.0 / 3.0))
    # the paper's literal signed form: 100/3 (1/1.5 + 0 - 2/3) = 0
    assert m.smape(X, Y, signed=True) == pytest.approx(0.0, abs=1e-12)
    # |ln(y/x)| = [ln2, 0, ln2] -> median ln2 -> MSA = 100 (2 - 1) = 100
    assert m.msa(X, Y) == pytest.approx(100.0)


def test_bias_metrics_by_hand():
    # MPE = 100/3 (1 + 0 - 0.5) = 16.667
    assert m.mpe(X, Y) == pytest.approx(50.0 / 3.0)
    # ln(y/x) = [ln2, 0, -ln2] -> median 0 -> SSPB 0
    assert m.mdlq(X, Y) == pytest.approx(0.0)
    assert m.sspb(X, Y) == pytest.approx(0.0)
    # ln ratios [ln2, ln2, -ln2]: MdLQ = ln2, SSPB = 100 (2 - 1) = +100
    assert m.mdlq([1, 1, 1], [2, 2, 0.5]) == pytest.approx(math.log(2.0))
    assert m.sspb([1, 1, 1], [2, 2, 0.5]) == pytest.approx(100.0)
    assert m.sspb([1, 1, 1], [0.5, 0.5, 2]) == pytest.approx(-100.0)


def test_plcc_by_hand():
    # dx = [-1, 0, 1], dy = [-7/3, -1/3, 8/3]: r = 5 / sqrt(2 * 114/9)
    assert m.plcc([1, 2, 3], [2, 4, 7]) == pytest.approx(5.0 / math.sqrt(2.0 * 114.0 / 9.0))
    assert m.plcc([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)


def test_aggregates_by_hand():
    xs = [X, [1.0, 2.0, 3.0]]
    ys = [Y, [1.0, 2.0, 3.0]]  # second feature forecast perfectly
    a1 = (50.0 + 100.0 / 3.0 * 4.0 / 3.0 + 100.0) / 3.0
    assert m.accuracy_a(xs, ys) == pytest.approx(a1 / 2.0)
    assert m.bias_b(xs, ys) == pytest.approx((50.0 / 3.0 / 2.0) / 2.0)
    # PLCC of feature 1 is undefined (constant forecast) and ignored; feature 2: r = 1 -> 0
    assert m.correlation_r(xs, ys) == pytest.approx(0.0)
    e = m.error_e(xs, ys)
    assert e["E"] == pytest.approx(e["A"] + e["B"] + e["R"])
    e2 = m.error_e(xs, ys, weights=(1.0, 2.0, 3.0))
    assert e2["E"] == pytest.approx(a1 / 2.0 + 2.0 * 50.0 / 12.0)
    # R of a perfectly anti-correlated feature: |100 (1 - (-1))| = 200
    assert m.correlation_r([[1, 2, 3]], [[3, 2, 1]]) == pytest.approx(200.0)


def test_zeros_are_excluded_or_neutral():
    # x = 0 pairs are excluded from MAPE/MPE (undefined ratio)
    assert m.mape([0.0, 2.0], [5.0, 3.0]) == pytest.approx(50.0)
    assert m.mpe([0.0, 2.0], [5.0, 1.0]) == pytest.approx(-50.0)
    assert math.isnan(m.mape([0.0, 0.0], [1.0, 2.0]))
    # sMAPE: a 0/0 pair is a perfect forecast, kept in the count
    assert m.smape([0.0, 1.0], [0.0, 3.0]) == pytest.approx(100.0 / 2.0 * (0.0 + 2.0 / 2.0))
    assert m.smape([0.0, 0.0], [0.0, 0.0]) == 0.0
    # log metrics need x > 0 and y > 0
    assert m.msa([0.0, 1.0, 1.0], [1.0, 2.0, 2.0]) == pytest.approx(100.0)
    assert math.isnan(m.msa([0.0, -1.0], [1.0, 1.0]))
    assert math.isnan(m.sspb([0.0], [1.0]))
    # constant vector: PLCC undefined
    assert math.isnan(m.plcc([1, 1, 1], [1, 2, 3]))
    assert math.isnan(m.plcc([1], [1]))


def test_empty_and_nan_inputs():
    for f in (m.mape, m.smape, m.msa, m.mpe, m.mdlq, m.sspb, m.plcc):
        assert math.isnan(f([], []))
    # NaN pairs are ignored
    assert m.mape([1.0, np.nan, 4.0], [2.0, 5.0, 2.0]) == pytest.approx(75.0)
    assert math.isnan(m.accuracy_a([], []))
    assert math.isnan(m.error_e([[0.0]], [[0.0]])["R"])
    stat, p = m.ks_test([], [1.0])
    assert math.isnan(stat) and math.isnan(p)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        m.mape([1, 2], [1, 2, 3])
    with pytest.raises(ValueError):
        m.accuracy_a([[1, 2]], [[1, 2], [3, 4]])


def test_ks_two_sample():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, 500)
    stat, p = m.ks_test(a, a)
    assert stat == 0.0 and p == pytest.approx(1.0)
    stat, p = m.ks_test(a, rng.normal(1.0, 1, 500))
    assert p < 1e-6
    _, p = m.ks_test(a, rng.normal(0, 1, 2000))
    assert p > 0.05
