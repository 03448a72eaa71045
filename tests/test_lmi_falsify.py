"""falsify-rate: destabilising admissible β(t) for the rate-limited LPV azimuth loop.

Independent checks: trajectories are rebuilt here from their reported description, their
admissibility is checked from samples, the monodromy is recomputed with LSODA, and the state is
re-simulated over many periods; below the quadratic-polytope bound a common quadratic Lyapunov
function exists (paper Table 2, 1.1464), so no trajectory may destabilise there.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from bpicert.shared.lmi import certify
from bpicert.shared.lmi.falsify import PAPER_BETA_MAX, falsify_rate, search_destabilising
from bpicert.shared.lmi.periodic import RampGrid, Trajectory, expm2, monodromy
from bpicert.shared.lmi.result import AzimuthLoop, LmiStatus
from bpicert.shared.model.series import lpv_parameter

PAPER = AzimuthLoop(build_rate=4.6533e-3, kpa=0.13, kia=0.01)
QUADRATIC_BOUND = 1.1464  # paper Table 2


def beta_wave(extra: dict, tag: str, t: np.ndarray) -> np.ndarray:
    """The trapezoid wave rebuilt from the reported description (not Trajectory.beta)."""
    lo, hi = extra[f"{tag}traj_beta_lo"], extra[f"{tag}traj_beta_hi"]
    d_lo, d_hi, rate = (
        extra[f"{tag}traj_dwell_lo"],
        extra[f"{tag}traj_dwell_hi"],
        extra[f"{tag}traj_rate"],
    )
    ramp = (hi - lo) / rate
    period = d_lo + d_hi + 2 * ramp
    assert period == pytest.approx(extra[f"{tag}traj_period_min"])
    s = np.mod(t, period)
    knots_t = [0.0, d_lo, d_lo + ramp, d_lo + ramp + d_hi, period]
    return np.interp(s, knots_t, [lo, lo, hi, hi, lo])


def lsoda_flow(loop: AzimuthLoop, beta, t_end: float, x0: np.ndarray, period: float) -> np.ndarray:
    """x(t_end) of ẋ = A(f(β(t))) x, integrated period by period with LSODA in scaled time."""
    c = 1.0 / math.sqrt(loop.a1)  # time unit (min)
    d = np.diag([1.0, math.sqrt(loop.a1)])

    def rhs(tau: float, z: np.ndarray) -> np.ndarray:
        p = float(lpv_parameter(beta(np.array(tau * c)), loop.controller, loop.compensator_terms))
        return (np.linalg.inv(d) @ loop.A(p) @ d * c) @ z

    z = np.linalg.solve(d, x0)
    n = int(round(t_end / period))
    for k in range(n):
        # split at the knots so LSODA never steps across a kink of β(t)
        sol = solve_ivp(
            rhs,
            (k * period / c, (k + 1) * period / c),
            z,
            method="LSODA",
            rtol=1e-12,
            atol=1e-15,
            first_step=1e-4,
        )
        assert sol.success
        z = sol.y[:, -1]
    return d @ z


def lsoda_monodromy(loop: AzimuthLoop, beta, period: float) -> np.ndarray:
    return np.column_stack([lsoda_flow(loop, beta, period, e, period) for e in np.eye(2)])


@pytest.fixture(scope="module")
def paper_result():
    return falsify_rate(PAPER)


@pytest.mark.slow
def test_paper_claim_and_bracket(paper_result) -> None:
    res = paper_result
    assert res.status is LmiStatus.NOT_CERTIFIED and res.extra["falsified"]
    assert math.isnan(res.beta_max_rad)  # falsification never certifies
    beta_u = res.extra["beta_unstable_rad"]
    assert QUADRATIC_BOUND <= beta_u < PAPER_BETA_MAX
    assert res.extra["paper_claim_refuted"]
    assert res.extra["beta_stable_rad"] == pytest.approx(QUADRATIC_BOUND, abs=2e-4)
    assert res.extra["spectral_radius"] > 1 + 1e-6
    # the valid rate-polytope LMI (another engineer's code, a lower bound on the same margin)
    # must not certify anything this search breaks
    rate = certify("rate-polytope", PAPER)
    assert rate.status is LmiStatus.CERTIFIED
    assert rate.beta_max_rad < beta_u


@pytest.mark.slow
@pytest.mark.parametrize("tag", ["", "top_"])
def test_reported_trajectories_are_admissible_and_destabilise(paper_result, tag: str) -> None:
    ex = paper_result.extra
    t = paper_result.matrices[f"{tag}trajectory_t_min"]
    b = paper_result.matrices[f"{tag}trajectory_beta_rad"]
    np.testing.assert_allclose(b, beta_wave(ex, tag, t), atol=1e-12)
    assert b.min() >= 0.0 and b.max() <= ex["beta_search_top_rad"] + 1e-15
    slopes = np.abs(np.diff(beta_wave(ex, tag, np.linspace(0, ex[f"{tag}traj_period_min"], 20001))))
    assert slopes.max() / (ex[f"{tag}traj_period_min"] / 20000) <= PAPER.build_rate * (1 + 1e-9)

    period = ex[f"{tag}traj_period_min"]

    def beta(tt):
        return beta_wave(ex, tag, tt)

    phi = lsoda_monodromy(PAPER, beta, period)
    lam, vec = np.linalg.eig(phi)
    k = int(np.argmax(np.abs(lam)))
    rho = abs(lam[k])
    assert rho == pytest.approx(ex[f"{tag}spectral_radius"], rel=1e-8)
    assert abs(lam[k].imag) == 0.0  # det Φ < 1, so ρ > 1 must be a real eigenvalue
    x0 = np.real(vec[:, k])
    n = 20
    growth = np.linalg.norm(lsoda_flow(PAPER, beta, n * period, x0, period)) / np.linalg.norm(x0)
    assert growth > 1.0 + 0.5 * n * (rho - 1.0)
    assert growth == pytest.approx(rho**n, rel=1e-7)
    # the module's own LSODA re-simulation says the same
    assert ex[f"{tag}resim_growth"] == pytest.approx(rho ** ex[f"{tag}resim_periods"], rel=1e-7)


def test_no_destabilising_trajectory_below_the_quadratic_bound() -> None:
    rng = np.random.default_rng(7)
    for beta_bar in (0.9, QUADRATIC_BOUND - 0.005):
        traj, rho = search_destabilising(PAPER, beta_bar, rng=rng, n_random=1500, n_refine=3)
        assert rho <= 1.0 + 1e-9
        assert traj.beta_hi <= beta_bar
    res = falsify_rate(PAPER, beta_max=1.0)
    assert res.status is LmiStatus.INACCURATE and not res.extra["falsified"]
    assert math.isnan(res.extra["beta_unstable_rad"])


@settings(max_examples=15, deadline=None)
@given(
    lo=st.floats(0.0, 1.0),
    hi=st.floats(0.0, 1.0),
    d_lo=st.floats(0.0, 300.0),
    d_hi=st.floats(0.0, 300.0),
)
def test_grid_monodromy_matches_solve_ivp(lo: float, hi: float, d_lo: float, d_hi: float) -> None:
    beta_bar = 1.55
    b_hi = beta_bar * max(lo, hi)
    b_lo = beta_bar * min(lo, hi)
    grid = RampGrid(PAPER, beta_bar)
    r = grid.sqrt_a1
    phi_z = grid.monodromy(
        np.array([b_lo]), np.array([b_hi]), np.array([d_lo * r]), np.array([d_hi * r])
    )[0]
    d = np.diag([1.0, r])
    phi_grid = d @ phi_z @ np.linalg.inv(d)
    phi_ref = monodromy(PAPER, Trajectory(b_lo, b_hi, d_lo, d_hi, PAPER.build_rate))
    scale = np.linalg.norm(phi_ref, 2)
    np.testing.assert_allclose(phi_grid, phi_ref, atol=1e-8 * scale)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-30.0, 30.0), min_size=4, max_size=4))
def test_expm2_matches_scipy(entries: list[float]) -> None:
    m = np.array(entries).reshape(2, 2)
    ref = expm(m)
    np.testing.assert_allclose(expm2(m), ref, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(ref).max()))


@pytest.mark.slow
def test_search_is_deterministic() -> None:
    kw = {"beta_max": 1.35, "tol": 2e-2, "n_random": 300, "n_refine": 1, "seed": 3}
    a, b = falsify_rate(PAPER, **kw), falsify_rate(PAPER, **kw)
    assert a.extra["falsified"]
    assert a.extra["beta_unstable_rad"] == b.extra["beta_unstable_rad"]
    assert a.extra["spectral_radius"] == b.extra["spectral_radius"]


# --- the README's falsification numbers, re-simulated by a plain RK4 written here -----------


def _f(beta: float, controller: str) -> float:
    """p = f(β) by hand: 1/cos β (PI), 1/(cos β (1 + β²/2 + 5β⁴/24)) (BPI, N_c = 3)."""
    if controller == "pi":
        return 1.0 / math.cos(beta)
    return 1.0 / (math.cos(beta) * (1 + beta**2 / 2 + 5 * beta**4 / 24))


def rk4_monodromy(loop: AzimuthLoop, ex: dict, steps: int) -> np.ndarray:
    """Φ(T) of ẋ = A(f(β(t))) x over one period of the reported trapezoid, classical RK4 with
    ``steps`` equal steps on each of its four pieces (so no step crosses a kink), in the time
    unit 1/√(a k_ia) and state diag(1, √(a k_ia)) for conditioning."""
    w = math.sqrt(loop.build_rate * loop.kia)
    lo, hi, rate = ex["traj_beta_lo"], ex["traj_beta_hi"], ex["traj_rate"]
    ramp = (hi - lo) / rate
    pieces = [(ex["traj_dwell_lo"], lo, 0.0), (ramp, lo, rate), (ex["traj_dwell_hi"], hi, 0.0),
              (ramp, hi, -rate)]  # (duration min, β at its start, dβ/dt)

    def a_scaled(beta: float) -> np.ndarray:
        p = _f(beta, loop.controller)
        return np.array([[0.0, -1.0], [p, -loop.kpa * loop.build_rate * p / w]])

    phi = np.eye(2)
    for duration, beta0, slope in pieces:
        if duration <= 0.0:
            continue
        dt = duration / steps
        for k in range(steps):
            t = k * dt
            m0, mh, m1 = (a_scaled(beta0 + slope * (t + f * dt)) for f in (0.0, 0.5, 1.0))
            k1 = m0 @ phi
            k2 = mh @ (phi + 0.5 * w * dt * k1)
            k3 = mh @ (phi + 0.5 * w * dt * k2)
            k4 = m1 @ (phi + w * dt * k3)
            phi = phi + w * dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return phi


@pytest.mark.slow
@pytest.mark.parametrize(("controller", "beta_readme"), [("bpi", 1.2568), ("pi", 0.8024)])
def test_readme_falsification_re_simulated(paper_result, controller: str,
                                           beta_readme: float) -> None:
    """README: the BPI loop is destabilised by an admissible β(t) peaking at 1.2568 rad (a
    trapezoid from 0.555 rad at the full build rate, period 425 min), the PI loop at 0.8024.
    An RK4 written here, at two step sizes, must find the spectral radius above 1 by far more
    than its own discretisation error."""
    loop = PAPER if controller == "bpi" else AzimuthLoop(build_rate=4.6533e-3, controller="pi")
    res = paper_result if controller == "bpi" else falsify_rate(loop)
    ex = res.extra
    assert ex["falsified"] and round(ex["beta_unstable_rad"], 4) == beta_readme
    assert ex["traj_rate"] == loop.build_rate  # ramps at exactly the maximum build rate
    rho = [float(np.max(np.abs(np.linalg.eigvals(rk4_monodromy(loop, ex, n))))) for n in (400, 800)]
    assert rho[1] - 1.0 > 100.0 * abs(rho[1] - rho[0]) > 0.0
    if controller == "bpi":
        assert round(ex["traj_beta_lo"], 3) == 0.555
        assert round(ex["traj_period_min"]) == 425
        assert rho[1] - 1.0 == pytest.approx(2.7e-5, rel=0.05)
