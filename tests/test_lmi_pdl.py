"""pdl-affine: the paper's pdlstab number, its relation to quadratic stability, and a dense
independent check of the returned Q(p) = Q₀ + pQ₁ over the whole (p, ṗ) box."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from bpicert.shared.lmi import PAPER_TABLE2_LOOP, AzimuthLoop, LmiStatus, certify


def _definite_exact(m: np.ndarray, sign: int) -> bool:
    a = [[Fraction(float(sign * m[i, j])) for j in range(2)] for i in range(2)]
    off = (a[0][1] + a[1][0]) / 2
    return a[0][0] > 0 and a[0][0] * a[1][1] - off * off > 0


def test_table2_pdl_affine() -> None:
    res = certify("pdl-affine", PAPER_TABLE2_LOOP)
    assert res.status is LmiStatus.CERTIFIED
    assert res.beta_max_rad == pytest.approx(1.1464, abs=1e-12)  # MATLAB pdlstab's value
    assert res.p_bar == pytest.approx(1.2041, abs=5e-5)


@pytest.mark.parametrize(
    ("a", "kpa", "kia", "controller"),
    [(4.6533e-3, 0.13, 0.01, "pi"), (1e-3, 0.13, 0.01, "bpi"), (4.6533e-3, 0.05, 0.02, "bpi")],
)
def test_pdl_is_never_below_quadratic(a: float, kpa: float, kia: float, controller: str) -> None:
    # Q₁ = 0 turns the PDL conditions into the quadratic ones (Q = P⁻¹)
    loop = AzimuthLoop(build_rate=a, kpa=kpa, kia=kia, controller=controller)
    quad = certify("quadratic-polytope", loop)
    pdl = certify("pdl-affine", loop)
    assert pdl.beta_max_rad >= quad.beta_max_rad - 1e-4 - 1e-12


@pytest.mark.parametrize(("a", "readme"), [(4.6533e-3, 1.1464), (1e-5, 0.8802)])
def test_pdl_certificate_holds_on_a_dense_box(a: float, readme: float) -> None:
    # the README's pdl-affine numbers: 1.1464 at the paper's build rate (pdlstab's value),
    # 0.8802 at a = 1e-5 rad/min, where it beats the quadratic 0.6826 (test_lmi_quadratic)
    loop = AzimuthLoop(build_rate=a)
    res = certify("pdl-affine", loop)
    assert res.status is LmiStatus.CERTIFIED
    assert res.beta_max_rad == pytest.approx(readme, abs=1e-12)
    q0, q1 = res.matrices["Q0"], res.matrices["Q1"]
    p_lo, p_hi, pdot = loop.parameter_range(res.beta_max_rad)
    for p in np.linspace(p_lo, p_hi, 101):
        a = loop.A(p)
        q = q0 + p * q1
        assert _definite_exact(q, +1)
        for r in (-pdot, 0.0, pdot):
            g = a @ q + q @ a.T - r * q1
            assert _definite_exact(g / np.abs(g).max(), -1), (p, r)


def test_scs_cross_check() -> None:
    scs = certify("pdl-affine", PAPER_TABLE2_LOOP, solver="SCS")
    ref = certify("pdl-affine", PAPER_TABLE2_LOOP)
    assert scs.status is LmiStatus.CERTIFIED
    assert ref.beta_max_rad - 2e-3 <= scs.beta_max_rad <= ref.beta_max_rad + 1e-12
