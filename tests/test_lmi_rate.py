"""Rate-bounded notions: Theorem 3 as printed (paper's published numbers) and its valid form.

The decisive independent check: a certificate V = xᵀP(λ)x must make
dV/dt = xᵀ(A(λ)ᵀP(λ) + P(λ)A(λ) + Σⱼ λ̇ⱼPⱼ)x negative for every admissible (λ, λ̇). That
condition is affine in λ and in λ̇ separately, so it is evaluated below directly from the
returned P₁, P₂ at the four (vertex, rate-vertex) pairs, in exact rational arithmetic —
nothing of the slack-variable LMI is reused.
"""

from __future__ import annotations

from fractions import Fraction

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


def test_valid_rate_polytope_is_far_smaller_and_really_decreases() -> None:
    valid = certify("rate-polytope", PAPER_TABLE2_LOOP)
    assert valid.status is LmiStatus.CERTIFIED
    assert 1.0 < valid.beta_max_rad < 1.3  # far below the paper's 1.5707
    assert all(_lyapunov_derivative_pairs(PAPER_TABLE2_LOOP, valid).values())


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
