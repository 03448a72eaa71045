"""Delay certificates: the exact margin, Wirtinger and Jensen LKFs (docs/lmi.md, beyond the paper).

Reference answers: the published benchmark A = [[−2, 0], [0, −0.9]], A_d = [[−1, 0], [−1, −1]]
(Seuret & Gouaisbaut 2013: Jensen 4.47, Wirtinger 6.059, exact 6.1726), the paper's Table 2
quadratic-polytope bound 1.1464, and characteristic roots computed independently here by a
Chebyshev pseudospectral discretisation of the DDE's infinitesimal generator (Breda, Maset &
Vermiglio 2005), built from the loop equations of docs/model.md §3 and docs/simulation.md §1,
written out here; python-control's ``margin`` (a test-only oracle) for the frozen loop's
phase margin and crossover.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bpicert.shared.errors import SpecError
from bpicert.shared.lmi.delay_margin import (
    _local_quadratic_bound,
    cqlf_exists_2x2,
    delay_margin,
    delay_matrices,
    frozen_delay_margin,
    matrix_delay_margin,
)
from bpicert.shared.lmi.result import AzimuthLoop, LmiStatus
from bpicert.shared.lmi.wirtinger import delay_jensen, delay_lmi_hmax, delay_wirtinger

PAPER = AzimuthLoop(build_rate=4.6533e-3, kpa=0.13, kia=0.01)
BENCH_A = np.array([[-2.0, 0.0], [0.0, -0.9]])
BENCH_AD = np.array([[-1.0, 0.0], [-1.0, -1.0]])


# --- independent root computation ---------------------------------------------------------


def cheb(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Trefethen's Chebyshev differentiation matrix and nodes x_j = cos(jπ/n)."""
    x = np.cos(np.pi * np.arange(n + 1) / n)
    c = np.hstack([2.0, np.ones(n - 1), 2.0]) * (-1.0) ** np.arange(n + 1)
    dx = x[:, None] - x[None, :]
    d = np.outer(c, 1.0 / c) / (dx + np.eye(n + 1))
    return d - np.diag(d.sum(axis=1)), x


def dde_roots(a: np.ndarray, ad: np.ndarray, h: float, n: int = 40) -> np.ndarray:
    """Approximate characteristic roots of ẋ = A x + A_d x(t − h) (the generator's spectrum)."""
    m = a.shape[0]
    d, _ = cheb(n)
    gen = np.kron((2.0 / h) * d, np.eye(m))
    gen[:m, :] = 0.0
    gen[:m, :m] = a
    gen[:m, -m:] = ad
    return np.linalg.eigvals(gen)


def loop_dde(loop: AzimuthLoop, p: float) -> tuple[np.ndarray, np.ndarray]:
    """docs/model.md §3, docs/simulation.md §1 written out: e = r − θ(t − h) with r = 0, ė_aa = e
    (the integrator
    integrates the measured error), θ̇ = a p (k_pa e + k_ia e_aa); state [e_aa, θ]."""
    a = loop.build_rate * p
    undelayed = np.array([[0.0, 0.0], [a * loop.kia, 0.0]])
    delayed = np.array([[0.0, -1.0], [0.0, -a * loop.kpa]])
    return undelayed, delayed


def rightmost(loop: AzimuthLoop, p: float, h: float) -> np.ndarray:
    """Roots in scaled time (unit 1/√(a k_ia p)), sorted by decreasing real part."""
    a0, ad = loop_dde(loop, p)
    c = 1.0 / math.sqrt(loop.build_rate * loop.kia * p + (loop.build_rate * loop.kpa * p) ** 2)
    r = dde_roots(c * a0, c * ad, h / c)
    return r[np.argsort(-r.real)] / c


# --- the exact margin ----------------------------------------------------------------------


def test_spectral_reference_reproduces_the_published_exact_margin() -> None:
    # the reference method itself, on the benchmark: stable just below 6.1726, not above
    assert rightmost_max(BENCH_A, BENCH_AD, 6.17) < 0.0 < rightmost_max(BENCH_A, BENCH_AD, 6.175)


def rightmost_max(a: np.ndarray, ad: np.ndarray, h: float) -> float:
    return float(dde_roots(a, ad, h).real.max())


def test_matrix_delay_margin_on_the_published_benchmark() -> None:
    h, w = matrix_delay_margin(BENCH_A, BENCH_AD)
    assert h == pytest.approx(6.1726, abs=1e-4)
    # the crossing root is jω: det(jωI − A − A_d e^{−jωh}) = 0
    s = 1j * w
    assert abs(np.linalg.det(s * np.eye(2) - BENCH_A - BENCH_AD * np.exp(-s * h))) < 1e-10


@pytest.mark.parametrize("p", [1.0, 1.2041, 37.0, 2964.75])
def test_frozen_margin_is_where_a_root_pair_crosses(p: float) -> None:
    h, wc, pm = frozen_delay_margin(PAPER, [p])
    h, wc = float(h[0]), float(wc[0])
    below, above = rightmost(PAPER, p, 0.995 * h), rightmost(PAPER, p, 1.005 * h)
    assert below[0].real < 0.0
    # exactly one complex pair in the right half-plane just above the margin
    assert above[0].real > 0.0 and above[1].real > 0.0 and above[2].real < 0.0
    assert abs(above[0].imag) == pytest.approx(wc, rel=1e-2)
    # at h* the crossing root sits on the imaginary axis at ±jω_c, as a root of the
    # quasi-polynomial s² + a p (k_pa s + k_ia) e^{−sh}
    at = rightmost(PAPER, p, h)
    assert abs(at[0].real) < 1e-8 * wc
    s = at[0]
    q = s * s + PAPER.build_rate * p * (PAPER.kpa * s + PAPER.kia) * np.exp(-s * h)
    assert abs(q) < 1e-8 * wc**2


def test_closed_form_agrees_with_the_matrix_method_and_state_form() -> None:
    for p in (1.0, 3.0, 500.0):
        a0, ad = delay_matrices(PAPER, p)
        ref0, refd = loop_dde(PAPER, p)
        np.testing.assert_allclose(a0, ref0)
        np.testing.assert_allclose(ad, refd)
        h, wc, _ = frozen_delay_margin(PAPER, [p])
        hm, wm = matrix_delay_margin(a0 / wc[0], ad / wc[0])
        assert hm / wc[0] == pytest.approx(h[0], rel=1e-9)


def test_margin_curve_over_the_polytope() -> None:
    res = delay_margin(PAPER, beta_max=1.5707)
    assert res.status is LmiStatus.CERTIFIED
    curve = res.matrices["delay_margin_min"]
    assert np.all(np.diff(curve) < 0)  # decreasing in p, so the worst case is p̄
    assert res.p_bar == pytest.approx(2964.8, rel=1e-4)  # docs/lmi.md
    assert res.extra["worst_beta_rad"] == pytest.approx(1.5707)
    assert res.extra["delay_max_min"] == pytest.approx(float(curve.min()))
    # the worst margin is genuinely where the root crosses
    h = res.extra["delay_max_min"]
    assert (
        rightmost(PAPER, res.p_bar, 0.995 * h)[0].real
        < 0
        < rightmost(PAPER, res.p_bar, 1.005 * h)[0].real
    )
    # the paper's 4.5 min sensor delay is tolerated for frozen p near horizontal, not near vertical
    assert res.extra["delay_margin_at_p1_min"] > 4.5 > h


def test_default_beta_is_the_quadratic_polytope_bound() -> None:
    res = delay_margin(PAPER)
    assert res.beta_max_rad == pytest.approx(1.1464, abs=2e-4)  # paper Table 2
    assert res.extra["beta_max_source"] in {"quadratic-polytope", "local-cqlf"}


def test_local_cqlf_fallback_reproduces_the_paper_bound() -> None:
    assert _local_quadratic_bound(PAPER, 1e-5) == pytest.approx(1.1464, abs=1e-4)


def test_shorten_narendra_cases() -> None:
    stable = np.array([[-1.0, 0.3], [0.3, -2.0]])
    assert cqlf_exists_2x2(stable, np.array([[-3.0, -0.1], [-0.1, -0.5]]))  # P = I works
    # two lightly damped oscillators rotated against each other: switching destabilises
    a1 = np.array([[-0.1, 1.0], [-10.0, -0.1]])
    a2 = np.array([[-0.1, 10.0], [-1.0, -0.1]])
    assert not cqlf_exists_2x2(a1, a2)
    assert not cqlf_exists_2x2(stable, np.array([[1.0, 0.0], [0.0, -1.0]]))  # not Hurwitz


def test_bad_beta_max_is_a_spec_error() -> None:
    with pytest.raises(SpecError, match="beta_max"):
        delay_margin(PAPER, beta_max=2.0)
    with pytest.raises(SpecError, match="options"):
        delay_wirtinger(PAPER, bogus=1)


# --- Lyapunov–Krasovskii certificates ------------------------------------------------------


def wirtinger_lmi(a: np.ndarray, ad: np.ndarray, h: float, P, S, R) -> np.ndarray:
    """Seuret & Gouaisbaut 2013 Thm 5 written out independently, as one matrix."""
    n = a.shape[0]
    i, z = np.eye(n), np.zeros((n, n))
    e1, e2, e3 = np.hstack([i, z, z]), np.hstack([z, i, z]), np.hstack([z, z, i])
    g1 = np.vstack([e1, h * e3])
    g0 = np.vstack([a @ e1 + ad @ e2, e1 - e2])
    gx = a @ e1 + ad @ e2
    om = e1 + e2 - 2 * e3
    phi = g1.T @ P @ g0 + g0.T @ P @ g1 + e1.T @ S @ e1 - e2.T @ S @ e2
    phi -= (e1 - e2).T @ R @ (e1 - e2) + 3 * om.T @ R @ om
    return phi + h * h * gx.T @ R @ gx


def test_wirtinger_and_jensen_on_the_published_benchmark() -> None:
    jen = delay_lmi_hmax([BENCH_A], [BENCH_AD], method="jensen")
    wir = delay_lmi_hmax([BENCH_A], [BENCH_AD], method="wirtinger")
    assert jen.status is LmiStatus.CERTIFIED and wir.status is LmiStatus.CERTIFIED
    assert jen.h_max == pytest.approx(4.47, abs=0.01)
    assert wir.h_max == pytest.approx(6.059, abs=2e-3)
    assert jen.h_max < wir.h_max < 6.1726
    assert min(wir.margins.values()) > 0 and min(jen.margins.values()) > 0
    # the returned certificate satisfies the theorem as written here, in the solver's coordinates
    d, c = wir.matrices["state_scaling"], float(wir.matrices["time_unit"][0])
    sa = c * np.diag(1 / d) @ BENCH_A @ np.diag(d)
    sad = c * np.diag(1 / d) @ BENCH_AD @ np.diag(d)
    P, S, R = (wir.matrices[k] for k in ("P0", "S0", "R0"))
    lmi = wirtinger_lmi(sa, sad, wir.h_max / c, P, S, R)
    assert np.linalg.eigvalsh(0.5 * (lmi + lmi.T)).max() < 0
    assert min(np.linalg.eigvalsh(x).min() for x in (P, S, R)) > 0


def test_delay_notions_on_the_paper_loop() -> None:
    beta = 1.5
    exact = delay_margin(PAPER, beta_max=beta)
    wir = delay_wirtinger(PAPER, beta_max=beta)
    jen = delay_jensen(PAPER, beta_max=beta)
    assert wir.status is LmiStatus.CERTIFIED and jen.status is LmiStatus.CERTIFIED
    h_exact = exact.extra["delay_max_min"]
    assert wir.extra["delay_exact_min"] == pytest.approx(h_exact)
    assert 0 < jen.extra["delay_max_min"] <= wir.extra["delay_max_min"] < h_exact
    assert wir.extra["ratio_to_exact"] > 0.9  # Wirtinger is nearly exact on this 2×2 loop
    # the polytope certificate is no better than either frozen vertex
    assert wir.extra["delay_max_min"] <= min(wir.extra["h_max_p1_min"], wir.extra["h_max_pbar_min"])
    # and it is true: every p in [1, p̄] is stable at the certified delay (independent roots)
    h = wir.extra["delay_max_min"]
    for p in np.linspace(1.0, wir.p_bar, 7):
        assert rightmost(PAPER, float(p), h)[0].real < 0


def test_delay_notions_with_time_varying_p() -> None:
    res = delay_wirtinger(PAPER, beta_max=1.1, variation="rate")
    assert res.status is LmiStatus.CERTIFIED
    assert res.extra["variation"] == "rate"
    assert 0 < res.extra["delay_max_min"] < res.extra["delay_exact_min"]
    assert min(res.margins.values()) > 0
    # falsify-rate finds a destabilising admissible β(t) with max β ≈ 1.257 even without delay
    # (test_lmi_falsify); a valid rate certificate must therefore fail at 1.3
    assert delay_wirtinger(PAPER, beta_max=1.3, variation="rate").status is LmiStatus.NOT_CERTIFIED


def test_frozen_certificate_curve_tracks_the_exact_margin() -> None:
    res = delay_jensen(PAPER, beta_max=1.5, n_frozen=4)
    cert, exact = res.matrices["frozen_h_max_curve_min"], res.matrices["frozen_h_exact_curve_min"]
    betas = res.matrices["frozen_beta_rad"]
    h_ref = frozen_delay_margin(PAPER, [PAPER.p_of_beta(b) for b in betas])[0]
    np.testing.assert_allclose(exact, h_ref)
    assert np.all(cert < exact) and np.all(cert > 0.5 * exact)
    # the polytope certificate cannot beat any frozen point of the range
    assert res.extra["delay_max_min"] <= cert.min()


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(1e-4, 0.1),
    kpa=st.floats(0.01, 5.0),
    kia=st.floats(1e-3, 1.0),
    p=st.floats(1.0, 1e3),
)
def test_closed_form_matches_matrix_method_for_any_gains(
    a: float, kpa: float, kia: float, p: float
) -> None:
    loop = AzimuthLoop(build_rate=a, kpa=kpa, kia=kia)
    h, wc, _ = frozen_delay_margin(loop, [p])
    a0, ad = loop_dde(loop, p)
    hm, wm = matrix_delay_margin(a0 / wc[0], ad / wc[0])
    assert hm / wc[0] == pytest.approx(h[0], rel=1e-8)
    assert wm == pytest.approx(1.0, rel=1e-8)


def test_marginal_loop_without_proportional_gain_is_not_certified() -> None:
    res = delay_margin(AzimuthLoop(build_rate=4.6533e-3, kpa=0.0, kia=0.01), beta_max=1.0)
    assert res.status is LmiStatus.NOT_CERTIFIED
    assert res.extra["delay_max_min"] == 0.0


def test_benchmark_does_not_hinge_on_the_strictness_margin_or_the_solver() -> None:
    ref = delay_lmi_hmax([BENCH_A], [BENCH_AD], method="wirtinger")
    tighter = delay_lmi_hmax([BENCH_A], [BENCH_AD], method="wirtinger", min_margin=1e-8)
    assert tighter.h_max <= ref.h_max
    assert tighter.h_max == pytest.approx(ref.h_max, rel=2e-3)
    # SCS (first order, less accurate near the boundary) as a cross-check: it can only lose
    scs = delay_lmi_hmax([BENCH_A], [BENCH_AD], method="wirtinger", solver="SCS")
    assert scs.status is LmiStatus.CERTIFIED
    assert 0.95 * ref.h_max < scs.h_max <= ref.h_max * (1 + 1e-4)


# --- the README's delay numbers -------------------------------------------------------------


def _control_delay_margin(loop: AzimuthLoop, p: float) -> float:
    """PM/ω_c of L(s) = a p (k_pa s + k_ia)/s² by python-control (min)."""
    a = loop.build_rate * p
    _, pm_deg, _, wcp = control.margin(control.tf([a * loop.kpa, a * loop.kia], [1.0, 0.0, 0.0]))
    return math.radians(pm_deg) / wcp


def test_exact_margin_agrees_with_python_control() -> None:
    res = delay_margin(PAPER)  # over β ∈ [0, 1.1464], the quadratic bound
    assert res.p_bar == pytest.approx(1.2041, abs=5e-5)
    h_ref = _control_delay_margin(PAPER, res.p_bar)
    assert res.extra["delay_max_min"] == pytest.approx(h_ref, rel=1e-6)
    assert round(h_ref, 2) == 12.96  # README: 12.96 min over [0, 1.1464]
    near_vertical = delay_margin(PAPER, beta_max=1.5707)
    h_vert = _control_delay_margin(PAPER, near_vertical.p_bar)
    assert near_vertical.extra["delay_max_min"] == pytest.approx(h_vert, rel=1e-6)
    assert round(h_vert, 2) == 0.85  # README: 0.85 min at β = 1.5707
    # the paper's 4.5 min sensor delay: tolerated down to θ_inc ≈ 24°, not near vertical
    assert h_vert < 4.5 < h_ref
    assert math.degrees(math.pi / 2 - res.beta_max_rad) == pytest.approx(24.3, abs=0.05)


def test_lkf_bounds_over_the_quadratic_polytope() -> None:
    """README: Wirtinger 12.951 min (99.9 % of the exact margin), Jensen 12.914, and both true:
    every frozen p ∈ [1, p̄] keeps all characteristic roots (independent spectral
    discretisation) in the left half-plane at the certified delay."""
    wir, jen = delay_wirtinger(PAPER), delay_jensen(PAPER)
    assert wir.status is jen.status is LmiStatus.CERTIFIED
    assert wir.beta_max_rad == pytest.approx(1.1464, abs=1e-12)
    h_exact = _control_delay_margin(PAPER, wir.p_bar)
    assert round(wir.extra["delay_max_min"], 3) == 12.951
    assert round(jen.extra["delay_max_min"], 3) == 12.914
    assert 0.999 < wir.extra["delay_max_min"] / h_exact < 1.0
    for res in (wir, jen):
        h = res.extra["delay_max_min"]
        for p in np.linspace(1.0, res.p_bar, 5):
            assert rightmost(PAPER, float(p), h)[0].real < 0


def _wirtinger_rate_lmi(a: np.ndarray, ad: np.ndarray, h: float, P: np.ndarray,
                        P_dot: np.ndarray, S: np.ndarray, R: np.ndarray) -> np.ndarray:
    """:func:`wirtinger_lmi` plus the term ηᵀṖη of a time-varying P(λ(t)), η = G₁ζ."""
    n = a.shape[0]
    i, z = np.eye(n), np.zeros((n, n))
    g1 = np.vstack([np.hstack([i, z, z]), h * np.hstack([z, z, i])])
    return wirtinger_lmi(a, ad, h, P, S, R) + g1.T @ P_dot @ g1


@pytest.mark.parametrize(("beta_bar", "readme"), [(1.1, 3.15), (1.1464, 0.40)])
def test_delay_with_p_varying_at_the_maximum_rate(beta_bar: float, readme: float) -> None:
    """README: with p varying at the maximum rate as well, 3.15 min at β̄ = 1.1, 0.40 at 1.1464.
    The certificate (P(λ) = λ₁P₀ + λ₂P₁, S, R common) is re-checked here against the
    Wirtinger LMI written out above plus the Ṗ term, on a dense λ grid at both rate signs,
    with |λ̇₁| = a f'(β̄)/(f(β̄) − 1) computed here."""
    res = delay_wirtinger(PAPER, beta_max=beta_bar, variation="rate")
    assert res.status is LmiStatus.CERTIFIED
    h = res.extra["delay_max_min"]
    assert round(h, 2) == readme
    m = res.matrices
    d, c = m["state_scaling"], float(m["time_unit"][0])

    def scale(x: np.ndarray) -> np.ndarray:  # the solver's coordinates: z = diag(1/d) x, τ = t/c
        return c * np.diag(1 / d) @ x @ np.diag(d)

    p_bar = PAPER.p_of_beta(beta_bar)
    eps = 1e-6
    dp = (PAPER.p_of_beta(beta_bar + eps) - PAPER.p_of_beta(beta_bar - eps)) / (2 * eps)
    lam_rate = PAPER.build_rate * dp / (p_bar - 1.0) * c  # |λ̇₁| in the scaled time
    verts = [loop_dde(PAPER, 1.0), loop_dde(PAPER, p_bar)]
    for lam in np.linspace(0.0, 1.0, 41):
        a = scale(lam * verts[0][0] + (1 - lam) * verts[1][0])
        ad = scale(lam * verts[0][1] + (1 - lam) * verts[1][1])
        P = lam * m["P0"] + (1 - lam) * m["P1"]
        for sign in (-1.0, 1.0):
            lmi = _wirtinger_rate_lmi(a, ad, h / c, P, sign * lam_rate * (m["P0"] - m["P1"]),
                                      m["S0"], m["R0"])
            assert np.linalg.eigvalsh(0.5 * (lmi + lmi.T)).max() < 0, (lam, sign)
