"""Quadratic stability of the azimuth loop: one P for every frozen A(p) (paper §4.1).

``quadratic-polytope`` (Thm 2): AᵢᵀP + PAᵢ ≺ 0 at A(p_min), A(p_max).
``quadratic-affine`` (MATLAB quadstab): the same question written in the affine form
A(p) = A_f0 + p·A_f1, F(p) = F₀ + p·F₁ ≺ 0 on [p_min, p_max]; F is affine in p, so the two
end points are necessary and sufficient, and so is the a-posteriori check there.
``quadratic-grid`` (Thm 1): AᵀP + PA ≺ 0 at the grid β_k = k·h ≤ β̄, h = 0.01 rad. β̄ is
searched on the grid itself (β̄ = k·h): between two grid points the grid LMIs do not change,
so a grid certificate says nothing more about β̄ ∈ (k·h, (k+1)·h). That is why it reads
1.14 where the polytope reads 1.1464: the grid quantises β̄ to h.

All problems are 2×2 LMIs compiled once per process with cvxpy Parameters holding the
*balanced* vertex matrices (see :mod:`numerics`) and re-solved along the bisection.
"""

from __future__ import annotations

import time
from functools import cache
from typing import Any

import numpy as np

from bpicert.shared.lmi.bisect import Step, beta_cap, reject_unknown, run_notion
from bpicert.shared.lmi.numerics import (
    DEFAULT_EPS,
    balance_for,
    check_blocks,
    classify,
    loop_matrix,
    num,
    solve_problem,
)
from bpicert.shared.lmi.result import AzimuthLoop, LmiResult

__all__ = ["quadratic_polytope", "quadratic_affine", "quadratic_grid", "polytope_step",
           "GRID_STEP"]

GRID_STEP = 0.01  # rad, the paper's grid for Theorem 1
_P_WIDEN = 1e-12  # relative widening of [p_min, p_max]: covers the rounding of f(β̄)


class _CommonP:
    """max t s.t. tI ⪯ P ⪯ I, −(AⱼᵀP + PAⱼ) ⪰ tI for m parameter matrices Aⱼ."""

    def __init__(self, m: int) -> None:
        import cvxpy as cp

        start = time.perf_counter()
        self.A = [cp.Parameter((2, 2)) for _ in range(m)]
        self.P = cp.Variable((2, 2), symmetric=True)
        self.t = cp.Variable()
        eye = np.eye(2)
        cons = [self.P >> self.t * eye, self.P << eye]
        for A in self.A:
            cons.append(-(A.T @ self.P + self.P @ A) >> self.t * eye)
        self.problem = cp.Problem(cp.Maximize(self.t), cons)
        for A in self.A:
            A.value = np.array([[0.0, -1.0], [1.0, -1.0]])
        solve_problem(self.problem, self.t)
        self.setup_time_s = time.perf_counter() - start


class _AffineP:
    """The affine form: F(p) = (A₀ᵀP + PA₀) + p(A₁ᵀP + PA₁) at p ∈ {p_lo, p_hi}.

    DPP forbids parameter·parameter·variable, so p enters through the parameters
    pA₁ (one per end point) rather than as a separate scalar.
    """

    def __init__(self) -> None:
        import cvxpy as cp

        start = time.perf_counter()
        self.A0 = cp.Parameter((2, 2))
        self.pA1 = [cp.Parameter((2, 2)) for _ in range(2)]
        self.P = cp.Variable((2, 2), symmetric=True)
        self.t = cp.Variable()
        eye = np.eye(2)
        f0 = self.A0.T @ self.P + self.P @ self.A0
        cons = [self.P >> self.t * eye, self.P << eye]
        for pa1 in self.pA1:
            cons.append(-(f0 + pa1.T @ self.P + self.P @ pa1) >> self.t * eye)
        self.problem = cp.Problem(cp.Maximize(self.t), cons)
        self.A0.value = np.array([[0.0, -1.0], [0.0, 0.0]])
        for pa1 in self.pA1:
            pa1.value = np.array([[0.0, 0.0], [1.0, -1.0]])
        solve_problem(self.problem, self.t)
        self.setup_time_s = time.perf_counter() - start


@cache
def _common_p(m: int) -> _CommonP:
    return _CommonP(m)


@cache
def _affine_p() -> _AffineP:
    return _AffineP()


def _vertex_step(loop: AzimuthLoop, p_points: list[float], prob: Any, set_params: Any,
                 eps: float, balance: Any, solver: str) -> Step:
    """Solve one common-P problem at the given p values and check it a posteriori."""
    bal = balance_for(loop.a1, loop.a2, min(p_points), max(p_points), balance)
    set_params(bal)
    out = solve_problem(prob.problem, prob.t, solver)
    passed = None
    margins: dict[str, float] = {}
    matrices: dict[str, np.ndarray] = {}
    if out.kind.startswith("solution") and out.t >= eps:
        P_bal = np.array(prob.P.value, dtype=float)
        P_bal = 0.5 * (P_bal + P_bal.T)

        def build(exact: bool) -> dict[str, np.ndarray]:
            a1, a2, P = num(loop.a1, exact), num(loop.a2, exact), num(P_bal, exact)
            blocks = {"P": P}
            worst: dict[str, np.ndarray] = {}
            for p in p_points:
                A = bal.matrix(loop_matrix(a1, a2, num(p, exact)))
                worst[f"{p!r}"] = -(A.T @ P + P @ A)
            blocks.update(worst)
            return blocks

        passed, raw = check_blocks(build)
        margins = {"P": raw.pop("P"), "lyapunov": min(raw.values())}
        matrices = {"P": bal.lyapunov_to_original(P_bal)}
    status = classify(out, eps, passed)
    return Step(status=status, n_solves=1, iterations=out.iterations,
                solve_time_s=out.solve_time_s, raw_status=out.raw_status, margins=margins,
                matrices=matrices, extra={"margin_t": out.t, "balance_s": bal.s})


def polytope_step(loop: AzimuthLoop, p_lo: float, p_hi: float, *, eps: float = DEFAULT_EPS,
                  balance: Any = True, solver: str = "CLARABEL") -> Step:
    """One common-P test at the vertices A(p_lo), A(p_hi) (no bisection), checked exactly."""
    loop.validate()
    prob = _common_p(2)
    p_pts = [p_lo, p_hi]

    def set_params(bal: Any) -> None:
        for param, p in zip(prob.A, p_pts, strict=True):
            param.value = bal.matrix(loop_matrix(loop.a1, loop.a2, p))

    return _vertex_step(loop, p_pts, prob, set_params, eps, balance, solver)


def _widened(loop: AzimuthLoop, beta_bar: float) -> tuple[float, float]:
    p_lo, p_hi, _ = loop.parameter_range(beta_bar)
    return p_lo * (1 - _P_WIDEN), p_hi * (1 + _P_WIDEN)


def quadratic_polytope(loop: AzimuthLoop, *, beta_max: float | None = None, tol: float = 1e-4,
                       eps: float = DEFAULT_EPS, balance: Any = True,
                       solver: str = "CLARABEL", **unknown: Any) -> LmiResult:
    """Largest β̄ with one P ≻ 0, AᵢᵀP + PAᵢ ≺ 0 at A(p_min), A(p_max) (paper Thm 2).

    Parameters
    ----------
    loop : the azimuth loop (build rate a in rad/min, gains, controller, N_c).
    beta_max : upper end of the search in rad (default π/2, exclusive).
    tol : bisection resolution in rad.
    eps : strictness margin t ≥ ε in balanced coordinates (with P ⪯ I).
    balance : True (default balancing), False, or an (s, d) pair; see :mod:`numerics`.
    """
    reject_unknown("quadratic-polytope", unknown)
    start = time.perf_counter()
    loop.validate()
    prob = _common_p(2)
    setup = time.perf_counter() - start  # compile time, ~0 once cached in this process

    def oracle(k: int) -> Step:
        p_pts = list(_widened(loop, k * tol))

        def set_params(bal: Any) -> None:
            for param, p in zip(prob.A, p_pts, strict=True):
                param.value = bal.matrix(loop_matrix(loop.a1, loop.a2, p))

        return _vertex_step(loop, p_pts, prob, set_params, eps, balance, solver)

    return run_notion("quadratic-polytope", loop, oracle, beta_cap(beta_max, tol), tol, setup,
                      start, solver, extra={"eps": eps})


def quadratic_affine(loop: AzimuthLoop, *, beta_max: float | None = None, tol: float = 1e-4,
                     eps: float = DEFAULT_EPS, balance: Any = True,
                     solver: str = "CLARABEL", **unknown: Any) -> LmiResult:
    """Largest β̄ with one P for A_f0 + p·A_f1 on [p_min, p_max] (quadstab's question).

    Same parameters as :func:`quadratic_polytope`; the LMI is assembled from the affine
    decomposition A_f0 = [[0, −1], [0, 0]], A_f1 = [[0, 0], [a₁, −a₂]] (paper eq. 34).
    """
    reject_unknown("quadratic-affine", unknown)
    start = time.perf_counter()
    loop.validate()
    prob = _affine_p()
    setup = time.perf_counter() - start

    def oracle(k: int) -> Step:
        p_pts = list(_widened(loop, k * tol))

        def set_params(bal: Any) -> None:
            a0 = bal.matrix(np.array([[0.0, -1.0], [0.0, 0.0]]))
            a1m = bal.matrix(np.array([[0.0, 0.0], [loop.a1, -loop.a2]]))
            prob.A0.value = a0
            for param, p in zip(prob.pA1, p_pts, strict=True):
                param.value = p * a1m

        return _vertex_step(loop, p_pts, prob, set_params, eps, balance, solver)

    return run_notion("quadratic-affine", loop, oracle, beta_cap(beta_max, tol), tol, setup,
                      start, solver, extra={"eps": eps})


def quadratic_grid(loop: AzimuthLoop, *, beta_max: float | None = None, tol: float = 1e-4,
                   eps: float = DEFAULT_EPS, balance: Any = True, grid_step: float = GRID_STEP,
                   solver: str = "CLARABEL", **unknown: Any) -> LmiResult:
    """Largest grid value β̄ = k·h with one P for A(f(β_j)), β_j = j·h, j ≤ k (paper Thm 1).

    ``tol`` is accepted for a uniform interface but the resolution is the grid step h
    (``grid_step``, rad): see the module docstring. AᵀP + PA is affine in p, so one P
    satisfies the LMI at every grid point iff it satisfies it at the smallest and largest
    grid value of p (any other grid value is a convex combination of the two, and the
    negative-definite cone is convex). The problem solved and checked exactly is therefore
    the 2-vertex one at those two grid values — the same set of certificates P as the
    k + 1 grid LMIs, at the cost of two.
    """
    reject_unknown("quadratic-grid", unknown)
    start = time.perf_counter()
    loop.validate()
    prob = _common_p(2)
    setup = time.perf_counter() - start
    k_cap = beta_cap(beta_max, grid_step)

    def oracle(k: int) -> Step:
        p_grid = [loop.p_of_beta(j * grid_step) for j in range(k + 1)]
        p_pts = [min(p_grid), max(p_grid)]

        def set_params(bal: Any) -> None:
            for param, p in zip(prob.A, p_pts, strict=True):
                param.value = bal.matrix(loop_matrix(loop.a1, loop.a2, p))

        step = _vertex_step(loop, p_pts, prob, set_params, eps, balance, solver)
        step.extra["n_grid_points"] = k + 1
        return step

    return run_notion("quadratic-grid", loop, oracle, k_cap, grid_step, setup, start, solver,
                      extra={"eps": eps, "grid_step": grid_step})
