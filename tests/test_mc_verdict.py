"""Verdict maths against scipy's exact binomial interval and hand-computed sample counts."""

from __future__ import annotations

import math

import pytest
from scipy.stats import binomtest

from bpicert.shared.mc.verdict import Verdict, cell_verdict, clopper_pearson, required_samples


@pytest.mark.parametrize(
    ("eps", "delta", "n"),
    [(0.05, 1e-2, 90), (0.01, 1e-6, 1375), (0.1, 0.1, 22), (0.5, 0.25, 2), (0.5, 0.5, 1)],
)
def test_required_samples_hand_computed(eps: float, delta: float, n: int) -> None:
    # by hand: ln(100)/ln(1/0.95) = 89.78 -> 90;  ln(1e6)/ln(1/0.99) = 1374.6 -> 1375;
    # ln(10)/ln(1/0.9) = 21.85 -> 22;  ln 4 / ln 2 = 2 exactly;  ln 2 / ln 2 = 1 exactly
    assert required_samples(eps, delta) == n
    # minimal: N samples without failure bound P(rate > eps) by delta, N - 1 do not
    assert (1 - eps) ** n <= delta * (1 + 1e-12)
    assert (1 - eps) ** (n - 1) > delta


@pytest.mark.parametrize("n", [1, 7, 90, 1375])
@pytest.mark.parametrize("conf", [0.95, 0.99, 1 - 1e-6 / 8])
def test_clopper_pearson_matches_scipy(n: int, conf: float) -> None:
    for k in sorted({0, 1, n // 3, n // 2, n - 1, n}):
        if not 0 <= k <= n:
            continue
        ci = binomtest(k, n).proportion_ci(confidence_level=conf, method="exact")
        lo, hi = clopper_pearson(k, n, conf)
        # scipy finds the limits with brentq (absolute xtol 2e-12), so compare to 1e-11
        # absolute; the analytic tests below pin the tails to 1e-9 relative
        assert lo == pytest.approx(ci.low, rel=1e-9, abs=1e-11)
        assert hi == pytest.approx(ci.high, rel=1e-9, abs=1e-11)


def test_zero_failures_upper_bound_is_analytic() -> None:
    # k = 0: the upper limit solves (1 - p)^n = alpha/2
    n, conf = 90, 0.98
    _, hi = clopper_pearson(0, n, conf)
    assert hi == pytest.approx(1 - ((1 - conf) / 2) ** (1 / n), rel=1e-12)


@pytest.mark.parametrize("n", [7, 90, 1375])
def test_one_failure_lower_bound_is_analytic(n: int) -> None:
    # k = 1: the lower limit solves 1 - (1 - p)^n = alpha/2
    conf = 1 - 1e-6 / 8
    lo, _ = clopper_pearson(1, n, conf)
    assert lo == pytest.approx(-math.expm1(math.log1p(-(1 - conf) / 2) / n), rel=1e-9)


def test_cell_verdicts() -> None:
    assert cell_verdict(90, 0, 0.05, 1e-2) is Verdict.CERTIFIED
    assert cell_verdict(89, 0, 0.05, 1e-2) is Verdict.INCONCLUSIVE
    assert cell_verdict(1000, 1, 0.05, 1e-2) is Verdict.VIOLATED
    assert cell_verdict(1375, 0, 0.01, 1e-6) is Verdict.CERTIFIED
    assert cell_verdict(1374, 0, 0.01, 1e-6) is Verdict.INCONCLUSIVE
    # union bound: 8 cells at delta = 1e-2 need the count for delta / 8
    assert required_samples(0.05, 1e-2 / 8) == math.ceil(math.log(800) / -math.log(0.95))


def test_criteria_first_failure_and_severity() -> None:
    import numpy as np

    from bpicert.shared.mc.criteria import evaluate
    from bpicert.shared.mc.spec import Criteria

    crit = Criteria(
        settle_band=0.1, settle_within=300.0, max_overshoot=0.5, max_abs_err=0.1, max_saturated=10.0
    )
    m = {
        "status": np.array([0, 1, 0, 0, 0, 0], np.int8),
        "max_abs_err_rad": np.array([0.015, np.nan, 0.2, 0.015, 0.015, 0.015]),
        "settle_min": np.array([100.0, np.nan, 100.0, np.inf, 100.0, 100.0]),
        "overshoot": np.array([0.2, np.nan, 0.2, 0.6, 0.6, 0.2]),
        "saturated_min": np.array([0.0, 0.0, 0.0, 0.0, 0.0, 30.0]),
    }
    passed, first, severity = evaluate(m, crit)
    assert passed.tolist() == [True, False, False, False, False, False]
    assert first == [
        None,
        "diverged",
        "max_abs_err",
        "settle_within",
        "max_overshoot",
        "max_saturated",
    ]
    # severity: the worst metric / limit ratio; > 1 exactly on failures
    np.testing.assert_allclose(severity[[0, 2, 3, 4, 5]], [0.4, 2.0, 1e6, 1.2, 3.0])
    assert np.isinf(severity[1])  # a non-OK status is worse than anything else
