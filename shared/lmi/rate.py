"""Rate-bounded robust stability of the polytopic azimuth loop (paper §4.2.2, Thm 3).

With V = [p_min, p_max], D = [−ṗ_max, ṗ_max] (ṗ_max = max df/dβ · a, a = max |β̇|) the
columns of L = [V; 1ᵀ; 0]⁺ [D; 0; 1ᵀ] (eq. 58, Moore–Penrose) are the vertices of the set of
λ̇ (column k ↔ ṗ = d_k). Theorem 3's LMI at polytope vertex i and rate vertex k:

    [ −(X + Xᵀ)   Pᵢ + XᵀAᵢ                  Xᵀ     ]
    [     ⋆       −ξPᵢ + Σⱼ Pⱼ l_{jk}        0      ]  ≺ 0
    [     ⋆           ⋆                   −Pᵢ/ξ     ]

``rate-polytope-paper`` imposes it for k = i only, exactly as eq. 59 is printed: p_min is
paired only with ṗ_min and p_max only with ṗ_max. The LMI is affine in λ and, separately,
in λ̇, so a certificate for *every* trajectory with |ṗ| ≤ ṗ_max needs all (i, k) pairs —
``rate-polytope`` imposes the four. The paper's form checks the Lyapunov derivative at
p_min only for ṗ = −ṗ_max and at p_max only for ṗ = +ṗ_max — motions that cannot even occur
at those vertices — and never for p leaving p_min upwards or p_max downwards, which every
non-constant admissible trajectory does. At 1.5707 its certificate indeed lets V grow
there (tests/test_lmi_rate.py), so 1.5707 is not a stability certificate for |β̇| ≤ a.

ξ is found by a line search on an increasing grid, first feasible wins (paper's footnote 1).
Under the balancing t' = s·t the LMI keeps its form with A/s, L/s and ξ/s, so the default
grid is relative to s (the same search for every build rate) and ξ is reported in 1/min.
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
from bpicert.shared.lmi.result import AzimuthLoop, LmiResult, LmiStatus

__all__ = ["rate_polytope_paper", "rate_polytope", "rate_vertex_matrix", "XI_RELATIVE",
           "PAPER_PAIRS", "ALL_PAIRS"]

#: ξ line search, relative to the balancing time scale s (ξ = r·s, reported in 1/min),
#: increasing and log-spaced; the first feasible ξ is kept (paper's footnote 1). Small r
#: matter for the valid form: near its boundary it is feasible only for small ξ, where its
#: margin falls off a cliff instead of fading, which keeps β̄ insensitive to ε; large r
#: matter for fast loops, where the theorem needs its "sufficiently large ξ".
XI_RELATIVE: tuple[float, ...] = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0)
PAPER_PAIRS: tuple[tuple[int, int], ...] = ((0, 0), (1, 1))
ALL_PAIRS: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (0, 1), (1, 0))
_P_WIDEN = 1e-12


def rate_vertex_matrix(p_lo: float, p_hi: float, pdot_max: float) -> np.ndarray:
    """L of eq. 58 with V = [p_lo, p_hi], D = [−ṗ_max, ṗ_max]; shape (2, 2), 1/min.

    L[j, k] = l_{jk}: column k is λ̇ at the rate vertex d_k (Σ_j L[j, k] = 0 and
    Σ_j L[j, k]·v_j = d_k). For the paper's numbers l₁₁ = l₂₂ = −l₁₂ = −l₂₁ = 48.317.
    """
    V = np.array([[p_lo, p_hi], [1.0, 1.0], [0.0, 0.0]])
    D = np.array([[-pdot_max, pdot_max], [0.0, 0.0], [1.0, 1.0]])
    return np.linalg.pinv(V) @ D


def _block(A: Any, Pi: Any, Pl: Any, X: Any, xi: Any, zero: Any) -> Any:
    """The 6×6 matrix of eq. 59 (float or Fraction object arrays, or cvxpy expressions)."""
    top = [-(X + X.T), Pi + X.T @ A, X.T]
    mid = [(Pi + X.T @ A).T, -xi * Pi + Pl, zero]
    bot = [X, zero, -Pi / xi]
    return [top, mid, bot]


class _RateProblem:
    """max t: tI ⪯ Pᵢ ⪯ I, −M(i, k) ⪰ tI for the given (i, k) pairs; all data Parameters."""

    def __init__(self, pairs: tuple[tuple[int, int], ...]) -> None:
        import cvxpy as cp

        start = time.perf_counter()
        self.pairs = pairs
        self.A = [cp.Parameter((2, 2)) for _ in range(2)]
        self.L = cp.Parameter((2, 2))
        self.xi = cp.Parameter(pos=True)
        self.inv_xi = cp.Parameter(pos=True)  # 1/ξ as its own parameter keeps DPP
        # margin in the block scales of eq. 59: −M ⪰ t·diag(I, ξI, I/ξ), so that t measures
        # the same relative strictness whatever ξ the line search tries
        self.scale = cp.Parameter(6, nonneg=True)
        self.P = [cp.Variable((2, 2), symmetric=True) for _ in range(2)]
        self.X = cp.Variable((2, 2))
        self.t = cp.Variable()
        eye2, zero = np.eye(2), np.zeros((2, 2))
        cons = []
        for P in self.P:
            cons += [P >> self.t * eye2, P << eye2]
        for i, k in pairs:
            Pl = self.L[0, k] * self.P[0] + self.L[1, k] * self.P[1]
            Pi, X = self.P[i], self.X
            M = cp.bmat([[-(X + X.T), Pi + X.T @ self.A[i], X.T],
                         [(Pi + X.T @ self.A[i]).T, -self.xi * Pi + Pl, zero],
                         [X, zero, -self.inv_xi * Pi]])
            cons.append(-0.5 * (M + M.T) >> cp.multiply(self.t, cp.diag(self.scale)))
        self.problem = cp.Problem(cp.Maximize(self.t), cons)
        for A in self.A:
            A.value = np.array([[0.0, -1.0], [1.0, -1.0]])
        self.L.value = np.zeros((2, 2))
        self.xi.value, self.inv_xi.value = 1.0, 1.0
        self.scale.value = np.ones(6)
        solve_problem(self.problem, self.t)
        self.setup_time_s = time.perf_counter() - start


@cache
def _problem(pairs: tuple[tuple[int, int], ...]) -> _RateProblem:
    return _RateProblem(pairs)


def _run(notion: str, pairs: tuple[tuple[int, int], ...], loop: AzimuthLoop,
         beta_max: float | None, tol: float, eps: float, balance: Any,
         xi_grid: tuple[float, ...] | None, xi_rel: tuple[float, ...],
         solver: str) -> LmiResult:
    start = time.perf_counter()
    loop.validate()
    prob = _problem(pairs)
    setup = time.perf_counter() - start

    def oracle(k: int) -> Step:
        p_lo, p_hi, pdot = loop.parameter_range(k * tol)
        p_lo, p_hi = p_lo * (1 - _P_WIDEN), p_hi * (1 + _P_WIDEN)
        pdot = pdot * (1 + _P_WIDEN)
        L = rate_vertex_matrix(p_lo, p_hi, pdot)
        bal = balance_for(loop.a1, loop.a2, p_lo, p_hi, balance)
        a_bal = [bal.matrix(loop_matrix(loop.a1, loop.a2, p)) for p in (p_lo, p_hi)]
        for param, value in zip(prob.A, a_bal, strict=True):
            param.value = value
        prob.L.value = bal.rate(L)
        agg = Step(status=LmiStatus.NOT_CERTIFIED)
        # ξ has units 1/min and scales with the loop's time scale (t' = s·t maps ξ to ξ/s),
        # so the default grid is relative to s: the same line search for every build rate
        xis = tuple(xi_grid) if xi_grid is not None else tuple(r * bal.s for r in xi_rel)
        for xi in xis:
            xi_bal = bal.rate(xi)
            prob.xi.value, prob.inv_xi.value = xi_bal, 1.0 / xi_bal
            prob.scale.value = np.array([1.0, 1.0, xi_bal, xi_bal, 1.0 / xi_bal, 1.0 / xi_bal])
            out = solve_problem(prob.problem, prob.t, solver)
            agg.n_solves += 1
            agg.iterations += out.iterations
            agg.solve_time_s += out.solve_time_s
            agg.raw_status = out.raw_status
            passed = None
            margins: dict[str, float] = {}
            if out.kind.startswith("solution") and out.t >= eps:
                P_bal = [0.5 * (np.asarray(P.value) + np.asarray(P.value).T) for P in prob.P]
                X_bal = np.asarray(prob.X.value, dtype=float)

                def build(exact: bool, P_bal: Any = P_bal, X_bal: Any = X_bal,
                          xi: float = xi, L: Any = L) -> dict[str, np.ndarray]:
                    a1, a2 = num(loop.a1, exact), num(loop.a2, exact)
                    Ps = [num(P, exact) for P in P_bal]
                    X = num(X_bal, exact)
                    Lb = bal.rate(num(L, exact)) if not exact else _frac_rate(bal, L)
                    xib = bal.rate(num(xi, exact))
                    zero = num(np.zeros((2, 2)), exact)
                    A = [bal.matrix(loop_matrix(a1, a2, num(p, exact)))
                         for p in (p_lo, p_hi)]
                    blocks = {"P1": Ps[0], "P2": Ps[1]}
                    for i, kk in pairs:
                        Pl = Lb[0, kk] * Ps[0] + Lb[1, kk] * Ps[1]
                        rows = _block(A[i], Ps[i], Pl, X, xib, zero)
                        blocks[f"lmi_{i + 1}{kk + 1}"] = -np.block(rows)
                    return blocks

                passed, margins = check_blocks(build)
            status = classify(out, eps, passed)
            if status is LmiStatus.CERTIFIED:
                return Step(status=status, n_solves=agg.n_solves, iterations=agg.iterations,
                            solve_time_s=agg.solve_time_s, raw_status=out.raw_status,
                            margins=margins,
                            matrices={"P1": bal.lyapunov_to_original(P_bal[0]),
                                      "P2": bal.lyapunov_to_original(P_bal[1]),
                                      "X_balanced": X_bal, "L": L},
                            extra={"xi": xi, "pdot_max": pdot, "l11": float(L[0, 0]),
                                   "l12": float(L[0, 1]), "l21": float(L[1, 0]),
                                   "l22": float(L[1, 1]), "margin_t": out.t,
                                   "balance_s": bal.s})
            if status in (LmiStatus.SOLVER_ERROR, LmiStatus.INACCURATE):
                agg.extra[f"xi_{xi}"] = status.value
        # no ξ worked: not certified unless every ξ was trouble
        trouble = [v for key, v in agg.extra.items() if key.startswith("xi_")]
        if len(trouble) == len(xis):
            agg.status = (LmiStatus.SOLVER_ERROR if "solver-error" in trouble
                          else LmiStatus.INACCURATE)
        agg.extra = {"pdot_max": pdot}
        return agg

    return run_notion(notion, loop, oracle, beta_cap(beta_max, tol), tol, setup, start, solver,
                      extra={"eps": eps, "pairs": " ".join(f"{i + 1}{k + 1}" for i, k in pairs)})


def _frac_rate(bal: Any, L: np.ndarray) -> np.ndarray:
    """L/s exactly (object array of Fractions)."""
    out = num(L, True)
    for idx in np.ndindex(out.shape):
        out[idx] = bal.rate(out[idx])
    return out


def rate_polytope_paper(loop: AzimuthLoop, *, beta_max: float | None = None,
                        tol: float = 1e-4, eps: float = DEFAULT_EPS, balance: Any = True,
                        xi_grid: tuple[float, ...] | None = None,
                        xi_relative: tuple[float, ...] = XI_RELATIVE,
                        solver: str = "CLARABEL", **unknown: Any) -> LmiResult:
    """Theorem 3 exactly as printed (eq. 59, vertex i with rate column i only).

    Parameters
    ----------
    loop : the azimuth loop; ṗ_max = max df/dβ over [0, β̄] times a = max |β̇| (rad/min).
    beta_max, tol : search range and resolution (rad).
    eps : strictness margin in balanced coordinates.
    xi_grid : increasing ξ values in 1/min for the line search, used as given.
    xi_relative : when ``xi_grid`` is None (default), the line search tries ξ = r·s for r in
        this increasing tuple, s the balancing time scale (1/min) at each β̄. The first
        feasible ξ is kept and reported (1/min) as ``extra["xi"]``.
    """
    reject_unknown("rate-polytope-paper", unknown)
    return _run("rate-polytope-paper", PAPER_PAIRS, loop, beta_max, tol, eps, balance,
                xi_grid, tuple(xi_relative), solver)


def rate_polytope(loop: AzimuthLoop, *, beta_max: float | None = None, tol: float = 1e-4,
                  eps: float = DEFAULT_EPS, balance: Any = True,
                  xi_grid: tuple[float, ...] | None = None,
                  xi_relative: tuple[float, ...] = XI_RELATIVE, solver: str = "CLARABEL",
                  **unknown: Any) -> LmiResult:
    """Theorem 3 in its valid form: the LMI at every (λ-vertex i, λ̇-vertex k) pair.

    Same parameters as :func:`rate_polytope_paper`.
    """
    reject_unknown("rate-polytope", unknown)
    return _run("rate-polytope", ALL_PAIRS, loop, beta_max, tol, eps, balance,
                xi_grid, tuple(xi_relative), solver)
