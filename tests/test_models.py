"""Plant models and E1 against closed-form answers."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from bpicert.shared.experiments import E1, E1_TERMS, compare_models, e1_trajectories, l2_error
from bpicert.shared.model.plant import carleman, linearised, nonlinear_rates, virtual_rates
from bpicert.shared.model.series import sec_coefficients
from bpicert.shared.units import DEG_PER_100FT


def test_euler_number_coefficients_in_the_bilinear_model() -> None:
    # s_n = |E_2n|/(2n)!: 1, 1/2, 5/24, 61/720, 277/8064, 50521/3628800
    expected = [Fraction(1), Fraction(1, 2), Fraction(5, 24), Fraction(61, 720)]
    expected += [Fraction(277, 8064), Fraction(50521, 3628800)]
    assert list(sec_coefficients(6)) == expected
    a = 2.0
    m = carleman(a, 6)
    azi = m.n_x - 1
    got = [m.B[azi, 1]] + [m.M[2 * n - 1, azi, 1] for n in range(1, 6)]
    np.testing.assert_allclose(got, [a * float(c) for c in expected], rtol=1e-15)


def test_carleman_matrices_match_the_paper_structure_for_n3() -> None:
    a = 0.7
    m = carleman(a, 3)  # z = [β, β², β³, β⁴, θ_azi]
    assert m.n_x == 5 and not m.A.any()
    B = np.zeros((5, 2))
    B[0, 0], B[4, 1] = -a, a
    np.testing.assert_array_equal(m.B, B)
    M = np.zeros((5, 5, 2))
    M[0, 1, 0] = -2 * a  # d(β²)/dt = −2aU_inc β
    M[1, 2, 0] = -3 * a
    M[2, 3, 0] = -4 * a
    M[1, 4, 1] = a / 2  # θ̇_azi ∋ a U_azi β²/2
    M[3, 4, 1] = 5 * a / 24
    np.testing.assert_array_equal(m.M, M)


def test_bilinear_rates_are_the_truncated_chain_rule() -> None:
    a, n = 0.3, 5
    m = carleman(a, n)
    rng = np.random.default_rng(0)
    for _ in range(5):
        inc, u = rng.uniform(0.6, 2.5), rng.normal(size=2)
        beta = math.pi / 2 - inc
        dz = m.rates(m.state(inc, 0.4), u)
        k = np.arange(1, 2 * n - 1)
        np.testing.assert_allclose(dz[:-1], -k * a * u[0] * beta ** (k - 1), rtol=1e-12)
        sec_n = sum(float(c) * beta ** (2 * i) for i, c in enumerate(sec_coefficients(n)))
        assert dz[-1] == pytest.approx(a * u[1] * sec_n, rel=1e-12)


def test_bilinear_n1_is_the_linear_model_at_horizontal() -> None:
    a = 0.01
    lin = linearised(a, math.pi / 2)
    A, B = lin.matrices
    bl = carleman(a, 1)
    assert bl.n_x == 1
    # the azimuth row of both: ẋ_azi = a U_azi
    assert bl.B[0, 1] == pytest.approx(B[1, 1]) and lin.b == pytest.approx(a)
    assert abs(lin.c) < 1e-15 and bl.B[0, 0] == 0.0 and not bl.M.any()
    t, traj = e1_trajectories(terms=(1,))
    np.testing.assert_allclose(traj["bilinear-N1"], traj["linear"], atol=1e-12)


def test_linearisation_off_horizontal() -> None:
    a, inc_hat, u_hat = 0.02, 1.0, 0.3
    lin = linearised(a, inc_hat, u_hat)
    assert lin.b == pytest.approx(a / math.sin(inc_hat))
    assert lin.c == pytest.approx(-lin.b / math.tan(inc_hat) * u_hat)
    # c is ∂θ̇_azi/∂θ_inc of the virtual model at the operating point
    eps = 1e-6
    f = [virtual_rates(inc_hat + s, 0.0, u_hat, 1.0, a)[1] for s in (eps, -eps)]
    assert (f[0] - f[1]) / (2 * eps) == pytest.approx(lin.c, rel=1e-6)


def test_virtual_controls_reproduce_the_nonlinear_model() -> None:
    rng = np.random.default_rng(1)
    inc, ui, ua = rng.uniform(0.2, 3.0, 20), rng.normal(size=20), rng.normal(size=20)
    rop, kdls, drop, turn = 1.0, 8 * DEG_PER_100FT, 1 * DEG_PER_100FT, 0.5 * DEG_PER_100FT
    u_tf, u_dls = np.arctan2(ua, ui), kdls * np.hypot(ui, ua)
    nl = nonlinear_rates(inc, u_tf, u_dls, rop, drop, turn)
    vr = virtual_rates(inc, ui, ua, rop, kdls, drop, turn)
    np.testing.assert_allclose(nl, vr, rtol=1e-12, atol=1e-15)


def test_e1_trajectories_match_closed_forms() -> None:
    # θ_inc = θ0 + a U_inc t; then θ_azi = (U_azi/U_inc)·[ln tan(θ/2)] and, for the bilinear
    # model, (U_azi/U_inc)·Σ s_n (β0^{2n+1} − β^{2n+1})/(2n+1)
    t, traj = e1_trajectories(terms=(3, 10))
    inc = E1.inc0 + E1.a * E1.u_inc * t
    k = E1.u_azi / E1.u_inc
    nl = k * (np.log(np.tan(inc / 2)) - math.log(math.tan(E1.inc0 / 2)))
    np.testing.assert_allclose(traj["nonlinear"], nl, atol=1e-10)
    b0, b = math.pi / 2 - E1.inc0, math.pi / 2 - inc
    for n in (3, 10):
        s = [float(c) for c in sec_coefficients(n)]
        bl = k * sum(
            c * (b0 ** (2 * i + 1) - b ** (2 * i + 1)) / (2 * i + 1) for i, c in enumerate(s)
        )
        np.testing.assert_allclose(traj[f"bilinear-N{n}"], bl, atol=1e-10)
    np.testing.assert_allclose(traj["linear"], E1.a * E1.u_azi * t, atol=1e-12)


def test_e1_error_decreases_monotonically_and_every_n_ge_2_beats_linear() -> None:
    rows = {r.model: r for r in compare_models()}
    assert list(rows) == ["linear"] + [f"bilinear-N{n}" for n in E1_TERMS]
    errs = [rows[f"bilinear-N{n}"].l2_error_rad for n in E1_TERMS]
    assert all(a > b for a, b in zip(errs, errs[1:], strict=False)), errs
    lin = rows["linear"].l2_error_rad
    assert all(rows[f"bilinear-N{n}"].l2_error_rad < lin for n in E1_TERMS if n >= 2)
    assert rows["bilinear-N1"].l2_error_rad == pytest.approx(lin, rel=1e-9)
    # the truncation error is the tail of the secant series at |β| ≤ 1.08: N = 18 is close
    assert errs[-1] < 1e-5 < errs[0]


def test_l2_error_is_the_integral_norm() -> None:
    t = np.linspace(0.0, 2.0, 201)
    # ∫₀² t² dt = 8/3
    assert l2_error(t, t, np.zeros_like(t)) == pytest.approx(math.sqrt(8 / 3), rel=1e-12)
