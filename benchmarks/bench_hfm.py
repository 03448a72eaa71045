"""HFM cost per 400-min trajectory per core, against the straightforward fixed-step RK4.

Both run in this process on one core, on the same 64 envelope draws. The fast simulator runs
the full 400 min; the RK4 baseline (all states, 5 ms, numpy over the 64 samples) runs a
shorter horizon and is scaled linearly (its cost per step does not depend on the state).
The fast simulator's accuracy at the same settings is printed next to its cost: the largest
deviation from the same model at a 10× smaller step, over 400 min, on a few of the draws.
"""

from __future__ import annotations

import math
import time

import numpy as np

N_SAMPLES = 64
HORIZON = 400.0  # min
BASELINE_HORIZON = 1.0  # min, scaled to HORIZON
BASELINE_DT = 0.005 / 60.0  # min (5 ms)


def _draws(n: int):  # noqa: ANN202
    from bpicert.shared.simulation import DEG_PER_100FT, FT, Batch

    rng = np.random.default_rng(np.random.SeedSequence(20261213))
    scale = np.exp(rng.uniform(0.0, math.log(180.0 / math.pi), n))
    return Batch.from_scalars(
        n=n,
        rop=rng.uniform(50.0, 300.0, n) * FT / 60.0,
        drop=rng.uniform(0.0, 1.0, n) * DEG_PER_100FT,
        turn=rng.uniform(-0.5, 0.5, n) * DEG_PER_100FT,
        delay=rng.uniform(0.5, 6.0, n),
        inc0=rng.uniform(math.radians(30.0), math.radians(150.0), n),
        kpi=0.15 * scale,
        kii=0.01 * scale,
        kpa=0.13 * scale,
        kia=0.01 * scale,
    )


def _best(fn, repeat: int) -> float:  # noqa: ANN001
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    from bpicert.shared.hfm import default_step, simulate_hfm
    from bpicert.shared.hfm_reference import simulate_hfm_reference
    from bpicert.shared.simulation import SimOptions

    batch = _draws(N_SAMPLES)
    opts = SimOptions(horizon=HORIZON, dt_out=1.0)
    simulate_hfm(batch.take([0]), SimOptions(horizon=1.0))  # compile / load the numba cache

    fast = _best(lambda: simulate_hfm(batch, opts), repeat=2) / N_SAMPLES
    base_opts = SimOptions(horizon=BASELINE_HORIZON, dt_out=BASELINE_HORIZON)
    base = _best(lambda: simulate_hfm_reference(batch, base_opts, dt=BASELINE_DT), repeat=1)
    base = base / N_SAMPLES * (HORIZON / BASELINE_HORIZON)

    few = batch.take(np.arange(4))
    h = default_step(opts.actuator)
    a, b = simulate_hfm(few, opts), simulate_hfm(few, opts, step=h / 10)
    err = max(np.nanmax(np.abs(a.inc - b.inc)), np.nanmax(np.abs(a.azi - b.azi)))

    real_time = HORIZON * 60.0 / fast
    print(f"HFM fast          : {fast * 1e3:8.2f} ms per 400-min trajectory per core "
          f"({real_time:.2e} x real time; {N_SAMPLES} draws, step {h * 60:.3g} s)")  # fmt: skip
    print(f"  accuracy        : max |Δθ| vs 10x smaller step over 400 min = {err:.2e} rad "
          f"(contract 1e-5, 4 draws)")  # fmt: skip
    print(f"RK4 all states 5ms: {base * 1e3:8.0f} ms per 400-min trajectory per core "
          f"(measured over {BASELINE_HORIZON:g} min on the same {N_SAMPLES} draws, "
          f"scaled x{HORIZON / BASELINE_HORIZON:g})")  # fmt: skip
    print(f"ratio             : {base / fast:8.1f}x  (target >= 20x, and <= 50 ms per trajectory)")


if __name__ == "__main__":
    main()
