"""LMI certificates: the paper's Table 2 end to end, and per-solve cost against a naive
formulation that rebuilds the cvxpy problem at every bisection step (same run, same
balancing, same solver, same lattice bisection — only the compile-once design differs).

Targets (issue 3): the whole table in < 2 s on one core, quadratic notions ≤ 5 ms/solve.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

NOTIONS = ["quadratic-grid", "quadratic-polytope", "quadratic-affine", "pdl-affine",
           "rate-polytope-paper", "rate-polytope"]


def _naive_step(loop, p_lo: float, p_hi: float, pairs=None, xi: float | None = None,
                pdot: float = 0.0) -> tuple[bool, int]:
    """One feasibility test built from scratch (constants, no Parameters)."""
    import cvxpy as cp

    from bpicert.shared.lmi.numerics import DEFAULT_EPS, balance_for
    from bpicert.shared.lmi.rate import rate_vertex_matrix

    bal = balance_for(loop.a1, loop.a2, p_lo, p_hi)
    a = [bal.matrix(loop.A(p)) for p in (p_lo, p_hi)]
    eye = np.eye(2)
    t = cp.Variable()
    if pairs is None:  # quadratic-polytope
        P = cp.Variable((2, 2), symmetric=True)
        cons = [P >> t * eye, P << eye] + [-(ai.T @ P + P @ ai) >> t * eye for ai in a]
    else:  # Theorem 3 (eq. 59) at the given pairs
        L = bal.rate(rate_vertex_matrix(p_lo, p_hi, pdot))
        xb = xi  # ξ relative to the balancing time scale, i.e. ξ/s (as the compiled notion)
        Ps = [cp.Variable((2, 2), symmetric=True) for _ in range(2)]
        X = cp.Variable((2, 2))
        z = np.zeros((2, 2))
        cons = [c for P in Ps for c in (P >> t * eye, P << eye)]
        scale = np.diag([1.0, 1.0, xb, xb, 1.0 / xb, 1.0 / xb])
        for i, k in pairs:
            pl = L[0, k] * Ps[0] + L[1, k] * Ps[1]
            m = cp.bmat([[-(X + X.T), Ps[i] + X.T @ a[i], X.T],
                         [(Ps[i] + X.T @ a[i]).T, -xb * Ps[i] + pl, z],
                         [X, z, -Ps[i] / xb]])
            cons.append(-0.5 * (m + m.T) >> t * scale)
    prob = cp.Problem(cp.Maximize(t), cons)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob.solve(solver="CLARABEL")
    return prob.status == "optimal" and t.value is not None and t.value >= DEFAULT_EPS, 1


def _naive_notion(loop, kind: str, tol: float = 1e-4) -> tuple[float, int, float]:
    from bpicert.shared.lmi.bisect import Step, beta_cap, bisect_lattice
    from bpicert.shared.lmi.rate import ALL_PAIRS, PAPER_PAIRS, XI_RELATIVE
    from bpicert.shared.lmi.result import LmiStatus

    xi_grid = XI_RELATIVE

    n = 0
    start = time.perf_counter()

    def oracle(k: int) -> Step:
        nonlocal n
        p_lo, p_hi, pdot = loop.parameter_range(k * tol)
        if kind == "quadratic-polytope":
            ok, c = _naive_step(loop, p_lo, p_hi)
            n += c
        else:
            pairs = PAPER_PAIRS if kind == "rate-polytope-paper" else ALL_PAIRS
            ok = False
            for xi in xi_grid:
                ok, c = _naive_step(loop, p_lo, p_hi, pairs, xi, pdot)
                n += c
                if ok:
                    break
        return Step(LmiStatus.CERTIFIED if ok else LmiStatus.NOT_CERTIFIED)

    k, _ = bisect_lattice(oracle, beta_cap(None, tol))
    return (math.nan if k is None else round(k * tol, 12)), n, time.perf_counter() - start


def _timed(fn, *args, **kw):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    from bpicert.shared.lmi import PAPER_TABLE2_LOOP, certify

    loop = PAPER_TABLE2_LOOP
    t0, c0 = time.perf_counter(), time.process_time()
    cold = {name: certify(name, loop) for name in NOTIONS}  # imports cvxpy, compiles once
    t_cold, c_cold = time.perf_counter() - t0, time.process_time() - c0
    # best of 3 per notion, wall and CPU (the machine is shared: CPU time is the steadier one)
    best: dict[str, tuple[object, float, float]] = {}
    for _ in range(3):
        for name in NOTIONS:
            res, wall, cpu = _timed(certify, name, loop)
            if name not in best or cpu < best[name][2]:
                best[name] = (res, min(wall, best.get(name, (0, wall, 0))[1]), cpu)
    t_warm = sum(b[1] for b in best.values())
    c_warm = sum(b[2] for b in best.values())
    print(f"Table 2 (a = {loop.build_rate} rad/min, k_pa = {loop.kpa}, k_ia = {loop.kia}), "
          "bisection to 1e-4 rad, one process (one core):")
    print(f"  first run in a fresh process (import cvxpy + compile): {t_cold:.2f} s wall, "
          f"{c_cold:.2f} s CPU")
    print(f"  full table, problems compiled (best of 3 per notion):  {t_warm:.2f} s wall, "
          f"{c_warm:.2f} s CPU (target < 2 s)")
    print(f"  {'notion':<20} {'β̄ rad':>7} {'p̄':>9} {'solves':>6} {'wall s':>7} {'CPU s':>6} "
          f"{'CPU ms/solve':>12}")
    per_solve: dict[str, float] = {}
    for name, (res, wall, cpu) in best.items():
        n = max(res.stats.n_solves, 1)
        per_solve[name] = cpu / n
        print(f"  {name:<20} {res.beta_max_rad:7.4f} {res.p_bar:9.5g} {n:6d} {wall:7.3f} "
              f"{cpu:6.3f} {1e3 * cpu / n:12.2f}")
        assert cold[name].beta_max_rad == res.beta_max_rad
    print("\nper solve (CPU), compiled (Parameters, re-solve) vs naive (rebuild every step):")
    for name in ("quadratic-polytope", "rate-polytope-paper", "rate-polytope"):
        (beta, n, _), _, cpu = _timed(_naive_notion, loop, name)
        ours = per_solve[name]
        naive = cpu / max(n, 1)
        same = "same β̄" if beta == best[name][0].beta_max_rad else f"β̄ differs: {beta}"
        print(f"  {name:<20} compiled {1e3 * ours:6.2f} ms  naive {1e3 * naive:6.2f} ms  "
              f"naive/compiled {naive / ours:5.1f}x  ({n} naive solves, {same})")
    print("  (compiled per-solve times include the exact rational a-posteriori check; the "
          "naive ones do not)")
