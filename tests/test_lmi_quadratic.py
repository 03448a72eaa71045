"""Quadratic notions against the paper's Table 2 and the Shorten–Narendra closed form.

Reference answers here are not the code's own output: Table 2 is published, and for two
Hurwitz 2×2 matrices a common quadratic Lyapunov function exists iff neither A₁A₂ nor
A₁A₂⁻¹ has a negative real eigenvalue (Shorten & Narendra, 2003) — computed below with
plain numpy eigenvalues, independent of any LMI solver.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from bpicert.shared.lmi import PAPER_TABLE2_LOOP, AzimuthLoop, LmiStatus, certify
from bpicert.shared.lmi.quadratic import polytope_step


def shorten_narendra(a1: np.ndarray, a2: np.ndarray) -> bool:
    """CQLF exists for Hurwitz 2×2 A₁, A₂ iff A₁A₂ and A₁A₂⁻¹ have no negative real eig."""
    for m in (a1 @ a2, a1 @ np.linalg.inv(a2)):
        ev = np.linalg.eigvals(m)
        if np.any((np.abs(ev.imag) <= 1e-12 * np.abs(ev).max()) & (ev.real < 0)):
            return False
    return True


def critical_p(loop: AzimuthLoop) -> float:
    """Smallest p̄ > 1 where the closed form flips (A(1)A(p̄) gets a negative real eig)."""
    def g(p: float) -> float:
        m = loop.A(1.0) @ loop.A(p)
        return np.trace(m) ** 2 - 4 * np.linalg.det(m)

    return brentq(g, 1.0 + 1e-12, 1e6, xtol=1e-14)


def test_table2_quadratic_polytope_and_affine() -> None:
    for name in ("quadratic-polytope", "quadratic-affine"):
        res = certify(name, PAPER_TABLE2_LOOP)
        assert res.status is LmiStatus.CERTIFIED
        assert res.beta_max_rad == pytest.approx(1.1464, abs=1e-9)
        assert res.p_bar == pytest.approx(1.2041, abs=5e-5)
        assert res.margins["P"] > 0 and res.margins["lyapunov"] > 0


def test_table2_quadratic_grid_quantises_to_the_grid() -> None:
    res = certify("quadratic-grid", PAPER_TABLE2_LOOP)
    assert res.status is LmiStatus.CERTIFIED
    assert res.beta_max_rad == pytest.approx(1.14, abs=1e-12)
    # between grid points the grid LMIs do not change: the grid bound is the last grid point
    # at or below the boundary of the closed form, whatever the polytope search found
    p_star = critical_p(PAPER_TABLE2_LOOP)
    beta_star = brentq(lambda b: PAPER_TABLE2_LOOP.p_of_beta(b) - p_star, 0.5, 1.5, xtol=1e-13)
    assert res.beta_max_rad == pytest.approx(math.floor(beta_star / 0.01) * 0.01, abs=1e-12)


def test_polytope_bound_matches_closed_form_boundary() -> None:
    p_star = critical_p(PAPER_TABLE2_LOOP)
    assert p_star == pytest.approx(1.2041, abs=1e-4)  # the paper's p̄
    beta_star = brentq(lambda b: PAPER_TABLE2_LOOP.p_of_beta(b) - p_star, 0.5, 1.5, xtol=1e-13)
    res = certify("quadratic-polytope", PAPER_TABLE2_LOOP)
    assert beta_star - 1e-4 <= res.beta_max_rad <= beta_star


def test_pi_baseline_closed_form() -> None:
    loop = AzimuthLoop(build_rate=4.6533e-3, controller="pi")
    p_star = critical_p(loop)
    beta_star = math.acos(1.0 / p_star)  # p = 1/cos β for the PI
    assert 0.5907 <= beta_star < 0.5908  # the README's PI bound, from the closed form alone
    res = certify("quadratic-polytope", loop)
    assert res.status is LmiStatus.CERTIFIED
    assert beta_star - 1e-4 <= res.beta_max_rad <= beta_star


def test_slow_build_rate_closed_form() -> None:
    # the quadratic bound depends on a through the damping a·k_pa/(2√(a·k_ia)): at a = 1e-5
    # rad/min the closed form puts it at 0.6826 rad (README, beside pdl-affine's 0.8802)
    loop = AzimuthLoop(build_rate=1e-5)
    p_star = critical_p(loop)
    beta_star = brentq(lambda b: loop.p_of_beta(b) - p_star, 0.1, 1.5, xtol=1e-13)
    assert 0.6826 <= beta_star < 0.6827
    res = certify("quadratic-polytope", loop)
    assert beta_star - 1e-4 <= res.beta_max_rad <= beta_star


def test_shorten_narendra_property_random_loops() -> None:
    rng = np.random.default_rng(np.random.SeedSequence(20261213))
    checked = {True: 0, False: 0}
    while sum(checked.values()) < 50:
        a = 10 ** rng.uniform(-3.5, 0.0)
        kpa = 10 ** rng.uniform(-2.0, 0.5)
        kia = 10 ** rng.uniform(-3.0, -0.5)
        p_bar = 10 ** rng.uniform(0.005, 1.5)
        loop = AzimuthLoop(build_rate=a, kpa=kpa, kia=kia)
        # decide away from the boundary: the closed form must agree at p̄(1 ± 1 %)
        verdicts = {shorten_narendra(loop.A(1.0), loop.A(p_bar * f)) for f in (0.99, 1.0, 1.01)}
        if len(verdicts) != 1:
            continue
        expected = verdicts.pop()
        step = polytope_step(loop, 1.0, p_bar)
        assert step.status in (LmiStatus.CERTIFIED, LmiStatus.NOT_CERTIFIED), step.raw_status
        assert (step.status is LmiStatus.CERTIFIED) == expected, (a, kpa, kia, p_bar)
        checked[expected] += 1
    assert checked[True] >= 5 and checked[False] >= 5  # both answers were exercised


@pytest.mark.parametrize("name", ["quadratic-polytope", "quadratic-grid", "pdl-affine"])
def test_margin_choice_does_not_change_beta(name: str) -> None:
    hi = certify(name, PAPER_TABLE2_LOOP, eps=1e-6)
    lo = certify(name, PAPER_TABLE2_LOOP, eps=1e-8)
    assert hi.status is lo.status is LmiStatus.CERTIFIED
    assert abs(hi.beta_max_rad - lo.beta_max_rad) <= 1e-4 + 1e-12


def test_balancing_does_not_change_the_verdict() -> None:
    ref = certify("quadratic-polytope", PAPER_TABLE2_LOOP)
    w = math.sqrt(PAPER_TABLE2_LOOP.a1 * 1.1)
    rng = np.random.default_rng(7)
    for _ in range(3):
        s, d = w * 10 ** rng.uniform(-0.5, 0.5), w * 10 ** rng.uniform(-0.5, 0.5)
        other = certify("quadratic-polytope", PAPER_TABLE2_LOOP, balance=(s, d))
        assert other.status is LmiStatus.CERTIFIED
        assert other.beta_max_rad == pytest.approx(ref.beta_max_rad, abs=1e-4 + 1e-12)
    # a loop that is well scaled already: balancing on or off gives the same β̄
    scaled = AzimuthLoop(build_rate=1.0, kpa=0.3, kia=1.0)
    on = certify("quadratic-polytope", scaled)
    off = certify("quadratic-polytope", scaled, balance=False)
    assert on.status is off.status
    assert on.beta_max_rad == pytest.approx(off.beta_max_rad, abs=1e-4 + 1e-12)


def test_certificate_matrix_is_a_lyapunov_function_in_original_units() -> None:
    res = certify("quadratic-polytope", PAPER_TABLE2_LOOP)
    P = res.matrices["P"]
    for p in (1.0, 0.5 * (1.0 + res.p_bar), res.p_bar):
        A = PAPER_TABLE2_LOOP.A(p)
        lyap = A.T @ P + P @ A
        # scale-free test: −lyap ≻ 0 via its (1,1) entry and determinant
        assert lyap[0, 0] < 0 and np.linalg.det(lyap / np.abs(lyap).max()) > 0


def test_scs_cross_check_agrees() -> None:
    ref = certify("quadratic-polytope", PAPER_TABLE2_LOOP)
    scs = certify("quadratic-polytope", PAPER_TABLE2_LOOP, solver="SCS")
    # SCS is first order: it may stop short (inaccurate steps are never passes), never beyond
    assert scs.status is LmiStatus.CERTIFIED
    assert ref.beta_max_rad - 2e-3 <= scs.beta_max_rad <= ref.beta_max_rad + 1e-12


def test_inclination_loop_is_exponentially_stable_both_readings() -> None:
    from bpicert.shared.lmi import inclination_loop_check

    for reading in ("rad", "deg"):
        chk = inclination_loop_check(4.6533e-3, 0.15, 0.01, reading)
        assert chk.exponentially_stable and chk.certified
        assert np.all(chk.eigenvalues.real < 0)
        # closed form: s² + k_pi a s + k_ii a, decay rate = k_pi a / 2 (complex pair here)
        scale = 180 / math.pi if reading == "deg" else 1.0
        assert chk.decay_rate_per_min == pytest.approx(0.15 * scale * 4.6533e-3 / 2, rel=1e-9)
    bad = inclination_loop_check(4.6533e-3, -0.15, 0.01)
    assert not bad.exponentially_stable and not bad.certified


def test_bad_loop_is_a_spec_error() -> None:
    from bpicert.shared.errors import SpecError

    with pytest.raises(SpecError, match="build_rate"):
        certify("quadratic-polytope", AzimuthLoop(build_rate=-1.0))
    with pytest.raises(SpecError, match="notion"):
        certify("no-such-notion", PAPER_TABLE2_LOOP)


def test_exact_check_catches_solver_false_positives_beyond_the_boundary() -> None:
    """With a margin below the solver's own accuracy (ε = 1e-12) Clarabel reports t ≥ ε at
    β̄ beyond the closed-form boundary; the exact a-posteriori check rejects those steps
    (inaccurate, never a pass), so β̄ still respects the Shorten–Narendra boundary."""
    p_star = critical_p(PAPER_TABLE2_LOOP)
    beta_star = brentq(lambda b: PAPER_TABLE2_LOOP.p_of_beta(b) - p_star, 0.5, 1.5, xtol=1e-13)
    res = certify("quadratic-polytope", PAPER_TABLE2_LOOP, eps=1e-12)
    assert res.status is LmiStatus.CERTIFIED
    assert res.beta_max_rad <= beta_star
    assert res.extra["n_inaccurate_steps"] > 0  # the solver did claim too much (observed)
