"""Metrics against trajectories whose settling time, overshoot and IAE are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from bpicert.shared.sim.contract import SampleStatus, SimResult
from bpicert.shared.sim.metrics import ZERO_STEP_SCALE_RAD, compute_metrics


def _result(t, inc, azi, ref_inc, ref_azi, duty=None, status=None) -> SimResult:
    inc, azi = np.atleast_2d(inc), np.atleast_2d(azi)
    n = inc.shape[0]
    duty = np.zeros_like(inc) if duty is None else np.atleast_2d(duty)
    return SimResult(
        t=t,
        inc=inc,
        azi=azi,
        ref_inc=np.broadcast_to(np.asarray(ref_inc, float), (n,)).copy(),
        ref_azi=np.broadcast_to(np.asarray(ref_azi, float), (n,)).copy(),
        u_inc=np.zeros_like(inc),
        u_azi=np.zeros_like(inc),
        duty=duty,
        toolface=np.zeros_like(inc),
        status=np.zeros(n, np.int8) if status is None else np.asarray(status, np.int8),
    )


def test_first_order_step_settles_at_t_ln_1_over_band_with_known_iae() -> None:
    # θ = r − Δ e^{−t/T}: |e| = Δ e^{−t/T} enters the 10 % band at T ln 10 and stays
    t = np.linspace(0.0, 400.0, 40001)  # 0.01 min grid
    T, d, r = 20.0, 0.015, 0.5
    inc = r - d * np.exp(-t / T)
    res = _result(t, inc, np.full_like(t, 1.0), r, 1.0 + 0.0)
    m = compute_metrics(res, settle_band=0.1)
    assert m.settle_inc_min[0] == pytest.approx(T * math.log(10.0), abs=0.011)
    assert m.overshoot_inc[0] == 0.0
    assert m.iae_inc[0] == pytest.approx(d * T * (1 - math.exp(-400.0 / T)), rel=1e-6)
    assert m.max_abs_err_rad[0] == pytest.approx(d)
    assert m.final_err_rad[0] == pytest.approx(d * math.exp(-20.0), rel=1e-9)
    assert not m.diverged[0] and m.status[0] == SampleStatus.OK


def test_underdamped_second_order_overshoot_matches_the_textbook_formula() -> None:
    zeta, wn, d = 0.3, 0.2, -0.02  # a negative step: overshoot is measured in its direction
    wd = wn * math.sqrt(1 - zeta**2)
    t = np.linspace(0.0, 400.0, 40001)
    y = 1 - np.exp(-zeta * wn * t) * (
        np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)
    )
    inc0, azi0 = 1.0, 0.3
    res = _result(t, inc0 + d * y, azi0 + d * y, inc0 + d, azi0 + d)
    m = compute_metrics(res)
    expected = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert m.overshoot_inc[0] == pytest.approx(expected, rel=1e-4)
    assert m.overshoot[0] == pytest.approx(expected, rel=1e-4)
    # the envelope e^{−ζωt}·(1/√(1−ζ²)) bounds the settling time from above
    bound = -math.log(0.1 * math.sqrt(1 - zeta**2)) / (zeta * wn)
    assert 0 < m.settle_azi_min[0] <= bound + 0.01
    assert m.settle_min[0] == max(m.settle_inc_min[0], m.settle_azi_min[0])
    assert m.iae[0] == pytest.approx(m.iae_inc[0] + m.iae_azi[0])


def test_zero_step_channel_uses_the_other_channels_step_as_absolute_band() -> None:
    t = np.linspace(0.0, 100.0, 101)
    d = 0.01
    inc = 1.0 + d * (1 - np.exp(-t / 5))
    # azimuth does not step but is pushed off by 0.3 Δ (peak at t = 10) and comes back
    x = t / 10
    azi = 2.0 + 0.3 * d * x * np.exp(1 - x)
    m = compute_metrics(_result(t, inc, azi, 1.0 + d, 2.0))
    # it re-enters the band 0.1 d when x e^{1−x} = 1/3 on the falling side
    x_in = brentq(lambda x: x * math.exp(1 - x) - 1 / 3, 1.0, 20.0)
    assert m.settle_azi_min[0] == math.ceil(10 * x_in)
    assert m.overshoot_azi[0] == pytest.approx(0.3)
    # neither channel steps: the scale is 1 mrad
    flat = _result(t, np.full_like(t, 1.0), 2.0 + 2e-4 * (t > 0), 1.0, 2.0)
    m0 = compute_metrics(flat)
    assert m0.overshoot_azi[0] == pytest.approx(2e-4 / ZERO_STEP_SCALE_RAD)
    assert m0.settle_azi_min[0] == np.inf  # 0.2 mrad is outside the 0.1 mrad band to the end
    assert m0.settle_inc_min[0] == 0.0


def test_never_settled_and_diverged_samples() -> None:
    t = np.linspace(0.0, 10.0, 11)
    osc = 1.0 + 0.01 * np.cos(t)  # stays 1 Δ away from the reference
    diverged = 1.0 + 0.01 * np.exp(t)
    diverged[6:] = np.nan
    res = _result(
        t,
        np.vstack([osc, diverged]),
        np.full((2, t.size), 0.5),
        1.01,
        0.5,
        duty=np.vstack([np.ones_like(t), np.where(t < 5, 1.0, np.nan)]),
        status=[SampleStatus.OK, SampleStatus.DIVERGED],
    )
    m = compute_metrics(res)
    assert m.settle_min[0] == np.inf and not m.diverged[0]
    assert m.saturated_min[0] == pytest.approx(10.0)
    assert m.diverged[1] and m.status[1] == SampleStatus.DIVERGED
    for name in ("settle_min", "overshoot", "iae", "max_abs_err_rad", "final_err_rad"):
        assert getattr(m, name)[1] == np.inf, name
    assert m.saturated_min[1] == pytest.approx(4.5)  # 0..4 saturated, trapezoid to 5
    cols = m.as_columns()
    assert set(cols) >= {"settle_min", "overshoot", "iae", "diverged", "status"}
    assert all(v.shape == (2,) for v in cols.values())
