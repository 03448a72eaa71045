"""Rate-bounded notions: Theorem 3 as printed (paper's published numbers) and its valid form.

The decisive independent check: a certificate V = xᵀP(λ)x must make
dV/dt = xᵀ(A(λ)ᵀP(λ) + P(λ)A(λ) + Σⱼ λ̇ⱼPⱼ)x negative for every admissible (λ, λ̇). That
condition is affine in λ̇ but *quadratic* in λ (A(λ)ᵀP(λ) has λ₁λ₂ cross terms), so one
violating (λ, λ̇) refutes a certificate, while proving one needs every λ ∈ [0, 1]: below, the
derivative is written out from the returned P₁, P₂ as a matrix polynomial in λ₁ and shown
negative definite on [0, 1] at both rate vertices exactly (rational Bernstein coefficients
with subdivision) — nothing of the slack-variable LMI, of the product's rate-vertex matrix or
of its parameter range is reused.
"""

from __future__ import annotations

import math
from fractions import Fraction
from math import comb

import numpy as np
import pytest

from bpicert.shared.lmi import PAPER_TABLE2_LOOP, AzimuthLoop, LmiStatus, certify
from bpicert.shared.lmi.rate import rate_vertex_matrix


def _neg_def_exact(m: np.ndarray) -> bool:
    a = [[Fraction(float(m[i, j])) for j in range(2)] for i in range(2)]
    sym01 = (a[0][1] + a[1][0]) / 2
    return a[0][0] < 0 and a[0][0] * a[1][1] - sym01 * sym01 > 0


def _lyapunov_derivative_pairs(loop: AzimuthLoop, res) -> dict[tuple[int, int], bool]:
    p_lo, p_hi, pdot = loop.parameter_range(res.beta_max_rad)
    L = rate_vertex_matrix(p_lo, p_hi, pdot)
    P = [res.matrices["P1"], res.matrices["P2"]]
    A = [loop.A(p_lo), loop.A(p_hi)]
    out = {}
    for i in range(2):
        for k in range(2):
            d = A[i].T @ P[i] + P[i] @ A[i] + L[0, k] * P[0] + L[1, k] * P[1]
            out[(i, k)] = _neg_def_exact(d / np.abs(d).max())
    return out


# --- exact polynomial positivity on [0, 1] ------------------------------------------------

Poly = list[Fraction]  # coefficients of 1, t, t², …


def _padd(a: Poly, b: Poly) -> Poly:
    n = max(len(a), len(b))
    return [(a[i] if i < len(a) else 0) + (b[i] if i < len(b) else 0) for i in range(n)]


def _pmul(a: Poly, b: Poly) -> Poly:
    out = [Fraction(0)] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] += x * y
    return out


def _positive_on_unit_interval(c: Poly, depth: int = 60) -> bool:
    """Exactly: Σ cᵢ tⁱ > 0 for every t ∈ [0, 1]. Bernstein coefficients all > 0 prove it;
    a non-positive end value refutes it; otherwise de Casteljau halves the interval."""
    n = len(c) - 1
    b = [sum(Fraction(comb(k, i), comb(n, i)) * c[i] for i in range(k + 1)) for k in range(n + 1)]

    def positive(b: list[Fraction], depth: int) -> bool:
        if min(b) > 0:
            return True
        if b[0] <= 0 or b[-1] <= 0 or depth == 0:
            return False
        rows = [b]
        while len(rows[-1]) > 1:
            r = rows[-1]
            rows.append([(r[i] + r[i + 1]) / 2 for i in range(len(r) - 1)])
        left, right = [r[0] for r in rows], [r[-1] for r in reversed(rows)]
        return positive(left, depth - 1) and positive(right, depth - 1)

    return positive(b, depth)


def _f_bpi(beta: float) -> float:
    """p = 1/(cos β (1 + β²/2 + 5β⁴/24)), the BPI loop gain multiplier (N_c = 3), by hand."""
    return 1.0 / (math.cos(beta) * (1 + beta**2 / 2 + 5 * beta**4 / 24))


def _f_pi(beta: float) -> float:
    return 1.0 / math.cos(beta)


def _derivative_negative_for_every_rate(loop: AzimuthLoop, beta_bar: float, P1: np.ndarray,
                                        P2: np.ndarray) -> bool:
    """V = xᵀP(λ)x decreases along every trajectory with β ∈ [0, β̄], |β̇| ≤ a, exactly.

    p ∈ [1, f(β̄)] (f increasing), |ṗ| ≤ a·f'(β̄) (f' increasing, by a central difference,
    widened 1e-6). With p = λ₁p₁ + λ₂p₂ (λ₂ = 1 − λ₁), λ̇₁ = −ṗ/(p₂ − p₁), so
    Σλ̇ⱼPⱼ = ṗ(P₂ − P₁)/(p₂ − p₁). −D(λ₁) ≻ 0 on [0, 1] ⇔ −D₁₁ > 0 and det(−D) > 0 there.
    """
    f = _f_bpi if loop.controller == "bpi" else _f_pi
    h = 1e-6
    pdot = loop.build_rate * (f(beta_bar + h) - f(beta_bar - h)) / (2 * h) * (1 + 1e-6)
    fr = Fraction
    p1, p2 = fr(1.0), fr(f(beta_bar))
    a1, a2 = fr(loop.kia) * fr(loop.build_rate), fr(loop.kpa) * fr(loop.build_rate)
    P = [[[fr(float(P2[i, j])), fr(float(P1[i, j])) - fr(float(P2[i, j]))] for j in range(2)]
         for i in range(2)]  # P(λ₁) = P₂ + λ₁(P₁ − P₂), entries as polynomials in λ₁
    p_t = [p2, p1 - p2]  # p(λ₁)
    A = [[[fr(0)], [fr(-1)]], [_pmul([a1], p_t), _pmul([-a2], p_t)]]
    for sign in (-1, 1):
        rate = fr(sign) * fr(pdot) / (p2 - p1)
        D = [[[fr(0)] for _ in range(2)] for _ in range(2)]
        for i in range(2):
            for j in range(2):
                for k in range(2):  # (AᵀP + PA)_ij = Σ_k A_ki P_kj + P_ik A_kj
                    term = _padd(_pmul(A[k][i], P[k][j]), _pmul(P[i][k], A[k][j]))
                    D[i][j] = _padd(D[i][j], term)
                D[i][j] = _padd(D[i][j], [rate * (fr(float(P2[i, j])) - fr(float(P1[i, j])))])
        neg = [[[-x for x in D[i][j]] for j in range(2)] for i in range(2)]
        det = _padd(_pmul(neg[0][0], neg[1][1]), [-x for x in _pmul(neg[0][1], neg[1][0])])
        if not (_positive_on_unit_interval(neg[0][0]) and _positive_on_unit_interval(det)):
            return False
    return True


def test_rate_vertex_matrix_reproduces_paper_l() -> None:
    L = rate_vertex_matrix(1.0, 2964.8, 143200.0)
    assert L[0, 0] == pytest.approx(48.3171, rel=1e-4)
    assert L[0, 0] == pytest.approx(L[1, 1]) and L[0, 1] == pytest.approx(-L[0, 0])
    assert L[1, 0] == pytest.approx(-L[0, 0])
    # columns are λ̇ at the rate vertices: Σⱼ l_jk = 0 and Σⱼ l_jk v_j = d_k
    assert np.allclose(L.sum(axis=0), 0.0, atol=1e-9)
    assert np.allclose(np.array([1.0, 2964.8]) @ L, [-143200.0, 143200.0])


def test_paper_parameters_at_1_5707() -> None:
    p_lo, p_hi, pdot = PAPER_TABLE2_LOOP.parameter_range(1.5707)
    assert p_lo == 1.0
    assert p_hi == pytest.approx(2964.8, abs=0.05)
    assert pdot == pytest.approx(143200, rel=1e-3)
    assert rate_vertex_matrix(p_lo, p_hi, pdot)[0, 0] == pytest.approx(48.3171, rel=1e-4)


def test_rate_polytope_paper_reproduces_1_5707() -> None:
    res = certify("rate-polytope-paper", PAPER_TABLE2_LOOP)
    assert res.status is LmiStatus.CERTIFIED
    assert res.beta_max_rad == pytest.approx(1.5707, abs=1e-12)
    assert res.p_bar == pytest.approx(2964.8, abs=0.05)
    assert res.extra["l11"] == pytest.approx(48.3171, rel=1e-4)
    assert min(res.margins.values()) > 0


def test_paper_xi_is_feasible_at_1_5707() -> None:
    res = certify("rate-polytope-paper", PAPER_TABLE2_LOOP, xi_grid=(0.9,), beta_max=1.5707)
    assert res.status is LmiStatus.CERTIFIED and res.beta_max_rad == pytest.approx(1.5707)
    assert res.extra["xi"] == 0.9


def test_paper_form_certificate_does_not_bound_every_rate() -> None:
    """At 1.5707 the printed Thm 3 certificate lets V grow on a cross pair (p_min, ṗ_max)."""
    res = certify("rate-polytope-paper", PAPER_TABLE2_LOOP)
    pairs = _lyapunov_derivative_pairs(PAPER_TABLE2_LOOP, res)
    assert pairs[(0, 0)] and pairs[(1, 1)]  # what eq. 59 imposes holds ...
    assert not (pairs[(0, 1)] and pairs[(1, 0)])  # ... but not for every admissible rate


@pytest.mark.parametrize(("controller", "readme"), [("bpi", 1.1522), ("pi", 0.6117)])
def test_valid_rate_polytope_bound_is_a_true_certificate(controller: str, readme: float) -> None:
    """The README's valid rate-bounded bounds (BPI 1.1522, PI 0.6117 rad): the certificate
    at that β̄ makes V decrease for every admissible (λ, λ̇) — proven exactly here."""
    loop = AzimuthLoop(build_rate=4.6533e-3, controller=controller)
    valid = certify("rate-polytope", loop)
    assert valid.status is LmiStatus.CERTIFIED
    assert valid.beta_max_rad == pytest.approx(readme, abs=1e-12)
    assert _derivative_negative_for_every_rate(loop, readme, valid.matrices["P1"],
                                               valid.matrices["P2"])
    # and the same check refutes the printed theorem's certificate at 1.5707
    paper = certify("rate-polytope-paper", loop)
    assert not _derivative_negative_for_every_rate(loop, 1.5707, paper.matrices["P1"],
                                                   paper.matrices["P2"])


def test_exact_positivity_check_is_sharp() -> None:
    # (t − ½)² + δ is positive on [0, 1] exactly when δ > 0, however small
    for delta, expected in ((Fraction(1, 10**12), True), (Fraction(0), False),
                            (Fraction(-1, 10**12), False)):
        c = [Fraction(1, 4) + delta, Fraction(-1), Fraction(1)]
        assert _positive_on_unit_interval(c) is expected
    assert not _positive_on_unit_interval([Fraction(1), Fraction(-2)])  # 1 − 2t, negative at 1


def test_valid_form_is_never_above_the_paper_form() -> None:
    # all pairs ⊃ the paper's pairs: any valid certificate is a paper-form certificate
    for a, kpa in ((2e-3, 0.13), (1e-2, 0.5)):
        loop = AzimuthLoop(build_rate=a, kpa=kpa, kia=0.01)
        valid = certify("rate-polytope", loop, beta_max=1.3, xi_relative=(5.0, 10.0, 20.0))
        paper = certify("rate-polytope-paper", loop, beta_max=1.3, xi_relative=(5.0, 10.0, 20.0))
        assert valid.beta_max_rad <= paper.beta_max_rad + 1e-12


@pytest.mark.slow
def test_rate_margin_choice() -> None:
    hi = certify("rate-polytope", PAPER_TABLE2_LOOP, eps=1e-6, beta_max=1.3)
    lo = certify("rate-polytope", PAPER_TABLE2_LOOP, eps=1e-8, beta_max=1.3)
    assert abs(hi.beta_max_rad - lo.beta_max_rad) <= 1e-4 + 1e-12


def test_scs_cross_check_of_the_printed_theorem() -> None:
    scs = certify("rate-polytope-paper", PAPER_TABLE2_LOOP, solver="SCS")
    assert scs.status is LmiStatus.CERTIFIED
    assert scs.beta_max_rad == pytest.approx(1.5707, abs=1e-12)
