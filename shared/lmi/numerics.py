"""Numerical protocol shared by every LMI notion (docs/lmi.md): balancing, the one mapping
from a cvxpy outcome to an :class:`LmiStatus`, and the a-posteriori certificate check.

Balancing
    The azimuth loop's entries are ~1e-5 (a₁ = k_ia·a ≈ 4.7e-5 /min²). Feasibility of every
    Lyapunov LMI used here is invariant under a time scaling t' = s·t and a diagonal state
    similarity x = T x', T = diag(1, d): A' = T⁻¹AT/s, P' = TᵀPT, ṗ' = ṗ/s. With
    s = d = √(a₁ p_ref) the balanced matrix is [[0, −1], [p/p_ref, −2ζ p/p_ref]], entries O(1).

Margins
    Strict inequalities are imposed through the largest margin t the solver can find with the
    normalisation P ⪯ I (in balanced coordinates): every ``≻ 0`` block is written ``⪰ t·I``
    and the step counts as feasible only when t ≥ ε (``eps``, default 1e-7). Maximising t keeps
    the problem always feasible, so "infeasible" never has to be inferred from a failed solve.

A-posteriori check
    float64 eigenvalues cannot be trusted for these nearly singular blocks, so each block is
    also checked *exactly*: the returned float matrices and the loop data are converted to
    :class:`fractions.Fraction` (exactly), every block is re-assembled in rational arithmetic
    and tested for definiteness by fraction-exact Gaussian elimination (a symmetric matrix
    is positive definite iff all pivots of its elimination without pivoting are positive).
    The float margins (smallest eigenvalue of each block, balanced coordinates) are stored.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from bpicert.shared.lmi.result import LmiStatus

__all__ = [
    "Balance",
    "balance_for",
    "to_fractions",
    "exact_positive_definite",
    "exact_positive_semidefinite",
    "SolveOutcome",
    "solve_problem",
    "classify",
    "check_blocks",
    "num",
    "loop_matrix",
    "DEFAULT_EPS",
]

#: default strictness margin in balanced coordinates (P ⪯ I normalisation).
DEFAULT_EPS = 1e-7


@dataclass(frozen=True, slots=True)
class Balance:
    """Time scale ``s`` (1/min) and state scale ``d``: x = diag(1, d)·x', t' = s·t."""

    s: float = 1.0
    d: float = 1.0

    def matrix(self, A: np.ndarray) -> np.ndarray:
        """T⁻¹ A T / s for a (2, 2) float or Fraction (object) array."""
        s, d = self._scalars(A)
        out = A.copy()
        out[0, 1] = A[0, 1] * d / s
        out[1, 0] = A[1, 0] / (d * s)
        out[0, 0] = A[0, 0] / s
        out[1, 1] = A[1, 1] / s
        return out

    def rate(self, value: Any) -> Any:
        """A rate (1/min, e.g. ṗ or ξ) in balanced time: value / s."""
        s = Fraction(self.s) if isinstance(value, Fraction) else self.s
        return value / s

    def lyapunov_to_original(self, P_bal: np.ndarray) -> np.ndarray:
        """P from P' = TᵀPT (for V = xᵀPx): P = T⁻ᵀ P' T⁻¹."""
        t_inv = np.array([1.0, 1.0 / self.d])
        return P_bal * np.outer(t_inv, t_inv)

    def gramian_to_original(self, Q_bal: np.ndarray) -> np.ndarray:
        """Q from Q' = T⁻¹QT⁻ᵀ (for V = xᵀQ⁻¹x): Q = T Q' Tᵀ."""
        t = np.array([1.0, self.d])
        return Q_bal * np.outer(t, t)

    def _scalars(self, A: np.ndarray) -> tuple[Any, Any]:
        if A.dtype == object:
            return Fraction(self.s), Fraction(self.d)
        return self.s, self.d


def balance_for(a1: float, a2: float, p_lo: float, p_hi: float, enabled: Any = True) -> Balance:
    """The balancing for vertices p ∈ [p_lo, p_hi] of A(p) = [[0, −1], [a₁p, −a₂p]].

    ``enabled`` True: s = d = √(a₁·p_ref), p_ref = √(p_lo·p_hi) (geometric centre, so both
    vertices are O(1) even when p̄ ≈ 3000); False: no balancing; a (s, d) pair: used as is
    (tests use it to show the verdict does not depend on the balancing).
    """
    if enabled is False:
        return Balance()
    if enabled is not True:
        s, d = enabled
        return Balance(float(s), float(d))
    p_ref = math.sqrt(max(p_lo, 1e-300) * max(p_hi, 1e-300))
    if a1 > 0:
        w = math.sqrt(a1 * p_ref)
        return Balance(w, w)
    # no integral action: A(p) is singular, nothing will certify; keep entries O(1) anyway
    w = a2 * p_ref if a2 > 0 else 1.0
    return Balance(w, 1.0)


def loop_matrix(a1: Any, a2: Any, p: Any) -> np.ndarray:
    """A(p) = [[0, −1], [a₁p, −a₂p]] for float or Fraction scalars (object array if exact)."""
    if isinstance(a1, Fraction):
        return np.array([[Fraction(0), Fraction(-1)], [a1 * p, -a2 * p]], dtype=object)
    return np.array([[0.0, -1.0], [a1 * p, -a2 * p]])


def to_fractions(M: Any) -> np.ndarray:
    """An exact rational copy (object array of Fraction) of a float array or scalar."""
    arr = np.asarray(M, dtype=float)
    out = np.empty(arr.shape, dtype=object)
    for idx, v in np.ndenumerate(arr):
        if not math.isfinite(v):
            raise ValueError("cannot check a non-finite certificate")
        out[idx] = Fraction(float(v))
    return out


def _pivots(M: np.ndarray) -> list[Fraction]:
    """Pivots of Gaussian elimination without pivoting on the symmetric part of M (exact)."""
    n = M.shape[0]
    a = [[(Fraction(M[i, j]) + Fraction(M[j, i])) / 2 for j in range(n)] for i in range(n)]
    pivots: list[Fraction] = []
    for k in range(n):
        piv = a[k][k]
        pivots.append(piv)
        if piv <= 0:
            return pivots
        for i in range(k + 1, n):
            f = a[i][k] / piv
            if f:
                row_k, row_i = a[k], a[i]
                for j in range(k + 1, n):
                    row_i[j] -= f * row_k[j]
    return pivots


def exact_positive_definite(M: np.ndarray) -> bool:
    """True iff the symmetric part of the rational matrix M is positive definite (exact)."""
    piv = _pivots(M)
    return len(piv) == M.shape[0] and all(p > 0 for p in piv)


def exact_positive_semidefinite(M: np.ndarray) -> bool:
    """Exact PSD test for small matrices: every principal minor ≥ 0 (2^n minors, n ≤ 6)."""
    from itertools import combinations

    n = M.shape[0]
    sym = [[(Fraction(M[i, j]) + Fraction(M[j, i])) / 2 for j in range(n)] for i in range(n)]
    for r in range(1, n + 1):
        for idx in combinations(range(n), r):
            if _det([[sym[i][j] for j in idx] for i in idx]) < 0:
                return False
    return True


def _det(a: list[list[Fraction]]) -> Fraction:
    a = [row[:] for row in a]
    n = len(a)
    det = Fraction(1)
    for k in range(n):
        piv_row = next((i for i in range(k, n) if a[i][k] != 0), None)
        if piv_row is None:
            return Fraction(0)
        if piv_row != k:
            a[k], a[piv_row] = a[piv_row], a[k]
            det = -det
        det *= a[k][k]
        for i in range(k + 1, n):
            f = a[i][k] / a[k][k]
            for j in range(k, n):
                a[i][j] -= f * a[k][j]
    return det


@dataclass(frozen=True, slots=True)
class SolveOutcome:
    """One cvxpy solve, reduced to what the notions need.

    kind : ``solution`` (optimal), ``solution-inaccurate`` (optimal_inaccurate),
    ``infeasible``, ``inaccurate`` (any other inaccurate / limit status) or ``error``.
    t : the optimal margin (NaN without a solution).
    """

    kind: str
    raw_status: str
    t: float
    solve_time_s: float
    iterations: int


def solve_problem(problem: Any, margin: Any, solver: str = "CLARABEL",
                  **solver_options: Any) -> SolveOutcome:
    """Solve a (compiled, parametrised) cvxpy problem; never raises for solver trouble."""
    import cvxpy as cp

    start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # cvxpy warns "Solution may be inaccurate"; that is the status we map below.
            warnings.simplefilter("ignore")
            problem.solve(solver=solver, **solver_options)
    except (cp.error.SolverError, ArithmeticError, ValueError) as exc:
        return SolveOutcome("error", f"{type(exc).__name__}: {exc}"[:200], math.nan,
                            time.perf_counter() - start, 0)
    elapsed = time.perf_counter() - start
    status = str(problem.status)
    stats = problem.solver_stats
    iters = int(stats.num_iters or 0) if stats is not None else 0
    t = float(margin.value) if margin.value is not None else math.nan
    if status == cp.OPTIMAL:
        kind = "solution"
    elif status == cp.OPTIMAL_INACCURATE:
        kind = "solution-inaccurate"
    elif status == cp.INFEASIBLE:
        kind = "infeasible"
    elif status in (cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE):
        kind = "error"  # a bounded max-margin problem cannot be unbounded: solver trouble
    else:
        kind = "inaccurate"
    if kind.startswith("solution") and not math.isfinite(t):
        kind = "inaccurate"
    return SolveOutcome(kind, status, t, elapsed, iters)


def classify(outcome: SolveOutcome, eps: float, check_passed: bool | None) -> LmiStatus:
    """THE mapping from a solve (and its a-posteriori check) to the status vocabulary.

    error → solver-error; infeasible → not-certified; a solution whose margin t < ε →
    not-certified (inaccurate when the solver itself flagged the solution as inaccurate);
    t ≥ ε → certified only if the exact a-posteriori check passed, else inaccurate.
    """
    if outcome.kind == "error":
        return LmiStatus.SOLVER_ERROR
    if outcome.kind == "infeasible":
        return LmiStatus.NOT_CERTIFIED
    if outcome.kind == "inaccurate":
        return LmiStatus.INACCURATE
    if outcome.t < eps:
        return LmiStatus.NOT_CERTIFIED if outcome.kind == "solution" else LmiStatus.INACCURATE
    return LmiStatus.CERTIFIED if check_passed else LmiStatus.INACCURATE


def num(x: Any, exact: bool) -> Any:
    """x as float64 (array or float) or, when ``exact``, as exact Fraction(s)."""
    if exact:
        if np.ndim(x) == 0:
            return Fraction(float(x))
        return to_fractions(x)
    if np.ndim(x) == 0:
        return float(x)
    return np.asarray(x, dtype=float)


BlockBuilder = Callable[[bool], Mapping[str, np.ndarray]]


def check_blocks(build: BlockBuilder,
                 semidefinite: frozenset[str] = frozenset()) -> tuple[bool, dict[str, float]]:
    """Re-assemble every block from the returned matrices and check it.

    ``build(exact)`` must return name → block (each required ≻ 0, or ⪰ 0 for names in
    ``semidefinite``), converting every input number with :func:`num`, so the same code
    builds the float64 blocks (for the margins) and the exact rational ones (the verdict).
    Returns (all exact checks passed, name → smallest float eigenvalue of the block).
    """
    margins: dict[str, float] = {}
    for name, block in build(False).items():
        sym = 0.5 * (block + block.T)
        margins[name] = float(np.linalg.eigvalsh(sym)[0])
    for name, block in build(True).items():
        passed = (exact_positive_semidefinite(block) if name in semidefinite
                  else exact_positive_definite(block))
        if not passed:
            return False, margins
    return True, margins
