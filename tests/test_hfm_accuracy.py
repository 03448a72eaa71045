"""The HFM accuracy contract (docs/simulation.md §2.4): within 1e-5 rad of the same model at a
10× smaller step, for both drilling-cycle schemes.

Two comparisons:

1. The fast simulator against itself at a 10× smaller quadrature step, over the full 400 min,
   on the paper's HFM scenario (both gain readings) and on seeded random draws that include
   delays that are not a multiple of the cycle and duty cycles near 0 and near 1. The actuator
   part is exact in both runs, so this measures the whole discretisation error.
2. The fast simulator against the straightforward fixed-step RK4 of *all* states in numpy
   (:mod:`bpicert.shared.sim.reference.hfm`, the benchmark's baseline), over a minute — it
   costs seconds per simulated minute — on samples with duty cycles near 0 and 1 and
   rate-limited position loops. (``test_hfm_schemes.py`` compares with a compiled independent
   RK4 over 30 and 400 min.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bpicert.shared.sim.contract import Actuator, Batch, SampleStatus, SimOptions
from bpicert.shared.sim.hfm import default_step, simulate_hfm
from bpicert.shared.sim.reference.hfm import reference_hfm
from bpicert.shared.units import DEG_PER_100FT, FT

DEG_GAINS = 180.0 / math.pi
CONTRACT = 1e-5  # rad
SCHEMES = ("release", "rotate")


def _act(neutral: str) -> Actuator:
    return Actuator(neutral=neutral)  # type: ignore[arg-type]


def _random_batch(seed: int, n: int) -> Batch:
    """Random envelope draws: ROP, delay (between cycle starts), inclination, disturbances,
    gains between the printed and the degree reading."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    scale = np.exp(rng.uniform(0.0, math.log(DEG_GAINS), n))
    return Batch.from_scalars(
        n=n,
        rop=rng.uniform(50.0, 300.0, n) * FT / 60.0,
        kdls=rng.uniform(6.0, 10.0, n) * DEG_PER_100FT,
        drop=rng.uniform(0.0, 1.0, n) * DEG_PER_100FT,
        turn=rng.uniform(-0.5, 0.5, n) * DEG_PER_100FT,
        delay=(rng.integers(0, 36, n) + rng.uniform(0.05, 0.95, n)) * (10.0 / 60.0),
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
@pytest.mark.parametrize("neutral", SCHEMES)
def test_paper_scenario_against_a_10x_smaller_step(neutral: str) -> None:
    b = Batch.from_scalars(
        n=2,
        inc0=math.pi / 2,
        azi0=math.pi / 2,
        kpi=[0.15, 0.15 * DEG_GAINS],
        kii=[0.01, 0.01 * DEG_GAINS],
        kpa=[0.13, 0.13 * DEG_GAINS],
        kia=[0.01, 0.01 * DEG_GAINS],
    )
    o = SimOptions(saturate=False, horizon=400.0, actuator=_act(neutral))
    err = _against_finer(b, o)
    assert err < CONTRACT, err  # measured: release 2e-13, rotate 1.4e-7 rad


@pytest.mark.slow
@pytest.mark.parametrize("neutral", SCHEMES)
@pytest.mark.parametrize("saturate", [False, True])
def test_random_draws_against_a_10x_smaller_step(saturate: bool, neutral: str) -> None:
    b = _random_batch(20261213 + saturate, 5)
    o = SimOptions(horizon=400.0, dt_out=1.0, saturate=saturate, actuator=_act(neutral))
    err = _against_finer(b, o)
    assert err < CONTRACT, err  # measured: release 1.3e-13, rotate 8e-9 rad


@pytest.mark.slow
@pytest.mark.parametrize("neutral", SCHEMES)
def test_duty_extremes_against_a_10x_smaller_step(neutral: str) -> None:
    b = _duty_extremes()
    o = SimOptions(
        horizon=100.0, dt_out=0.5, init="zero", saturate=True, controller="pi",
        actuator=_act(neutral),
    )  # fmt: skip
    r = simulate_hfm(b, o)
    # D = |U| = k_p e at the start, clipped to 1: the extremes the batch is built to reach
    d0 = r.extras["cycle_duty"][:, 0]
    assert np.allclose(d0, [math.hypot(0.2 * 0.015, 0.0667 * 0.015), 9.97 * 0.1, 1.0], rtol=1e-3)
    assert np.all(r.status == SampleStatus.OK)
    err = _against_finer(b, o)
    assert err < CONTRACT, err


@pytest.mark.slow
@pytest.mark.parametrize("neutral", SCHEMES)
def test_against_the_straightforward_numpy_rk4(neutral: str) -> None:
    """Fast simulator vs plain RK4 at 4 ms with a different event treatment (Hermite-located
    wraps, split steps), 1 min: delays that are not multiples of the cycle, duty cycles near
    0 and 1, printed and degree gains, position loops with and without the rate limit
    (k_p = 1, 5, 20 s⁻¹; above ω̂_tf/π = 2 s⁻¹ it clips)."""
    b = Batch.from_scalars(
        n=6,
        inc0=[math.pi / 2, math.pi / 2, math.pi / 6, 1.0, 1.4, 2.0],
        azi0=math.pi / 2,
        delay=[0.33, 0.05, 0.71, 0.2, 0.31, 0.57],
        kpi=[0.15 * DEG_GAINS, 0.15 * DEG_GAINS, 0.15, 0.2, 66.5, 200.0],
        kii=[0.01 * DEG_GAINS, 0.01 * DEG_GAINS, 0.01, 0.0, 0.0, 0.0],
        kpa=[0.13 * DEG_GAINS, 0.13 * DEG_GAINS, 0.13, 0.0667, 0.0, 66.7],
        kia=[0.01 * DEG_GAINS, 0.01 * DEG_GAINS, 0.01, 0.0, 0.0, 0.0],
        k_p=np.array([1.0, 5.0, 1.0, 20.0, 1.0, 5.0]) * 60.0,
    )
    o = SimOptions(horizon=1.0, dt_out=0.5, saturate=True, actuator=_act(neutral))
    fast = simulate_hfm(b, o)
    ref = reference_hfm(b, o, dt=0.004 / 60.0)
    d = fast.extras["cycle_duty"]
    assert d.min() < 0.01 and d.max() == 1.0 and np.any((d > 0.99) & (d < 1.0))
    assert _max_err(fast, ref) < 1e-9  # measured: release 3e-13, rotate 1e-10 rad
    # the controller saw the same measurements: duty and toolface per cycle agree
    assert np.allclose(d, ref.extras["cycle_duty"], rtol=0, atol=1e-8)
    # the achieved toolface too where the position loop does not clip (the reference leaves
    # the rate limit's kink to RK4, which costs it ~1e-5 rad of φ there)
    smooth = b.k_p < 2 * 60.0
    tf = np.angle(np.exp(1j * (fast.extras["toolface_actual"] - ref.extras["toolface_actual"])))
    assert np.max(np.abs(tf[smooth])) < 1e-6
    assert np.max(np.abs(tf)) < 1e-4
