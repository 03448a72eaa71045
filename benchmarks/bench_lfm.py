"""LFM throughput against the solve_ivp method-of-steps reference, measured in the same run.

Scenario: the paper's Table 3 (400 min horizon, 4.5 min delay, output every minute), BPI,
no saturation. The LFM kernel is serial (one core); NUMBA_NUM_THREADS=1 is set anyway so that
nothing else in the process spreads out. A second line does the same on random draws across
the envelope (ROP 20–400 ft/h, delay 1–15 min, gains ×1…×57), where steps differ per sample.
Two more lines run with ``saturate = true`` (what the nightly/quickstart jobs use): Table 3
(never reaches D = 1: the cost of the switching checks alone) and saturating draws (steps
0.1–0.3 rad of both signs, gains ×10…×57: located switches and sliding on D = 1), both
against the event-located reference. That reference caps its step at 0.25 min when saturated
(switch pairs inside one step would go unseen), which makes it ~5× slower than unsaturated:
read those ratios with that in mind (against the uncapped Table 3 reference time the
saturated LFM line is ~5× lower).

Fairness: the reference integrates N_REF samples, each timed separately; the LFM batch is
those same samples tiled to N_LFM, so both sides see the same mix. Both sides report the
best of their repeats (the machine is shared; the spread is printed). The accuracy contract is
checked on the very samples the reference integrated.
"""

from __future__ import annotations

import math
import os
import statistics
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

N_LFM = 2000
N_REF = 3  # reference samples; the LFM batch tiles them to N_LFM
REPEATS = 3


def _envelope(n: int, seed: int):
    import numpy as np

    from bpicert.shared.sim.contract import Batch
    from bpicert.shared.units import DEG, DEG_PER_100FT, FT

    rng = np.random.default_rng(seed)
    g = np.exp(rng.uniform(0.0, math.log(180 / math.pi), n))
    return Batch.from_scalars(
        n,
        rop=rng.uniform(20, 400, n) * FT / 60,
        # ≥ 1 min: a tiny delay makes the method-of-steps reference take one solve_ivp
        # call per delay, seconds per trajectory, which would flatter the ratio
        delay=rng.uniform(1, 15, n),
        inc0=rng.uniform(10, 170, n) * DEG,
        drop=rng.uniform(0, 2, n) * DEG_PER_100FT,
        turn=rng.uniform(-1, 1, n) * DEG_PER_100FT,
        kpi=0.15 * g,
        kii=0.01 * g,
        kpa=0.13 * g,
        kia=0.01 * g,
    )


def _saturating(n: int, seed: int):
    import numpy as np

    from bpicert.shared.sim.contract import Batch
    from bpicert.shared.units import DEG, DEG_PER_100FT, FT

    rng = np.random.default_rng(seed)
    g = np.exp(rng.uniform(math.log(10.0), math.log(180 / math.pi), n))
    return Batch.from_scalars(
        n,
        rop=rng.uniform(20, 400, n) * FT / 60,
        delay=rng.uniform(1, 15, n),
        inc0=rng.uniform(25, 155, n) * DEG,
        drop=rng.uniform(0, 2, n) * DEG_PER_100FT,
        turn=rng.uniform(-1, 1, n) * DEG_PER_100FT,
        step_inc=rng.choice([-1.0, 1.0], n) * rng.uniform(0.1, 0.3, n),
        step_azi=rng.choice([-1.0, 1.0], n) * rng.uniform(0.1, 0.3, n),
        kpi=0.15 * g,
        kii=0.01 * g,
        kpa=0.13 * g,
        kia=0.01 * g,
    )


def _measure(label: str, batch, options, *, same: bool) -> None:
    import numpy as np

    from bpicert.shared.sim.contract import SampleStatus
    from bpicert.shared.sim.lfm import simulate_lfm
    from bpicert.shared.sim.reference.lfm import reference_lfm

    idx = np.arange(N_REF)
    sub = batch.take(idx)
    tiled = batch.take(np.resize(idx, N_LFM))
    lfm_s = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        res = simulate_lfm(tiled, options)
        lfm_s.append(time.perf_counter() - t0)
    lfm_rate = tiled.n / min(lfm_s)
    ref_s = []
    for _ in range(REPEATS if same else 1):
        t0 = time.perf_counter()
        ref = reference_lfm(sub, options)
        ref_s.append((time.perf_counter() - t0) / N_REF)
    ref_per = min(ref_s)
    ok = res.status[idx] == SampleStatus.OK
    err = max(
        float(np.max(np.abs(res.inc[idx][ok] - ref.inc[ok]), initial=0.0)),
        float(np.max(np.abs(res.azi[idx][ok] - ref.azi[ok]), initial=0.0)),
    )
    spread = (max(lfm_s) - min(lfm_s)) / min(lfm_s)
    print(
        f"{label}: LFM {lfm_rate:,.0f} trajectories/s/core ({tiled.n} per batch, best of "
        f"{REPEATS}, spread {spread:.0%}, median {tiled.n / statistics.median(lfm_s):,.0f}/s); "
        f"reference {ref_per * 1e3:,.0f} ms/trajectory ({N_REF} samples, "
        f"{len(ref_s)} run(s), worst {max(ref_s) * 1e3:,.0f} ms); "
        f"ratio {lfm_rate * ref_per:,.0f}x (target >= 1000x); "
        f"max |LFM - reference| {err:.1e} rad on {int(ok.sum())} samples (contract 1e-6)"
    )
    if options.saturate:
        sliding = (ref.extras["regime"] == 2).mean(axis=1)
        print(
            f"    located switches per sample {res.extras['switches'][idx].astype(int).tolist()}, "
            f"time sliding on D = 1 {[round(float(x), 2) for x in sliding]}"
        )


def main() -> None:
    t0 = time.perf_counter()
    from bpicert.shared.sim.contract import Batch, SimOptions
    from bpicert.shared.sim.lfm import simulate_lfm

    simulate_lfm(Batch.from_scalars(1), SimOptions(saturate=False, horizon=1.0))
    print(
        f"first call (numba compile or cache load, plus imports): {time.perf_counter() - t0:.2f} s"
    )
    options = SimOptions(
        saturate=False
    )  # Table 3: BPI, N_c = 3, no saturation, equilibrium start, 400 min
    _measure(
        "paper Table 3 (tau_d = 4.5 min, 400 min)", Batch.from_scalars(N_REF), options, same=True
    )
    _measure("envelope draws (400 min)", _envelope(N_REF, seed=7), options, same=False)
    sat = SimOptions(saturate=True)
    _measure("paper Table 3, saturate=true", Batch.from_scalars(N_REF), sat, same=True)
    draws = _saturating(N_REF, seed=8)
    _measure("saturating draws, saturate=true (400 min)", draws, sat, same=False)


if __name__ == "__main__":
    main()
