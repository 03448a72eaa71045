"""Bisection: the one bracket-narrowing loop of the LMI layer, the lattice search for the
largest certified β̄, and the assembly of an :class:`LmiResult`.

:func:`bisect` is the loop every search here shares — the β̄ lattice below, the local CQLF
bound (:mod:`.delay_margin`), the largest certified delay (:mod:`.wirtinger`) and the
falsifier's secant on β̄ (:mod:`.falsify`). Each caller checks its own end points first and
says how to split and when to stop; the loop keeps the invariant that ``lo`` passes and
``hi`` fails.

β̄ is searched on the lattice β̄ = k·tol (k integer), so the answer is deterministic, is
itself a value that was certified, and is within ``tol`` of the true boundary when the
notion's feasibility is monotone in β̄ (it is for all notions here: a larger β̄ only adds
parameter values and rates). The upper end is β_cap = min(beta_max, π/2) rounded down to
the lattice (f(β) → ∞ at π/2), so "everything certified" reads 1.5707 at tol = 1e-4.

A step that is inaccurate or a solver error counts as *not certified* for the search (never
a pass) and is recorded; the final status is ``certified`` when some β̄ ≥ 0 was certified,
otherwise the worst trouble seen (solver-error, then inaccurate), otherwise not-certified.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from bpicert.shared.lmi.result import AzimuthLoop, LmiResult, LmiStatus, SolverStats

__all__ = ["Step", "bisect", "midpoint", "bisect_lattice", "beta_cap", "run_notion",
           "reject_unknown"]

X = TypeVar("X", int, float)

#: options every notion accepts so one call can be made for all of them (a deterministic
#: notion has no use for a seed and ignores it)
_COMMON_IGNORED = frozenset({"seed"})


def reject_unknown(notion: str, options: dict[str, Any]) -> None:
    """Raise a SpecError for options the notion does not know (a typo must not pass)."""
    from bpicert.shared.errors import SpecError

    unknown = sorted(set(options) - _COMMON_IGNORED)
    if unknown:
        raise SpecError(f"{notion} options", unknown,
                        "see the notion's docstring (common: beta_max, tol, eps, balance, solver)")


@dataclass(slots=True)
class Step:
    """One oracle call at one β̄ (possibly several solves, e.g. a ξ line search)."""

    status: LmiStatus
    n_solves: int = 0
    iterations: int = 0
    solve_time_s: float = 0.0
    raw_status: str = ""
    margins: dict[str, float] = field(default_factory=dict)
    matrices: dict[str, np.ndarray] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def beta_cap(beta_max: float | None, tol: float) -> int:
    """Largest lattice index k with k·tol ≤ min(beta_max, π/2) and k·tol < π/2."""
    top = 0.5 * math.pi if beta_max is None else min(float(beta_max), 0.5 * math.pi)
    k = math.floor(top / tol + 1e-9)
    if k * tol >= 0.5 * math.pi:
        k -= 1
    return max(k, 0)


def midpoint(lo: float, hi: float) -> float:
    """The plain bisection split (lo + hi) / 2."""
    return 0.5 * (lo + hi)


def bisect(ok: Callable[[X], bool], lo: X, hi: X, *, stop: Callable[[X, X], bool],
           split: Callable[[X, X], X] | None = None,
           hi_at: Callable[[X], X] | None = None) -> tuple[X, X]:
    """Narrow a bracket [lo, hi] with ``ok(lo)`` true and ``ok(hi)`` false.

    Parameters
    ----------
    ok : callable
        The test at one point; True moves ``lo`` there, False moves ``hi``. The caller has
        already established both ends (they are not re-tested).
    lo, hi : int or float
        The bracket.
    stop : callable
        ``stop(lo, hi)`` true ends the search (e.g. ``hi - lo <= tol``).
    split : callable, optional
        Where to test next, strictly inside the bracket; default :func:`midpoint`. A split
        may keep state of its own (the falsifier's secant reads the last growth rates).
    hi_at : callable, optional
        Where a failing test puts ``hi``: ``hi_at(x)``, for tests that establish failure
        below ``x`` itself (a destabilising trajectory that peaks below the β̄ searched);
        default ``x``.

    Returns
    -------
    (lo, hi)
        The final bracket; ``lo`` is the largest point that passed.

    >>> lo, hi = bisect(lambda x: x * x <= 2.0, 1.0, 2.0, stop=lambda lo, hi: hi - lo <= 1e-9)
    >>> round(lo, 8), hi - lo <= 1e-9  # √2 from below
    (1.41421356, True)
    """
    split_at = split if split is not None else midpoint
    while not stop(lo, hi):
        x = split_at(lo, hi)
        if ok(x):
            lo = x
        else:
            hi = x if hi_at is None else hi_at(x)
    return lo, hi


def _lattice_split(lo: int, hi: int) -> int:
    return (lo + hi) // 2


def _adjacent(lo: int, hi: int) -> bool:
    return hi - lo <= 1


def bisect_lattice(oracle: Callable[[int], Step], k_hi: int) -> tuple[int | None, list[Step]]:
    """Largest k ∈ [0, k_hi] with oracle(k) certified, assuming monotone feasibility.

    Tries k_hi first (the whole range), then 0, then bisects. Returns (k or None, steps in
    call order) — the certificate of the answer is the last certified step for that k.
    """
    steps: list[Step] = []

    def ok(k: int) -> bool:
        step = oracle(k)
        step.extra.setdefault("k", k)
        steps.append(step)
        return step.status is LmiStatus.CERTIFIED

    if ok(k_hi):
        return k_hi, steps
    if k_hi == 0 or not ok(0):
        return None, steps
    lo, _ = bisect(ok, 0, k_hi, split=_lattice_split, stop=_adjacent)
    return lo, steps


def run_notion(notion: str, loop: AzimuthLoop, oracle: Callable[[int], Step], k_hi: int,
               spacing: float, setup_time_s: float, start: float, solver: str,
               extra: dict[str, Any] | None = None) -> LmiResult:
    """Bisect and assemble the LmiResult (β̄ = k·spacing, p̄ = f(β̄))."""
    k, steps = bisect_lattice(oracle, k_hi)
    statuses = [s.status for s in steps]
    stats = SolverStats(
        solver=solver,
        n_solves=sum(s.n_solves for s in steps),
        solve_time_s=time.perf_counter() - start,
        setup_time_s=setup_time_s,
        iterations=sum(s.iterations for s in steps),
        raw_status=steps[-1].raw_status if steps else "",
    )
    out_extra: dict[str, Any] = dict(extra or {})
    out_extra["n_inaccurate_steps"] = statuses.count(LmiStatus.INACCURATE)
    out_extra["n_solver_error_steps"] = statuses.count(LmiStatus.SOLVER_ERROR)
    if k is None:
        if LmiStatus.SOLVER_ERROR in statuses:
            status = LmiStatus.SOLVER_ERROR
        elif LmiStatus.INACCURATE in statuses:
            status = LmiStatus.INACCURATE
        else:
            status = LmiStatus.NOT_CERTIFIED
        return LmiResult(notion=notion, loop=loop, status=status, stats=stats,
                         extra=out_extra, message="nothing certified, not even β̄ = 0")
    best = next(s for s in reversed(steps) if s.extra.get("k") == k
                and s.status is LmiStatus.CERTIFIED)
    for key, value in best.extra.items():
        if key != "k":
            out_extra[key] = value
    beta = round(k * spacing, 12)
    message = ""
    trouble = out_extra["n_inaccurate_steps"] + out_extra["n_solver_error_steps"]
    if trouble:
        message = (f"{trouble} bisection step(s) inaccurate or solver-error"
                   " (counted as not certified)")
    return LmiResult(notion=notion, loop=loop, status=LmiStatus.CERTIFIED, beta_max_rad=beta,
                     p_bar=loop.parameter_range(beta)[1], margins=best.margins, stats=stats,
                     matrices=best.matrices, extra=out_extra, message=message)
