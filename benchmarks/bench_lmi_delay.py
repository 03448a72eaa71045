"""Delay notions and falsification: what they cost and what the design choices buy.

Each figure is a ratio against a baseline measured in the same run:

- delay-wirtinger's compile-once bisection (h as a cvxpy Parameter) against rebuilding the
  cvxpy problem at every bisection step (same LMI, same solver);
- falsify-rate's Magnus ramp grid against ``solve_ivp`` (DOP853, rtol 1e-12) for the monodromy
  of one candidate trajectory, and the closed-form 2×2 ``expm2`` against ``scipy.linalg.expm``;
- the wall time of each delay notion and of falsify-rate against quadratic-polytope.
"""

from __future__ import annotations

import time

import numpy as np


def _best_of(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _bisection_cost() -> None:
    from bpicert.shared.lmi import wirtinger as w

    a = np.array([[-2.0, 0.0], [0.0, -0.9]])
    ad = np.array([[-1.0, 0.0], [-1.0, -1.0]])
    hs = np.linspace(1.0, 6.0, 12)

    def compiled() -> None:
        prob = w._Problem("wirtinger", [a], [ad], False, 0.0, "CLARABEL")
        for h in hs:
            prob.solve(float(h))

    def rebuilt() -> None:
        for h in hs:
            w._Problem("wirtinger", [a], [ad], False, 0.0, "CLARABEL").solve(float(h))

    t_c, t_r = _best_of(compiled), _best_of(rebuilt)
    print(
        f"wirtinger bisection, {len(hs)} solves: compile-once {1e3 * t_c / len(hs):.1f} ms/solve, "
        f"rebuild {1e3 * t_r / len(hs):.1f} ms/solve, speed-up ×{t_r / t_c:.2f}"
    )


def _monodromy_cost() -> None:
    from scipy.linalg import expm

    from bpicert.shared.lmi.periodic import RampGrid, Trajectory, expm2, monodromy
    from bpicert.shared.lmi.result import AzimuthLoop

    loop = AzimuthLoop(build_rate=4.6533e-3)
    grid = RampGrid(loop, 1.5)
    r = grid.sqrt_a1
    n = 2000
    rng = np.random.default_rng(0)
    lo, hi = np.sort(rng.uniform(0.0, 1.5, size=(2, n)), axis=0)
    d_lo, d_hi = rng.uniform(0.0, 200.0, size=(2, n))
    t_grid = _best_of(lambda: grid.monodromy(lo, hi, d_lo * r, d_hi * r)) / n
    k = 5
    t_ivp = (
        _best_of(
            lambda: [
                monodromy(loop, Trajectory(lo[i], hi[i], d_lo[i], d_hi[i], loop.build_rate))
                for i in range(k)
            ],
            repeat=1,
        )
        / k
    )
    print(
        f"monodromy per candidate: grid (batched) {1e6 * t_grid:.1f} µs, solve_ivp DOP853 "
        f"{1e3 * t_ivp:.1f} ms, speed-up ×{t_ivp / t_grid:.0f}"
    )
    m = rng.normal(size=(n, 2, 2))
    t2 = _best_of(lambda: expm2(m)) / n
    ts = _best_of(lambda: [expm(x) for x in m[:200]]) / 200
    print(f"2×2 expm: closed form {1e6 * t2:.2f} µs, scipy {1e6 * ts:.1f} µs, ×{ts / t2:.0f}")


def _notion_cost() -> None:
    from bpicert.shared.lmi import AzimuthLoop, certify

    loop = AzimuthLoop(build_rate=4.6533e-3)
    base = _best_of(lambda: certify("quadratic-polytope", loop))
    print(f"quadratic-polytope (baseline): {base:.3f} s")
    for name, kw in (
        ("delay-margin", {}),
        ("delay-jensen", {}),
        ("delay-wirtinger", {}),
        ("delay-wirtinger", {"beta_max": 1.5707}),
        ("delay-wirtinger", {"beta_max": 1.1, "variation": "rate"}),
    ):
        t = _best_of(lambda name=name, kw=kw: certify(name, loop, **kw), repeat=1)
        print(f"{name} {kw or ''}: {t:.3f} s (×{t / base:.1f} quadratic-polytope)")
    t0 = time.perf_counter()
    res = certify("falsify-rate", loop)
    t = time.perf_counter() - t0
    print(
        f"falsify-rate: {t:.1f} s (×{t / base:.0f} quadratic-polytope), "
        f"{res.extra['n_searches']} searches, β_unstable = {res.extra['beta_unstable_rad']:.4f}"
    )


def main() -> None:
    _bisection_cost()
    _monodromy_cost()
    _notion_cost()


if __name__ == "__main__":
    main()
