"""The HFM accuracy contract (docs/simulation.md §2): within 1e-5 rad of the same model at a 10×
smaller step.

Two comparisons:

1. The fast simulator against itself at a 10× smaller quadrature step, over the full 400 min,
   on the paper's HFM scenario (both gain readings) and on seeded random draws that include
   delays that are not a multiple of the cycle and duty cycles near 0 and near 1. The actuator
   part is exact in both runs, so this measures the whole discretisation error.
2. The fast simulator against the straightforward fixed-step RK4 of *all* states
   (:mod:`bpicert.shared.sim.reference.hfm`, an independent implementation of the same model),
   over a few minutes — RK4 at a few ms costs ~10 s per simulated minute — on the same kinds of
   samples. The error per cycle it shows (≈1e-12 rad) is what accumulates in (1): 2400 cycles
   of it stay far below 1e-5 rad unless the closed loop amplifies it, which (1) covers.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from bpicert.shared.sim.contract import Actuator, Batch, SampleStatus, SimOptions
from bpicert.shared.sim.hfm import default_step, simulate_hfm
from bpicert.shared.sim.reference.hfm import reference_hfm
from bpicert.shared.units import DEG_PER_100FT, FT

DEG_GAINS = 180.0 / math.pi
CONTRACT = 1e-5  # rad


def _random_batch(seed: int, n: int) -> Batch:
    """Random envelope draws: ROP, delay (generic, so not a multiple of 10 s), inclination,
    disturbances, gains between the printed and the degree reading."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    scale = np.exp(rng.uniform(0.0, math.log(DEG_GAINS), n))
    return Batch.from_scalars(
        n=n,
        rop=rng.uniform(50.0, 300.0, n) * FT / 60.0,
        kdls=rng.uniform(6.0, 10.0, n) * DEG_PER_100FT,
        drop=rng.uniform(0.0, 1.0, n) * DEG_PER_100FT,
        turn=rng.uniform(-0.5, 0.5, n) * DEG_PER_100FT,
        delay=rng.uniform(0.0, 6.0, n),
        inc0=rng.uniform(math.radians(20.0), math.radians(160.0), n),
        azi0=rng.uniform(0.0, 2 * math.pi, n),
        kpi=0.15 * scale,
        kii=0.01 * scale,
        kpa=0.13 * scale,
        kia=0.01 * scale,
    )


def _duty_extremes() -> Batch:
    """Duty cycles near 0 (0.003), near 1 (0.997) and saturated at the start (with gains no
    higher than the degree reading), held by a long delay and no integral action."""
    return Batch.from_scalars(
        n=3,
        kpi=[0.2, 9.97, 0.15 * DEG_GAINS],
        kpa=[0.0667, 0.0, 0.13 * DEG_GAINS],
        kii=0.0,
        kia=0.0,
        step_inc=[0.015, 0.1, 0.1],
        step_azi=[0.015, 0.1, 0.1],
        drop=0.0,
        turn=0.0,
        delay=[2.05, 3.31, 1.57],
        inc0=[1.0, 1.4, 2.0],
    )


def _max_err(a, b) -> float:
    assert np.array_equal(a.status, b.status)
    return float(max(np.nanmax(np.abs(a.inc - b.inc)), np.nanmax(np.abs(a.azi - b.azi))))


def _against_finer(batch: Batch, options: SimOptions) -> float:
    h = default_step(options.actuator)
    return _max_err(simulate_hfm(batch, options), simulate_hfm(batch, options, step=h / 10))


@pytest.mark.slow
def test_paper_scenario_against_a_10x_smaller_step() -> None:
    b = Batch.from_scalars(
        n=2,
        inc0=math.pi / 2,
        azi0=math.pi / 2,
        kpi=[0.15, 0.15 * DEG_GAINS],
        kii=[0.01, 0.01 * DEG_GAINS],
        kpa=[0.13, 0.13 * DEG_GAINS],
        kia=[0.01, 0.01 * DEG_GAINS],
    )
    err = _against_finer(b, SimOptions(saturate=False, horizon=400.0))
    assert err < CONTRACT, err  # measured 7e-9 rad


@pytest.mark.slow
@pytest.mark.parametrize("saturate", [False, True])
def test_random_draws_against_a_10x_smaller_step(saturate: bool) -> None:
    b = _random_batch(20261213 + saturate, 6)
    assert np.all(np.abs(b.delay / (10 / 60) - np.rint(b.delay / (10 / 60))) > 1e-3)
    o = SimOptions(horizon=400.0, dt_out=1.0, saturate=saturate)
    err = _against_finer(b, o)
    assert err < CONTRACT, err  # measured 5e-9 / 1.1e-8 rad (other draws: up to 4e-6)


@pytest.mark.slow
def test_duty_extremes_against_a_10x_smaller_step() -> None:
    b = _duty_extremes()
    o = SimOptions(horizon=100.0, dt_out=0.5, init="zero", saturate=True, controller="pi")
    r = simulate_hfm(b, o)
    d0 = r.extras["cycle_duty"][:, 0]
    assert np.allclose(d0, [math.hypot(0.003, 0.001), 0.997, 1.0], rtol=1e-3)
    assert np.all(r.status == SampleStatus.OK)
    err = _against_finer(b, o)
    assert err < CONTRACT, err


@pytest.mark.slow
def test_against_the_straightforward_rk4_of_all_states() -> None:
    """Fast simulator vs plain RK4 at 2 ms with a different event treatment (Hermite-located
    wraps, split steps), 2 min: several delays that are not multiples of the cycle, duty cycles
    near 0 and 1, printed and degree gains."""
    b = Batch.from_scalars(
        n=6,
        inc0=[math.pi / 2, math.pi / 2, math.pi / 6, 1.0, 1.4, 2.0],
        azi0=math.pi / 2,
        delay=[0.33, 0.05, 0.71, 0.2, 0.31, 0.57],
        kpi=[0.15 * DEG_GAINS, 0.15 * DEG_GAINS, 0.15, 0.2, 66.5, 200.0],
        kii=[0.01 * DEG_GAINS, 0.01 * DEG_GAINS, 0.01, 0.0, 0.0, 0.0],
        kpa=[0.13 * DEG_GAINS, 0.13 * DEG_GAINS, 0.13, 0.0667, 0.0, 66.7],
        kia=[0.01 * DEG_GAINS, 0.01 * DEG_GAINS, 0.01, 0.0, 0.0, 0.0],
    )
    o = SimOptions(horizon=2.0, dt_out=0.5, saturate=True)
    fast = simulate_hfm(b, o)
    ref = reference_hfm(b, o, dt=0.002 / 60.0)
    d = fast.extras["cycle_duty"]
    assert d.min() < 0.01 and d.max() == 1.0 and np.any((d > 0.99) & (d < 1.0))
    err = _max_err(fast, ref)
    n_cycles = 12
    assert err < 1e-9, err  # measured 1.4e-11 rad, i.e. ~1e-12 rad per cycle
    assert err / n_cycles * 2400 < CONTRACT
    # the controller saw the same measurements: duty and toolface per cycle agree
    assert np.allclose(d, ref.extras["cycle_duty"], rtol=0, atol=1e-8)  # measured 1.3e-10
    tf = np.angle(np.exp(1j * (fast.extras["toolface_actual"] - ref.extras["toolface_actual"])))
    assert np.max(np.abs(tf)) < 1e-6  # measured 8e-9 rad


@pytest.mark.slow
def test_rate_limited_position_loop_against_rk4_and_a_finer_step() -> None:
    """k_p = 5 s⁻¹ > ω̂_tf/π: the position loop saturates at ±ω̂_tf for |φ_ref − φ| > 72°, so
    the rate-limit regimes and their switching events are exercised (the RK4 reference just
    clips inside its right-hand side)."""
    b = Batch.from_scalars(
        n=3,
        inc0=[math.pi / 2, 1.0, 2.0],
        azi0=math.pi / 2,
        delay=[0.33, 0.05, 0.71],
        kpi=0.15 * DEG_GAINS,
        kii=0.01 * DEG_GAINS,
        kpa=0.13 * DEG_GAINS,
        kia=0.01 * DEG_GAINS,
    )
    act = replace(Actuator(), k_p=5.0 * 60.0)
    o = SimOptions(horizon=2.0, dt_out=0.5, saturate=True, actuator=act)
    fast = simulate_hfm(b, o)
    finer = simulate_hfm(b, o, step=default_step(act) / 10)
    ref = reference_hfm(b, o, dt=0.002 / 60.0)
    assert _max_err(fast, finer) < 1e-9  # measured 4e-11 rad
    assert _max_err(fast, ref) < 1e-8  # measured 1.2e-10 rad
