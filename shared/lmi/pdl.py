"""Parameter-dependent Lyapunov function for the affine azimuth loop (MATLAB pdlstab).

V(x, p) = xᵀQ(p)⁻¹x with Q(p) = Q₀ + p·Q₁ (paper eqs. 50–53; Gahinet, Apkarian & Chilali,
IEEE TAC 1996). With A(p) = A_f0 + p·A_f1 the derivative condition

    G(p, ṗ) = A(p)Q(p) + Q(p)A(p)ᵀ − ṗ·Q₁ ≺ 0

is quadratic in p (leading term p²(A_f1Q₁ + Q₁A_f1ᵀ)) and affine in ṗ. With the
multi-convexity condition A_f1Q₁ + Q₁A_f1ᵀ ⪰ 0, G is convex along p, so G ≺ 0 at the four
(p, ṗ) vertices implies it on the whole box [p_min, p_max] × [−ṗ_max, ṗ_max]; Q(p) ≻ 0 is
affine in p, so its two vertices suffice. ṗ_max = max df/dβ · a.

Exactness detail: A_f1 = [[0, 0], [a₁, −a₂]] makes the (1,1) entry of A_f1Q₁ + Q₁A_f1ᵀ
identically zero, so that condition forces its (1,2) entry a₁q₁ − a₂q₂ to be *exactly* zero
— a float solution can only satisfy it approximately. The condition is imposed as that
equality and (2,2) ≥ 0, and before the exact check Q₁ is projected onto it in rational
arithmetic (q₂ := a₁q₁/a₂, and the (2,2) entry clipped to ≥ 0 by lowering q₃ when the solver
left it negative by rounding); the projected certificate is the one checked and stored.
"""

from __future__ import annotations

import time
from fractions import Fraction
from functools import cache
from typing import Any

import numpy as np

from bpicert.shared.lmi.bisect import Step, beta_cap, reject_unknown, run_notion
from bpicert.shared.lmi.numerics import (
    DEFAULT_EPS,
    balance_for,
    check_blocks,
    classify,
    num,
    solve_problem,
)
from bpicert.shared.lmi.result import AzimuthLoop, LmiResult

__all__ = ["pdl_affine"]

_P_WIDEN = 1e-12


class _PdlProblem:
    """max t: Q(pᵥ) ⪰ tI, Q(pᵥ) ⪯ I, −G(pᵥ, ṗ_k) ⪰ tI, multi-convexity; Parameters only."""

    def __init__(self) -> None:
        import cvxpy as cp

        start = time.perf_counter()
        self.A = [cp.Parameter((2, 2)) for _ in range(2)]  # A(pᵥ), balanced
        self.pA = [cp.Parameter((2, 2)) for _ in range(2)]  # pᵥ·A(pᵥ): keeps DPP
        self.p = [cp.Parameter() for _ in range(2)]
        self.pdot = cp.Parameter(nonneg=True)
        self.a1 = cp.Parameter()  # balanced A_f1 = [[0, 0], [a1, −a2]]
        self.a2 = cp.Parameter()
        self.Q0 = cp.Variable((2, 2), symmetric=True)
        self.Q1 = cp.Variable((2, 2), symmetric=True)
        self.t = cp.Variable()
        eye = np.eye(2)
        cons = []
        for v in range(2):
            q = self.Q0 + self.p[v] * self.Q1
            cons += [q >> self.t * eye, q << eye]
            aq = self.A[v] @ self.Q0 + self.pA[v] @ self.Q1  # A(p)Q(p)
            for sign in (-1.0, 1.0):
                g = aq + aq.T - sign * self.pdot * self.Q1
                cons.append(-g >> self.t * eye)
        q1 = self.Q1
        cons.append(self.a1 * q1[0, 0] - self.a2 * q1[0, 1] == 0)
        cons.append(self.a1 * q1[0, 1] - self.a2 * q1[1, 1] >= 0)
        self.problem = cp.Problem(cp.Maximize(self.t), cons)
        for v in range(2):
            self.A[v].value = np.array([[0.0, -1.0], [1.0, -1.0]])
            self.pA[v].value = self.A[v].value
            self.p[v].value = 1.0
        self.pdot.value, self.a1.value, self.a2.value = 0.0, 1.0, 1.0
        solve_problem(self.problem, self.t)
        self.setup_time_s = time.perf_counter() - start


@cache
def _problem() -> _PdlProblem:
    return _PdlProblem()


def _project_q1(q1: np.ndarray, a1: Fraction, a2: Fraction) -> np.ndarray:
    """Q₁ with a₁q₁ − a₂q₂ = 0 and a₁q₂ − a₂q₃ ≥ 0 exactly (object array of Fractions)."""
    out = q1.copy()
    if a2 != 0:
        out[0, 1] = out[1, 0] = a1 * out[0, 0] / a2
        if a1 * out[0, 1] - a2 * out[1, 1] < 0:
            out[1, 1] = a1 * out[0, 1] / a2
    else:  # a₂ = 0: the (1,2) entry is a₁q₁, so q₁ = 0; (2,2) = 2a₁q₂ ≥ 0
        out[0, 0] = Fraction(0)
        if a1 * out[0, 1] < 0:
            out[0, 1] = out[1, 0] = Fraction(0)
    return out


def pdl_affine(loop: AzimuthLoop, *, beta_max: float | None = None, tol: float = 1e-4,
               eps: float = DEFAULT_EPS, balance: Any = True, solver: str = "CLARABEL",
               **unknown: Any) -> LmiResult:
    """Largest β̄ with an affine Q(p) = Q₀ + pQ₁ certificate over p ∈ [p_min, p_max],
    |ṗ| ≤ ṗ_max (rate bound from the build rate: |β̇| ≤ a).

    Parameters
    ----------
    loop : the azimuth loop.
    beta_max, tol : search range and resolution (rad).
    eps : strictness margin in balanced coordinates (Q(p) ⪯ I normalisation).
    balance : see :func:`numerics.balance_for`.
    """
    reject_unknown("pdl-affine", unknown)
    start = time.perf_counter()
    loop.validate()
    prob = _problem()
    setup = time.perf_counter() - start

    def oracle(k: int) -> Step:
        p_lo, p_hi, pdot = loop.parameter_range(k * tol)
        p_pts = (p_lo * (1 - _P_WIDEN), p_hi * (1 + _P_WIDEN))
        pdot = pdot * (1 + _P_WIDEN)
        bal = balance_for(loop.a1, loop.a2, p_lo, p_hi, balance)
        af0 = bal.matrix(np.array([[0.0, -1.0], [0.0, 0.0]]))
        af1 = bal.matrix(np.array([[0.0, 0.0], [loop.a1, -loop.a2]]))
        for v, p in enumerate(p_pts):
            prob.A[v].value = af0 + p * af1
            prob.pA[v].value = p * (af0 + p * af1)
            prob.p[v].value = p
        prob.pdot.value = bal.rate(pdot)
        prob.a1.value, prob.a2.value = af1[1, 0], -af1[1, 1]
        out = solve_problem(prob.problem, prob.t, solver)
        passed = None
        margins: dict[str, float] = {}
        matrices: dict[str, np.ndarray] = {}
        if out.kind.startswith("solution") and out.t >= eps:
            q0_bal = 0.5 * (np.asarray(prob.Q0.value) + np.asarray(prob.Q0.value).T)
            q1_bal = 0.5 * (np.asarray(prob.Q1.value) + np.asarray(prob.Q1.value).T)
            a1f, a2f = num(loop.a1, True), num(loop.a2, True)
            af1_exact = bal.matrix(np.array([[Fraction(0), Fraction(0)], [a1f, -a2f]],
                                            dtype=object))
            q1_exact = _project_q1(num(q1_bal, True), af1_exact[1, 0], -af1_exact[1, 1])
            q1_proj = q1_exact.astype(float)

            def build(exact: bool) -> dict[str, np.ndarray]:
                a1, a2 = num(loop.a1, exact), num(loop.a2, exact)
                zero, one = num(0.0, exact), num(1.0, exact)
                f0 = bal.matrix(np.array([[zero, -one], [zero, zero]],
                                         dtype=object if exact else float))
                f1 = bal.matrix(np.array([[zero, zero], [a1, -a2]],
                                         dtype=object if exact else float))
                Q0 = num(q0_bal, exact)
                Q1 = q1_exact if exact else q1_proj
                pd = bal.rate(num(pdot, exact))
                blocks: dict[str, np.ndarray] = {"convexity": f1 @ Q1 + Q1 @ f1.T}
                for v, p_f in enumerate(p_pts):
                    p = num(p_f, exact)
                    A = f0 + p * f1
                    Q = Q0 + p * Q1
                    blocks[f"Q{v + 1}"] = Q
                    for name, sign in (("-", -1), ("+", 1)):
                        G = A @ Q + Q @ A.T - sign * pd * Q1
                        blocks[f"lmi_{v + 1}{name}"] = -G
                return blocks

            passed, margins = check_blocks(build, semidefinite=frozenset({"convexity"}))
            matrices = {"Q0": bal.gramian_to_original(q0_bal),
                        "Q1": bal.gramian_to_original(q1_proj)}
        status = classify(out, eps, passed)
        return Step(status=status, n_solves=1, iterations=out.iterations,
                    solve_time_s=out.solve_time_s, raw_status=out.raw_status,
                    margins=margins, matrices=matrices,
                    extra={"pdot_max": pdot, "margin_t": out.t, "balance_s": bal.s})

    return run_notion("pdl-affine", loop, oracle, beta_cap(beta_max, tol), tol, setup, start,
                      solver, extra={"eps": eps})
