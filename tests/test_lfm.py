"""The batched LFM against an independent solve_ivp method-of-steps reference, and its contract."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bpicert.shared.errors import ModelError
from bpicert.shared.sim.contract import Batch, SampleStatus, SimOptions, simulate
from bpicert.shared.sim.lfm import simulate_lfm
from bpicert.shared.sim.reference.lfm import reference_lfm
from bpicert.shared.units import DEG, DEG_PER_100FT, FT

CONTRACT_RAD = 1e-6
DEG_GAINS = 180.0 / math.pi  # the "degree reading" of the paper's gains (docs/model.md §4)


def _max_err(a, b) -> float:
    return float(max(np.max(np.abs(a.inc - b.inc)), np.max(np.abs(a.azi - b.azi))))


@pytest.mark.parametrize("controller", ["bpi", "pi"])
@pytest.mark.parametrize("gain_scale", [1.0, DEG_GAINS])
def test_paper_scenario_matches_reference(controller: str, gain_scale: float) -> None:
    g = gain_scale
    batch = Batch.from_scalars(1, kpi=0.15 * g, kii=0.01 * g, kpa=0.13 * g, kia=0.01 * g)
    options = SimOptions(saturate=False, controller=controller)
    lfm, ref = simulate_lfm(batch, options), reference_lfm(batch, options)
    assert lfm.status[0] == SampleStatus.OK
    assert _max_err(lfm, ref) < CONTRACT_RAD
    # the controls come from the same law on the same states: they agree as well
    assert np.max(np.abs(lfm.u_azi - ref.u_azi)) < 1e3 * CONTRACT_RAD
    # and the step was actually followed (the comparison is not between two flat lines)
    assert abs(ref.azi[0, -1] - ref.azi[0, 0]) > 0.01


def test_zero_delay_is_a_plain_ode_and_matches_reference() -> None:
    batch = Batch.from_scalars(1, delay=0.0, kpi=2.0, kii=0.3, kpa=2.0, kia=0.3, inc0=1.0)
    options = SimOptions(saturate=False)
    assert _max_err(simulate_lfm(batch, options), reference_lfm(batch, options)) < CONTRACT_RAD


def _random_batch(rng: np.random.Generator, n: int) -> Batch:
    """Draws across the envelope of the design notes: ROP 20–400 ft/h, delay 0–15 min,
    gains ×1 … ×57 (log-uniform), inclinations 8°–172°, disturbances and steps of both signs."""
    g = np.exp(rng.uniform(0.0, math.log(DEG_GAINS), n))
    return Batch.from_scalars(
        n,
        rop=rng.uniform(20, 400, n) * FT / 60,
        kdls=rng.uniform(4, 12, n) * DEG_PER_100FT,
        delay=rng.uniform(0, 15, n),
        inc0=rng.uniform(8, 172, n) * DEG,
        azi0=rng.uniform(0, 2 * math.pi, n),
        drop=rng.uniform(0, 2, n) * DEG_PER_100FT,
        turn=rng.uniform(-1, 1, n) * DEG_PER_100FT,
        step_inc=rng.uniform(-0.05, 0.05, n),
        step_azi=rng.uniform(-0.05, 0.05, n),
        kpi=0.15 * g,
        kii=0.01 * g,
        kpa=0.13 * g,
        kia=0.01 * g,
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    ("seed", "options"),
    [
        (11, SimOptions(saturate=False)),
        (12, SimOptions(saturate=False, controller="pi")),
        (13, SimOptions(saturate=False, init="zero", compensator_terms=5)),
    ],
)
def test_random_draws_match_reference(seed: int, options: SimOptions) -> None:
    batch = _random_batch(np.random.default_rng(seed), 6)
    lfm, ref = simulate_lfm(batch, options), reference_lfm(batch, options)
    ok = lfm.status == SampleStatus.OK
    assert ok.sum() >= 3  # most draws are stable; the check must not be vacuous
    err = np.maximum(np.abs(lfm.inc - ref.inc).max(axis=1), np.abs(lfm.azi - ref.azi).max(axis=1))
    assert np.all(err[ok] < CONTRACT_RAD), err


@pytest.mark.parametrize("controller", ["bpi", "pi"])
@pytest.mark.parametrize("inc0", [10 * DEG, math.pi / 6, math.pi / 2, 2.5])
def test_equilibrium_start_without_step_stays_put(controller: str, inc0: float) -> None:
    batch = Batch.from_scalars(1, inc0=inc0, step_inc=0.0, step_azi=0.0, drop=2 * DEG_PER_100FT)
    res = simulate_lfm(batch, SimOptions(saturate=False, controller=controller))
    assert np.max(np.abs(res.inc - inc0)) < 1e-12
    assert np.max(np.abs(res.azi - batch.azi0[0])) < 1e-12
    # the disturbances are really there: with zero integrators the attitude drifts
    drift = simulate_lfm(batch, SimOptions(saturate=False, controller=controller, init="zero"))
    assert np.max(np.abs(drift.inc - inc0)) > 1e-4


def test_pi_and_bpi_coincide_at_horizontal() -> None:
    # θ_inc stays at π/2 (no inclination step, no drop), where K_b(0) = 1
    batch = Batch.from_scalars(1, inc0=math.pi / 2, step_inc=0.0, drop=0.0)
    bpi = simulate_lfm(batch, SimOptions(saturate=False, controller="bpi"))
    pi = simulate_lfm(batch, SimOptions(saturate=False, controller="pi"))
    assert np.max(np.abs(bpi.azi - pi.azi)) < 1e-14
    assert np.max(np.abs(bpi.u_azi - pi.u_azi)) < 1e-14
    assert abs(bpi.azi[0, -1] - bpi.azi[0, 0]) > 0.01
    # away from horizontal they differ
    tilted = Batch.from_scalars(1, inc0=math.pi / 6, step_inc=0.0)
    a = simulate_lfm(tilted, SimOptions(saturate=False, controller="bpi"))
    b = simulate_lfm(tilted, SimOptions(saturate=False, controller="pi"))
    assert np.max(np.abs(a.azi - b.azi)) > 1e-4


def test_batch_equals_samples_run_one_by_one() -> None:
    batch = _random_batch(np.random.default_rng(5), 7)
    options = SimOptions(saturate=False)
    whole = simulate_lfm(batch, options)
    for s in range(batch.n):
        one = simulate_lfm(batch.take([s]), options)
        np.testing.assert_array_equal(one.inc[0], whole.inc[s])
        np.testing.assert_array_equal(one.status[0], whole.status[s])


def test_diverging_sample_is_a_status_with_nan_tail() -> None:
    g = 100 * DEG_GAINS
    batch = Batch.from_scalars(
        2,
        inc0=math.pi / 2,
        delay=[4.5, 15.0],
        kpi=[0.15, 0.15 * g],
        kii=[0.01, 0.01 * g],
        kpa=[0.13, 0.13 * g],
        kia=[0.01, 0.01 * g],
    )
    res = simulate("lfm", batch, SimOptions(saturate=False))
    assert res.status[0] == SampleStatus.OK
    assert res.status[1] == SampleStatus.DIVERGED
    assert np.isnan(res.inc[1, -1]) and np.isfinite(res.inc[1, 0])
    assert np.all(np.isfinite(res.inc[0]))


def test_leaving_the_inclination_domain_is_singular() -> None:
    # an inclination loop that is unstable under the delay swings θ_inc below 5°
    g = 20 * DEG_GAINS
    batch = Batch.from_scalars(1, inc0=20 * DEG, delay=15.0, kpi=0.15 * g, kii=0.01 * g)
    res = simulate_lfm(batch, SimOptions(saturate=False, divergence_bound=10.0))
    assert res.status[0] == SampleStatus.SINGULAR


def test_inclination_below_limit_is_refused() -> None:
    batch = Batch.from_scalars(1, inc0=3 * DEG)
    with pytest.raises(ModelError, match="5 deg"):
        simulate_lfm(batch, SimOptions(saturate=False))
    with pytest.raises(ModelError, match="5 deg"):
        simulate_lfm(
            Batch.from_scalars(1, inc0=6 * DEG, step_inc=-2 * DEG), SimOptions(saturate=False)
        )


def test_saturation_clips_duty_and_freezes_integrators() -> None:
    g = DEG_GAINS
    batch = Batch.from_scalars(
        1, step_inc=0.3, step_azi=-0.2, kpi=0.15 * g, kii=0.01 * g, kpa=0.13 * g, kia=0.01 * g
    )
    free = simulate_lfm(batch, SimOptions(saturate=False))
    sat = simulate_lfm(batch, SimOptions(saturate=True))
    assert free.duty.max() > 2.0
    assert sat.duty.max() <= 1.0 + 1e-12
    assert (sat.duty >= 1.0 - 1e-12).any()
    # anti-windup: the integrators wind up far less than without saturation
    assert np.abs(sat.extras["int_inc"]).max() < np.abs(free.extras["int_inc"]).max()
    assert sat.status[0] == SampleStatus.OK
    # the step is still reached
    assert abs(sat.inc[0, -1] - sat.ref_inc[0]) < 1e-3


@pytest.mark.parametrize(
    "options",
    [
        SimOptions(saturate=False),
        SimOptions(controller="pi", saturate=True),
        # the kernel's table of secant coefficients, to its last term
        SimOptions(saturate=True, compensator_terms=30),
    ],
)
def test_kernel_controls_are_the_shared_control_law(options: SimOptions) -> None:
    from bpicert.shared.sim.controllers import control_law, toolface_duty

    g = DEG_GAINS
    batch = Batch.from_scalars(
        3, step_inc=[0.015, 0.3, -0.2], kpi=0.15 * g, kii=0.01 * g, kpa=0.13 * g, kia=0.01 * g
    )
    res = simulate_lfm(batch, options)
    x = res.extras
    e_i = (res.ref_inc[:, None] - x["inc_meas"]).T
    e_a = (res.ref_azi[:, None] - x["azi_meas"]).T
    u_i, u_a, _ = control_law(
        e_i, e_a, x["int_inc"].T, x["int_azi"].T, x["inc_meas"].T, batch, options
    )
    np.testing.assert_allclose(res.u_inc, u_i.T, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(res.u_azi, u_a.T, rtol=1e-13, atol=1e-15)
    tf, d = toolface_duty(u_i.T, u_a.T)
    np.testing.assert_allclose(res.duty, d, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(res.toolface, tf, rtol=1e-13, atol=1e-15)


def test_negative_delay_is_refused() -> None:
    from bpicert.shared.errors import SpecError

    with pytest.raises(SpecError, match="delay"):
        simulate_lfm(Batch.from_scalars(1, delay=-1.0), SimOptions(saturate=False))


@pytest.mark.parametrize("gain_scale", [1.0, DEG_GAINS])
@pytest.mark.parametrize("delay", [0.0, 4.5])
def test_bpi_azimuth_is_more_invariant_across_inclination_than_pi(gain_scale, delay) -> None:
    # docs/model.md §4 asks to check, not assume, the paper's claim; it holds in this model for both
    # gain readings, with and without the 4.5 min delay (Table 3 disturbances included)
    from bpicert.shared.experiments import azimuth_spread, invariance_study

    g = gain_scale
    gains = dict(kpi=0.15 * g, kii=0.01 * g, kpa=0.13 * g, kia=0.01 * g, delay=delay)
    bpi = azimuth_spread(invariance_study(SimOptions(saturate=False, controller="bpi"), **gains))
    pi = azimuth_spread(invariance_study(SimOptions(saturate=False, controller="pi"), **gains))
    assert bpi < pi


def test_saturated_proportional_loop_matches_reference() -> None:
    # without integrators the saturated law is continuous (kinks where D reaches 1, no
    # freezing and so no sliding along D = 1): the reference integrates it without trouble
    g = 4 * DEG_GAINS
    batch = Batch.from_scalars(
        2,
        step_inc=[0.3, -0.2],
        step_azi=[-0.2, 0.25],
        kpi=0.15 * g,
        kii=0.0,
        kpa=0.13 * g,
        kia=0.0,
        drop=0.0,
        turn=0.0,
        delay=[4.5, 0.0],
    )
    options = SimOptions(saturate=True, init="zero")
    lfm, ref = simulate_lfm(batch, options), reference_lfm(batch, options)
    assert np.all((lfm.duty >= 1 - 1e-12).mean(axis=1) > 0.05)  # really saturated
    # the kinks where D reaches 1 are located switches in both: the contract holds
    assert _max_err(lfm, ref) < CONTRACT_RAD


def _rk4_on_the_delay_grid(batch: Batch, options: SimOptions, h: float, m: int) -> np.ndarray:
    """The method of docs/simulation.md §1 for one unsaturated sample, written out again with
    the shared control law: classical RK4 on the grid t_n = n h (τ = m h), the delayed
    measurement at t_n and t_n + h a grid value, at t_n + h/2 the cubic Hermite midpoint of
    the grid step one delay back, θ(0) before t = 0. Returns (θ_inc, θ_azi) at the grid
    points, shape (2, n_steps + 1)."""
    from bpicert.shared.sim.controllers import control_law, equilibrium_integrators

    r = np.array([batch.inc0[0] + batch.step_inc[0], batch.azi0[0] + batch.step_azi[0]])
    i0 = equilibrium_integrators(batch, options)
    y = np.array([batch.inc0[0], batch.azi0[0], i0[0][0], i0[1][0]])

    def f(y: np.ndarray, meas: np.ndarray) -> np.ndarray:
        e = r - meas
        u_i, u_a, _ = control_law(e[:1], e[1:], y[2:3], y[3:], meas[:1], batch, options)
        s = math.sin(y[0])
        return np.array(
            [
                batch.rop[0] * (batch.kdls[0] * u_i[0] - batch.drop[0] * s),
                batch.rop[0] * (batch.kdls[0] * u_a[0] - batch.turn[0]) / s,
                e[0],
                e[1],
            ]
        )

    n_steps = round(options.horizon / h)
    grid = [y[:2].copy()]  # θ at t_0, t_1, …
    rates = []  # θ̇ at t_0, t_1, …

    def delayed(n: int, frac: float, y_stage: np.ndarray) -> np.ndarray:
        if m == 0:
            return y_stage[:2]
        j = n - m
        if j < 0:
            return np.array([batch.inc0[0], batch.azi0[0]])
        if frac == 0.0:
            return grid[j]
        if frac == 1.0:
            return grid[j + 1]
        return 0.5 * (grid[j] + grid[j + 1]) + h / 8 * (rates[j] - rates[j + 1])

    k1 = f(y, delayed(0, 0.0, y))
    rates.append(k1[:2])
    for n in range(n_steps):
        a = y + 0.5 * h * k1
        k2 = f(a, delayed(n, 0.5, a))
        a = y + 0.5 * h * k2
        k3 = f(a, delayed(n, 0.5, a))
        a = y + h * k3
        k4 = f(a, delayed(n, 1.0, a))
        y = y + h / 6 * (k1 + 2 * (k2 + k3) + k4)
        grid.append(y[:2].copy())
        k1 = f(y, delayed(n + 1, 0.0, y))
        rates.append(k1[:2])
    return np.array(grid).T


@pytest.mark.parametrize("delay", [4.5, 0.0])
def test_unsaturated_kernel_is_rk4_on_the_delay_grid(delay: float) -> None:
    # the kernel's plain arithmetic, to rounding: the accuracy tests above allow 1e-6 rad, this
    # one pins the method itself (one RK4 step per grid step, no switching checks)
    g = DEG_GAINS
    batch = Batch.from_scalars(
        1, delay=delay, step_azi=0.05, kpi=0.15 * g, kii=0.01 * g, kpa=0.13 * g, kia=0.01 * g
    )
    options = SimOptions(saturate=False, horizon=60.0)
    h = float(simulate_lfm(batch, options).extras["step_min"][0])
    m = round(delay / h)
    assert (m >= 2) == (delay > 0) and h < 1.0  # a real grid, the delay some steps long
    # outputs on every other grid point, so that they are grid values
    on_grid = SimOptions(saturate=False, horizon=2 * h * round(60.0 / (2 * h)), dt_out=2 * h)
    res = simulate_lfm(batch, on_grid)
    grid = _rk4_on_the_delay_grid(batch, on_grid, h, m)
    assert res.status[0] == SampleStatus.OK
    assert abs(grid[1, -1] - grid[1, 0]) > 0.01  # the step is being followed
    err = max(np.max(np.abs(res.inc[0] - grid[0, ::2])), np.max(np.abs(res.azi[0] - grid[1, ::2])))
    assert err < 1e-12, err
    # with saturation that never engages (D < 1 throughout) the kernel does the same
    # arithmetic, bit for bit, and locates nothing
    sat = simulate_lfm(batch, SimOptions(saturate=True, horizon=on_grid.horizon, dt_out=2 * h))
    assert np.nanmax(sat.duty) < 0.9 and sat.extras["switches"][0] == 0
    np.testing.assert_array_equal(sat.inc, res.inc)
    np.testing.assert_array_equal(sat.azi, res.azi)
    np.testing.assert_array_equal(sat.extras["int_azi"], res.extras["int_azi"])
