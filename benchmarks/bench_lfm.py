"""LFM throughput against the solve_ivp method-of-steps reference, measured in the same run.

Scenario: the paper's Table 3 (400 min horizon, 4.5 min delay, output every minute), BPI,
no saturation. The LFM kernel is serial (one core); NUMBA_NUM_THREADS=1 is set anyway so that
nothing else in the process spreads out. A second line does the same on random draws across
the envelope (ROP 20–400 ft/h, delay 1–15 min, gains ×1…×57), where steps differ per sample.
Two more lines run with ``saturate = true`` (what the shipped jobs use): Table 3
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

Saturated against plain (``_sat_vs_plain``): the same batch with ``saturate`` true and false,
the two runs interleaved REPEATS_AB times (so a load change hits both), best and median of
each and their ratio. Where nothing switches the target is a ratio of ~1: saturation costs
nothing until it engages.

Per unit, as a worker runs it (``_per_unit``): ``compute_unit`` of a sim unit of the grid of
``jobs/quickstart.toml``, unrefined (what ``make run`` runs; ``saturate = true``, 64 samples
per unit) —
sampling, the simulation, the metrics, the criteria and the Arrow table, in one process on
one core — against the reference on samples of that very unit. The unit is taken from the
cell with the longest delays, where the method of steps needs the fewest segments (the
cheapest reference, so the least flattering ratio). Two reference figures: as a saturated
job needs it (events located, step ≤ 0.25 min), and without the step cap — a lower bound,
valid here because these samples never reach D = 1 (printed), so there is nothing to miss.
A one-sample unit of the same cell shows the fixed cost per unit.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

N_LFM = 2000
N_REF = 3  # reference samples; the LFM batch tiles them to N_LFM
REPEATS = 3
REPEATS_AB = 21  # interleaved pairs (saturated/plain; per-unit runs)
N_REF_UNIT = 2  # reference samples of the per-unit line
UNIT_JOB = Path(__file__).resolve().parent.parent / "jobs" / "quickstart.toml"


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


def _best_median(times: list[float], n: int) -> str:
    return f"{n / min(times):,.0f}/s (median {n / statistics.median(times):,.0f}/s)"


def _sat_vs_plain(label: str, batch) -> None:
    """The same batch with and without saturation, interleaved."""
    import numpy as np

    from bpicert.shared.sim.contract import SimOptions
    from bpicert.shared.sim.lfm import simulate_lfm

    plain, sat = SimOptions(saturate=False), SimOptions(saturate=True)
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(REPEATS_AB):
        for options in (plain, sat):
            t0 = time.perf_counter()
            res = simulate_lfm(batch, options)
            times[options.saturate].append(time.perf_counter() - t0)
    switched = int(np.count_nonzero(res.extras["switches"]))
    tp, ts = times[False], times[True]
    print(
        f"{label}: plain {_best_median(tp, batch.n)}, saturated {_best_median(ts, batch.n)}; "
        f"saturated/plain {min(tp) / min(ts):.2f} "
        f"(medians {statistics.median(tp) / statistics.median(ts):.2f}, "
        f"{REPEATS_AB} interleaved pairs, {batch.n} per batch); "
        f"{switched} of {batch.n} samples switch regime"
    )


def _per_unit() -> None:
    """compute_unit of a saturated job's sim unit against the reference on its samples."""
    import numpy as np

    from bpicert.shared.mc.pipeline import compute_unit
    from bpicert.shared.mc.sampling import cell_samples, to_batch
    from bpicert.shared.mc.spec import NO_REFINE, load_spec
    from bpicert.shared.mc.work import cells_of, plan_units, sim_options
    from bpicert.shared.sim.lfm import simulate_lfm
    from bpicert.shared.sim.reference.lfm import reference_lfm

    # its grid, unrefined: a plan fixed up front, units of the job's chunk
    spec = dataclasses.replace(load_spec(UNIT_JOB), refine=NO_REFINE)
    assert spec.saturate and "lfm" in spec.fidelity
    cell = max(cells_of(spec), key=lambda c: (c.box("delay") or (0.0, 0.0))[0])
    unit = next(u for u in plan_units(spec) if u.kind == "sim" and u.cell == cell.index)
    one = dataclasses.replace(spec, certify=dataclasses.replace(spec.certify, chunk=1))
    unit1 = next(u for u in plan_units(one) if u.kind == "sim" and u.cell == cell.index)
    compute_unit(spec, unit.unit_id)
    compute_unit(one, unit1.unit_id)
    batch = to_batch(cell_samples(spec, cell, unit.start, unit.stop))
    options = sim_options(spec, unit.controller)
    times: dict[str, list[float]] = {"unit": [], "one": [], "sim": []}
    for _ in range(REPEATS_AB):
        for key, run in (
            ("unit", lambda: compute_unit(spec, unit.unit_id)),
            ("one", lambda: compute_unit(one, unit1.unit_id)),
            ("sim", lambda: simulate_lfm(batch, options)),
        ):
            t0 = time.perf_counter()
            run()
            times[key].append(time.perf_counter() - t0)
    lfm = simulate_lfm(batch, options)
    sub = batch.take(np.arange(N_REF_UNIT))
    ref_s: dict[str, float] = {}
    err = 0.0
    for key, max_step in (("job", None), ("uncapped", math.inf)):
        t0 = time.perf_counter()
        ref = reference_lfm(sub, options, max_step=max_step)
        ref_s[key] = (time.perf_counter() - t0) / N_REF_UNIT
        err = max(
            err,
            float(np.max(np.abs(ref.inc - lfm.inc[:N_REF_UNIT]))),
            float(np.max(np.abs(ref.azi - lfm.azi[:N_REF_UNIT]))),
        )
    rate = unit.n_samples / min(times["unit"])
    rate_med = unit.n_samples / statistics.median(times["unit"])
    lo, hi = cell.box("delay") or (0.0, 0.0)
    print(
        f"unit {unit.unit_id} of {UNIT_JOB.name} (saturate = true, {unit.n_samples} samples, "
        f"delay {lo:g}-{hi:g} min, {spec.horizon:g} min): compute_unit "
        f"{rate:,.0f} trajectories/s/core (median {rate_med:,.0f}/s, best of {REPEATS_AB}); "
        f"the simulation alone {min(times['sim']) / min(times['unit']):.0%} of it "
        f"(medians {statistics.median(times['sim']) / statistics.median(times['unit']):.0%})"
    )
    print(
        f"    reference on {N_REF_UNIT} of its samples: {ref_s['job'] * 1e3:,.0f} ms/trajectory "
        f"as the saturated job needs it (step <= 0.25 min) -> ratio {rate * ref_s['job']:,.0f}x "
        f"(median {rate_med * ref_s['job']:,.0f}x); {ref_s['uncapped'] * 1e3:,.0f} ms without "
        f"the step cap -> ratio {rate * ref_s['uncapped']:,.0f}x "
        f"(median {rate_med * ref_s['uncapped']:,.0f}x) (target >= 1000x)"
    )
    print(
        f"    max D on the unit {np.nanmax(lfm.duty):.2f} (nothing to locate), "
        f"max |LFM - reference| {err:.1e} rad (contract 1e-6); one-sample unit "
        f"{unit1.unit_id}: {min(times['one']) * 1e3:.2f} ms "
        f"(median {statistics.median(times['one']) * 1e3:.2f} ms)"
    )


def main() -> None:
    t0 = time.perf_counter()
    from bpicert.shared.sim.contract import Batch, SimOptions
    from bpicert.shared.sim.lfm import simulate_lfm

    simulate_lfm(Batch.from_scalars(1), SimOptions(saturate=False, horizon=1.0))
    print(
        f"first call (numba compile or cache load, plus imports): {time.perf_counter() - t0:.2f} s"
    )
    # Table 3: BPI, N_c = 3, no saturation, equilibrium start, 400 min
    options = SimOptions(saturate=False)
    _measure(
        "paper Table 3 (tau_d = 4.5 min, 400 min)", Batch.from_scalars(N_REF), options, same=True
    )
    _measure("envelope draws (400 min)", _envelope(N_REF, seed=7), options, same=False)
    sat = SimOptions(saturate=True)
    _measure("paper Table 3, saturate=true", Batch.from_scalars(N_REF), sat, same=True)
    draws = _saturating(N_REF, seed=8)
    _measure("saturating draws, saturate=true (400 min)", draws, sat, same=False)
    print("\n### saturated against plain, same draws (target ~1 where nothing switches)")
    _sat_vs_plain("paper Table 3", Batch.from_scalars(N_LFM // 4))
    _sat_vs_plain("envelope draws", _envelope(N_LFM // 4, seed=7))
    _sat_vs_plain(
        "saturating draws (switching: the located switches cost)", _saturating(N_LFM // 4, seed=8)
    )
    print("\n### per unit, as a worker runs it (compute_unit), against the reference")
    _per_unit()


if __name__ == "__main__":
    main()
