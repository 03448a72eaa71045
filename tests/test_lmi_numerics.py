"""Numerical protocol: exact definiteness checks, the one status mapping, balancing, bisection."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from bpicert.shared.lmi import PAPER_TABLE2_LOOP, AzimuthLoop, LmiStatus, certify
from bpicert.shared.lmi.bisect import Step, beta_cap, bisect_lattice, run_notion
from bpicert.shared.lmi.numerics import (
    Balance,
    SolveOutcome,
    classify,
    exact_positive_definite,
    exact_positive_semidefinite,
    loop_matrix,
)


def _hilbert(n: int) -> np.ndarray:
    return np.array([[Fraction(1, i + j + 1) for j in range(n)] for i in range(n)], dtype=object)


def _schur_last(m: np.ndarray) -> Fraction:
    """m[-1,-1] − bᵀ M₀⁻¹ b exactly (Gauss–Jordan in Fractions)."""
    n = m.shape[0] - 1
    aug = [[m[i, j] for j in range(n)] + [m[i, n]] for i in range(n)]
    for k in range(n):
        for i in range(n):
            if i != k:
                f = aug[i][k] / aug[k][k]
                aug[i] = [x - f * y for x, y in zip(aug[i], aug[k], strict=True)]
    sol = [aug[i][n] / aug[i][i] for i in range(n)]
    return m[n, n] - sum(m[i, n] * sol[i] for i in range(n))


def test_exact_checks_on_a_nearly_singular_6x6() -> None:
    h = _hilbert(6)  # Hilbert matrices are positive definite (λ_min ≈ 1e-8 for n = 6)
    assert exact_positive_definite(h) and exact_positive_semidefinite(h)
    s = _schur_last(h)
    assert s > 0
    singular = h.copy()
    singular[5, 5] = h[5, 5] - s  # determinant exactly zero: PSD, not PD
    assert not exact_positive_definite(singular)
    assert exact_positive_semidefinite(singular)
    indefinite = singular.copy()
    indefinite[5, 5] -= Fraction(1, 2**80)
    assert not exact_positive_definite(indefinite)
    assert not exact_positive_semidefinite(indefinite)


def test_exact_check_uses_the_symmetric_part() -> None:
    m = np.array([[Fraction(1), Fraction(4)], [Fraction(-4), Fraction(1)]], dtype=object)
    assert exact_positive_definite(m)  # xᵀMx = x₁² + x₂²


@pytest.mark.parametrize(
    ("kind", "t", "check", "expected"),
    [
        ("error", math.nan, None, LmiStatus.SOLVER_ERROR),
        ("infeasible", math.nan, None, LmiStatus.NOT_CERTIFIED),
        ("inaccurate", math.nan, None, LmiStatus.INACCURATE),
        ("solution", -1e-3, None, LmiStatus.NOT_CERTIFIED),
        ("solution-inaccurate", -1e-3, None, LmiStatus.INACCURATE),
        ("solution", 1e-3, True, LmiStatus.CERTIFIED),
        ("solution-inaccurate", 1e-3, True, LmiStatus.CERTIFIED),
        ("solution", 1e-3, False, LmiStatus.INACCURATE),
    ],
)
def test_classify(kind: str, t: float, check: bool | None, expected: LmiStatus) -> None:
    assert classify(SolveOutcome(kind, "x", t, 0.0, 0), 1e-7, check) is expected


def test_missing_solver_is_solver_error_never_a_pass() -> None:
    res = certify("quadratic-polytope", PAPER_TABLE2_LOOP, solver="NO_SUCH_SOLVER")
    assert res.status is LmiStatus.SOLVER_ERROR
    assert math.isnan(res.beta_max_rad)


def test_balance_is_a_similarity_and_time_scaling() -> None:
    a = PAPER_TABLE2_LOOP.A(1.2)
    bal = Balance(s=0.007, d=0.003)
    t = np.diag([1.0, bal.d])
    assert np.allclose(bal.matrix(a), np.linalg.inv(t) @ a @ t / bal.s)
    ev_a = np.sort_complex(np.linalg.eigvals(a))
    ev_b = np.sort_complex(np.linalg.eigvals(bal.matrix(a)) * bal.s)
    assert np.allclose(ev_a, ev_b, rtol=1e-9)
    # an exact (Fraction) pass gives the same numbers
    exact = bal.matrix(loop_matrix(Fraction(PAPER_TABLE2_LOOP.a1), Fraction(PAPER_TABLE2_LOOP.a2),
                                   Fraction(1.2)))
    assert np.allclose(exact.astype(float), bal.matrix(a), rtol=1e-15)
    # a Lyapunov certificate in balanced coordinates maps back to one in original units
    from scipy.linalg import solve_continuous_lyapunov

    ab = bal.matrix(a)
    pb = solve_continuous_lyapunov(ab.T, -np.eye(2))
    p = bal.lyapunov_to_original(pb)
    lyap = a.T @ p + p @ a
    assert np.all(np.linalg.eigvalsh(p) > 0) and np.all(np.linalg.eigvalsh(lyap) < 0)


def test_bisection_finds_the_largest_certified_lattice_point() -> None:
    calls: list[int] = []

    def oracle(k: int) -> Step:
        calls.append(k)
        return Step(LmiStatus.CERTIFIED if k <= 11464 else LmiStatus.NOT_CERTIFIED)

    k, _ = bisect_lattice(oracle, beta_cap(None, 1e-4))
    assert k == 11464 and beta_cap(None, 1e-4) == 15707
    assert len(calls) <= 17


def test_trouble_is_never_a_pass() -> None:
    def oracle(k: int) -> Step:
        if k <= 100:
            return Step(LmiStatus.CERTIFIED)
        return Step(LmiStatus.INACCURATE if k % 2 else LmiStatus.SOLVER_ERROR)

    import time

    res = run_notion("x", PAPER_TABLE2_LOOP, oracle, 1000, 1e-3, 0.0, time.perf_counter(), "s")
    assert res.status is LmiStatus.CERTIFIED and res.beta_max_rad == pytest.approx(0.1)
    assert res.extra["n_inaccurate_steps"] + res.extra["n_solver_error_steps"] > 0
    assert res.message

    res = run_notion("x", PAPER_TABLE2_LOOP, lambda k: Step(LmiStatus.SOLVER_ERROR), 10, 1e-3,
                     0.0, time.perf_counter(), "s")
    assert res.status is LmiStatus.SOLVER_ERROR and math.isnan(res.beta_max_rad)


def test_rows_are_flat_and_deterministic_apart_from_timing() -> None:
    rows = [certify("quadratic-polytope", PAPER_TABLE2_LOOP).to_row() for _ in range(2)]
    for row in rows:
        assert all(isinstance(v, (int, float, str, bool)) or v is None for v in row.values())
    strip = [{k: v for k, v in r.items() if k not in ("stat_solve_time_s", "stat_setup_time_s")}
             for r in rows]
    assert strip[0] == strip[1]
    assert rows[0]["margin_P"] > 0 and rows[0]["margin_lyapunov"] > 0


def test_unknown_option_is_a_spec_error_but_seed_is_common() -> None:
    from bpicert.shared.errors import SpecError

    with pytest.raises(SpecError, match="tolerance"):
        certify("quadratic-polytope", PAPER_TABLE2_LOOP, tolerance=1e-3)
    res = certify("quadratic-polytope", PAPER_TABLE2_LOOP, seed=3, beta_max=1.0)
    assert res.status is LmiStatus.CERTIFIED and res.beta_max_rad == pytest.approx(1.0)


def test_why_balancing_the_unscaled_loop_cannot_meet_a_fixed_margin() -> None:
    # entries ~1e-5: the best margin with P ⪯ I is ~1e-10 in original units, below ε, so
    # without balancing nothing certifies — not even β̄ = 0, a stable LTI loop
    res = certify("quadratic-polytope", PAPER_TABLE2_LOOP, balance=False)
    assert res.status is LmiStatus.NOT_CERTIFIED and math.isnan(res.beta_max_rad)
    assert certify("quadratic-polytope", PAPER_TABLE2_LOOP).status is LmiStatus.CERTIFIED


MY_NOTIONS = ["quadratic-grid", "quadratic-polytope", "quadratic-affine", "pdl-affine",
              "rate-polytope-paper", "rate-polytope"]
CONTRACT_LOOPS = [
    PAPER_TABLE2_LOOP,
    AzimuthLoop(build_rate=2e-2, kpa=0.3, kia=0.02, controller="pi"),
    AzimuthLoop(build_rate=4.6533e-3, kpa=0.13, kia=0.0),  # no integral action: never stable
]


@pytest.mark.parametrize("name", MY_NOTIONS)
def test_notion_contract(name: str) -> None:
    for loop in CONTRACT_LOOPS:
        res = certify(name, loop, beta_max=1.2)
        assert res.notion == name and res.loop == loop
        assert res.status in set(LmiStatus)
        assert res.stats.n_solves > 0 and res.stats.solver == "CLARABEL"
        if loop.kia == 0:  # A(p) singular: not Hurwitz, nothing may certify
            assert res.status is LmiStatus.NOT_CERTIFIED and math.isnan(res.beta_max_rad)
            continue
        assert res.status is LmiStatus.CERTIFIED
        assert 0.0 <= res.beta_max_rad <= 1.2
        assert res.p_bar == pytest.approx(loop.parameter_range(res.beta_max_rad)[1])
        assert res.matrices and all(np.all(np.isfinite(m)) for m in res.matrices.values())
        assert all(v > 0 for k, v in res.margins.items() if k != "convexity")
        row = res.to_row()
        assert row["notion"] == name and row["status"] == "certified"
