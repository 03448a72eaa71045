"""The saturated LFM (Filippov sliding on D = 1) against the independent solve_ivp + events
reference, the equivalent control against finite differences, and the reference against the
chattering limit of the raw discontinuous law."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bpicert.shared.sim.contract import Batch, SampleStatus, SimOptions
from bpicert.shared.sim.controllers import (
    control_law,
    equilibrium_integrators,
    integrator_rates,
    sliding_integrator_scale,
)
from bpicert.shared.sim.lfm import simulate_lfm
from bpicert.shared.sim.reference.lfm import reference_lfm
from bpicert.shared.units import DEG, DEG_PER_100FT, FT

CONTRACT_RAD = 1e-6
DEG_GAINS = 180.0 / math.pi  # the "degree reading" of the paper's gains (docs/model.md §4)
BELOW, ABOVE, SLIDING = 0, 1, 2  # the reference's ``regime`` extra


def _err(a, b) -> np.ndarray:
    """Per-sample max |Δθ| over both channels and all output times, rad."""
    return np.maximum(np.abs(a.inc - b.inc).max(axis=1), np.abs(a.azi - b.azi).max(axis=1))


def _gains(g: float | np.ndarray) -> dict:
    return dict(kpi=0.15 * g, kii=0.01 * g, kpa=0.13 * g, kia=0.01 * g)


@pytest.mark.parametrize("controller", ["bpi", "pi"])
def test_sliding_scale_zeroes_the_rate_of_d_squared(controller: str) -> None:
    # independent of the closed form: ½ d(D²)/dt by central differences of the law itself
    rng = np.random.default_rng(3)
    n = 40
    batch = Batch.from_scalars(n, **_gains(rng.uniform(1, 60, n)))
    options = SimOptions(saturate=False, controller=controller)
    e_i, e_a = rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n)
    i_i, i_a = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n)
    th = rng.uniform(20, 160, n) * DEG
    d_th_i, d_th_a = rng.uniform(-0.01, 0.01, n), rng.uniform(-0.01, 0.01, n)
    fi, fa = rng.random(n) < 0.6, rng.random(n) < 0.6
    fa = fa | ~fi  # at least one channel freezes
    sigma, r0, r1 = sliding_integrator_scale(
        e_i, e_a, i_i, i_a, th, d_th_i, d_th_a, fi, fa, batch, options
    )

    def half_rate(scale: np.ndarray) -> np.ndarray:
        def d2(dt: float) -> np.ndarray:
            # the measurement moves with its rate (r is fixed, so e moves the other way)
            di = np.where(fi, scale, 1.0) * e_i
            da = np.where(fa, scale, 1.0) * e_a
            u_i, u_a, _ = control_law(
                e_i - dt * d_th_i, e_a - dt * d_th_a, i_i + dt * di, i_a + dt * da,
                th + dt * d_th_i, batch, options,
            )  # fmt: skip
            return u_i**2 + u_a**2

        dt = 1e-5
        return (d2(dt) - d2(-dt)) / (4 * dt)

    np.testing.assert_allclose(r0, half_rate(np.zeros(n)), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(r1, half_rate(np.ones(n)), rtol=1e-6, atol=1e-9)
    assert np.max(np.abs(half_rate(sigma))) < 1e-8 * np.max(np.abs(r1))
    assert np.ptp(r1) > 0.1  # the states are genuinely different


# (controller, delay min, step_inc, step_azi, gain scale): large steps, degree-reading gains
CASES = [
    ("bpi", 4.5, 0.3, -0.2, DEG_GAINS),
    ("pi", 0.0, 0.3, -0.2, DEG_GAINS),
    ("bpi", 15.0, -0.25, 0.15, DEG_GAINS),
    ("bpi", 8.0, 0.1, 0.3, DEG_GAINS),
    ("bpi", 12.0, 0.3, 0.3, 0.7 * DEG_GAINS),
    ("pi", 2.0, -0.2, -0.3, 0.5 * DEG_GAINS),
]


@pytest.mark.parametrize(("controller", "delay", "step_inc", "step_azi", "g"), CASES)
def test_saturated_step_matches_reference(controller, delay, step_inc, step_azi, g) -> None:
    batch = Batch.from_scalars(1, delay=delay, step_inc=step_inc, step_azi=step_azi, **_gains(g))
    options = SimOptions(controller=controller, saturate=True, horizon=300.0)
    lfm, ref = simulate_lfm(batch, options), reference_lfm(batch, options)
    assert lfm.status[0] == SampleStatus.OK
    regime = ref.extras["regime"][0]
    # the case really leaves D < 1 and slides on D = 1 (as the reference integrated it)
    assert (regime == SLIDING).any() and (regime != BELOW).mean() > 0.05
    assert _err(lfm, ref)[0] < CONTRACT_RAD
    assert lfm.duty.max() <= 1.0 + 1e-12
    assert lfm.extras["switches"][0] >= 1  # located switches (negative: per-step limit hit)


def _saturating_draws(rng: np.random.Generator, n: int, gain_hi: float) -> Batch:
    """ROP 20–400 ft/h, delay 1–15 min, inclinations 25°–155°, steps 0.1–0.3 rad of either
    sign on both channels, gains ×5 … ×``gain_hi`` (log-uniform)."""

    def signed(lo: float, hi: float) -> np.ndarray:
        return rng.choice([-1.0, 1.0], n) * rng.uniform(lo, hi, n)

    g = np.exp(rng.uniform(math.log(5.0), math.log(gain_hi), n))
    return Batch.from_scalars(
        n,
        rop=rng.uniform(20, 400, n) * FT / 60,
        kdls=rng.uniform(4, 12, n) * DEG_PER_100FT,
        delay=rng.uniform(1, 15, n),
        inc0=rng.uniform(25, 155, n) * DEG,
        azi0=rng.uniform(0, 2 * math.pi, n),
        drop=rng.uniform(0, 2, n) * DEG_PER_100FT,
        turn=rng.uniform(-1, 1, n) * DEG_PER_100FT,
        step_inc=signed(0.1, 0.3),
        step_azi=signed(0.1, 0.3),
        **_gains(g),
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    ("seed", "options", "gain_hi"),
    [
        (21, SimOptions(saturate=True), DEG_GAINS),
        (22, SimOptions(saturate=True, controller="pi", init="zero"), DEG_GAINS),
        (23, SimOptions(saturate=True, compensator_terms=5), 3 * DEG_GAINS),
    ],
)
def test_random_saturated_draws_match_reference(seed, options, gain_hi) -> None:
    batch = _saturating_draws(np.random.default_rng(seed), 6, gain_hi)
    lfm, ref = simulate_lfm(batch, options), reference_lfm(batch, options)
    ok = lfm.status == SampleStatus.OK
    assert ok.sum() >= 4
    sliding = (ref.extras["regime"] == SLIDING).any(axis=1)
    assert sliding[ok].sum() >= 2  # not vacuous: most draws slide on D = 1
    err = _err(lfm, ref)
    assert np.all(err[ok] < CONTRACT_RAD), err


def test_zero_delay_and_tiny_delay_saturated() -> None:
    # below TINY_DELAY_MIN the LFM integrates a zero delay; the reference takes it literally
    batch = Batch.from_scalars(
        2, delay=[0.0, 5e-5], step_inc=0.3, step_azi=-0.2, **_gains(DEG_GAINS)
    )
    options = SimOptions(saturate=True, horizon=120.0)
    lfm = simulate_lfm(batch, options)
    ref = reference_lfm(batch.take([0]), options)
    assert (ref.extras["regime"][0] == SLIDING).any()
    assert _err(lfm, ref)[0] < CONTRACT_RAD
    assert abs(lfm.inc[1] - lfm.inc[0]).max() < 1e-12  # the tiny delay is integrated as zero


@pytest.mark.slow
def test_reference_is_the_limit_of_the_chattering_discontinuous_law() -> None:
    # Filippov's solution is the limit of the raw law (controllers.saturate and
    # integrator_rates evaluated as they stand, chattering across D = 1) as the step → 0.
    # A fixed-step RK4 of it converges to the event-located reference, at first order.
    batch = Batch.from_scalars(1, delay=0.0, step_inc=0.3, step_azi=-0.2, **_gains(DEG_GAINS))
    options = SimOptions(saturate=True, horizon=80.0)
    ref = reference_lfm(batch, options)
    assert (ref.extras["regime"][0] == SLIDING).sum() >= 3
    r = np.array([batch.inc0 + batch.step_inc, batch.azi0 + batch.step_azi])  # (2, 1)

    def f(y: np.ndarray) -> np.ndarray:
        e_i, e_a = r[0] - y[0], r[1] - y[1]
        u_i, u_a, sat = control_law(e_i, e_a, y[2], y[3], y[0], batch, options)
        d_i, d_a = integrator_rates(e_i, e_a, u_i, u_a, sat)
        return np.array(
            [
                batch.rop * (batch.kdls * u_i - batch.drop * np.sin(y[0])),
                batch.rop * (batch.kdls * u_a - batch.turn) / np.sin(y[0]),
                d_i,
                d_a,
            ]
        )

    def raw_rk4_error(h: float) -> float:
        i0 = equilibrium_integrators(batch, options)
        y = np.array([batch.inc0, batch.azi0, i0[0], i0[1]])
        per = round(1.0 / h)
        err = 0.0
        for k in range(round(options.horizon / h)):
            k1 = f(y)
            k2 = f(y + 0.5 * h * k1)
            k3 = f(y + 0.5 * h * k2)
            k4 = f(y + h * k3)
            y = y + h / 6 * (k1 + 2 * (k2 + k3) + k4)
            if (k + 1) % per == 0:
                i = (k + 1) // per
                err = max(err, abs(y[0, 0] - ref.inc[0, i]), abs(y[1, 0] - ref.azi[0, i]))
        return err

    coarse, fine = raw_rk4_error(0.04), raw_rk4_error(0.005)
    # measured: 3.8e-5 and 2.2e-6 rad
    assert fine < coarse / 8
    assert fine < 5e-6


def test_sliding_through_the_first_delay_breakpoint() -> None:
    # D reaches 1 before t = τ (the measurement still constant, so D is held at 1 by frozen
    # integrators), and the slide starts at t = τ where the measurement's rate jumps from 0:
    # σ must use the rate from the right there (a found bug: 1e-4 rad with the left one).
    # Long grid steps (h ≈ 1 min, the loop is slow) make the effect large.
    batch = _saturating_draws(np.random.default_rng(101), 8, DEG_GAINS).take([7])
    options = SimOptions(saturate=True, horizon=100.0)
    lfm, ref = simulate_lfm(batch, options), reference_lfm(batch, options)
    regime, t, tau = ref.extras["regime"][0], ref.t, batch.delay[0]
    assert (regime[t < tau] == ABOVE).any()
    assert np.all(regime[(t > tau) & (t < tau + 20)] == SLIDING)
    assert lfm.extras["step_min"][0] > 0.5
    assert _err(lfm, ref)[0] < CONTRACT_RAD


def test_saturated_batch_equals_samples_run_one_by_one() -> None:
    # the kernel reuses its history buffers from sample to sample (sized by the longest
    # delay of the batch): a sample's result must not depend on its neighbours, switches,
    # switch nodes and the no-delay path included
    rng = np.random.default_rng(31)
    batch = _saturating_draws(rng, 7, DEG_GAINS)
    delay = batch.delay.copy()
    delay[[1, 4]] = [0.0, 5e-5]  # no delay, and one integrated as none
    delay[5] = 14.5  # the longest: the largest ring
    batch = dataclasses.replace(batch, delay=delay)
    options = SimOptions(saturate=True, horizon=150.0)
    whole = simulate_lfm(batch, options)
    assert (whole.extras["switches"] != 0).sum() >= 4  # not vacuous: they switch
    for s in range(batch.n):  # alone: fresh buffers
        one = simulate_lfm(batch.take([s]), options)
        for name in ("inc", "azi", "u_inc", "u_azi", "duty"):
            np.testing.assert_array_equal(getattr(one, name)[0], getattr(whole, name)[s])
        np.testing.assert_array_equal(one.extras["switches"][0], whole.extras["switches"][s])
        assert one.status[0] == whole.status[s]
