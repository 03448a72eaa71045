"""HFM cost per 400-min trajectory per core, against the straightforward fixed-step RK4, for
both drilling-cycle schemes (``release``, ``rotate``).

All run in this process on one core, on the same 64 envelope draws. The fast simulator runs
the full 400 min; the RK4 baseline (all states, 5 ms, numpy over the 64 samples) runs a
shorter horizon and is scaled linearly (its cost per step does not depend on the state).
A compiled (numba) version of the same plain RK4, without event location, is timed too, so
the ratio does not rest on numpy's per-call overhead; that ratio is the figure of merit
(target ≥ 20× for each scheme). The fast simulator's accuracy at the same settings is printed
next to its cost: the largest deviation from the same model at a 10× smaller step, over
400 min, on a few of the draws.
"""

from __future__ import annotations

import math
import time

import numpy as np

N_SAMPLES = 64
HORIZON = 400.0  # min
BASELINE_HORIZON = 1.0  # min, scaled to HORIZON
BASELINE_DT = 0.005 / 60.0  # min (5 ms)


def _draws(n: int):
    from bpicert.shared.sim.contract import Batch
    from bpicert.shared.units import DEG_PER_100FT, FT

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


def _compiled_rk4():
    """The straightforward integration compiled: RK4 of all five states at a fixed step, the
    controller once per cycle, wrap and clip evaluated inside the right-hand side (no event
    location, no step splitting). Used for its cost only: one sample, one core."""
    import numba

    @numba.njit(cache=True)
    def run(p, act, n_cyc, m, release):
        rop, kdls, drop, turn, kpi, kii, kpa, kia, r_inc, r_azi = p
        ta, kvp, kvi, kp, w, t_c = act
        h = t_c / m
        w0 = 0.0 if release else w
        y = np.array([r_inc - 0.015, r_azi - 0.015, 0.0, w0, w0 / kvi])
        k = np.empty((4, 5))
        yy = np.empty(5)
        i_inc = i_azi = 0.0
        for _c in range(n_cyc):
            e_inc, e_azi = r_inc - y[0], r_azi - y[1]
            u_inc, u_azi = kpi * e_inc + kii * i_inc, kpa * e_azi + kia * i_azi
            i_inc += e_inc * t_c
            i_azi += e_azi * t_c
            duty, phi_ref = min(1.0, math.hypot(u_inc, u_azi)), math.atan2(u_azi, u_inc)
            for s in range(m):
                for stage in range(4):
                    f = 0.0 if stage == 0 else (h if stage == 3 else 0.5 * h)
                    for q in range(5):
                        yy[q] = y[q] + f * k[stage - 1, q] if stage > 0 else y[q]
                    steer = (
                        s + (0.0 if stage == 0 else 0.5 if stage < 3 else 1.0)
                    ) * h < duty * t_c
                    e = (phi_ref - yy[2] + math.pi) % (2 * math.pi) - math.pi
                    w_ref = min(max(kp * e, -w), w) if (steer or release) else w
                    f_dls = kdls if (steer or not release) else 0.0
                    sn = math.sin(yy[0])
                    k[stage, 0] = rop * (f_dls * math.cos(yy[2]) - drop * sn)
                    k[stage, 1] = rop * (f_dls * math.sin(yy[2]) - turn) / sn
                    k[stage, 2] = yy[3]
                    k[stage, 3] = (kvp * (w_ref - yy[3]) + kvi * yy[4] - yy[3]) / ta
                    k[stage, 4] = w_ref - yy[3]
                for q in range(5):
                    y[q] += h / 6.0 * (k[0, q] + 2.0 * k[1, q] + 2.0 * k[2, q] + k[3, q])
        return y

    return run


def _best(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _scheme(neutral: str, batch, rk4) -> str:
    from bpicert.shared.sim.contract import Actuator, SimOptions
    from bpicert.shared.sim.hfm import default_step, simulate_hfm
    from bpicert.shared.sim.reference.hfm import reference_hfm

    act = Actuator(neutral=neutral)  # type: ignore[arg-type]
    opts = SimOptions(saturate=False, horizon=HORIZON, dt_out=1.0, actuator=act)
    simulate_hfm(batch.take([0]), SimOptions(saturate=False, horizon=1.0, actuator=act))  # load
    fast = _best(lambda: simulate_hfm(batch, opts), repeat=2) / N_SAMPLES
    base_opts = SimOptions(
        saturate=False, horizon=BASELINE_HORIZON, dt_out=BASELINE_HORIZON, actuator=act
    )
    base = _best(lambda: reference_hfm(batch, base_opts, dt=BASELINE_DT), repeat=1)
    base = base / N_SAMPLES * (HORIZON / BASELINE_HORIZON)

    act_arr = np.array([act.t_a, act.k_vp, act.k_vi, act.k_p, act.w_tf, act.t_cycle])
    m = int(round(act.t_cycle / BASELINE_DT))
    names = ("rop", "kdls", "drop", "turn", "kpi", "kii", "kpa", "kia", "inc0", "azi0")
    p0 = np.array([float(getattr(batch, k)[0]) for k in names])
    p0[8:] += [batch.step_inc[0], batch.step_azi[0]]  # references
    release = neutral == "release"
    rk4(p0, act_arr, 1, m, release)  # compile
    n_cyc = 60  # 10 min
    comp = _best(lambda: rk4(p0, act_arr, n_cyc, m, release), repeat=2)
    comp *= HORIZON / (n_cyc * act.t_cycle)

    few = batch.take(np.arange(4))
    h = default_step(act)
    a, b = simulate_hfm(few, opts), simulate_hfm(few, opts, step=h / 10)
    err = max(np.nanmax(np.abs(a.inc - b.inc)), np.nanmax(np.abs(a.azi - b.azi)))

    real_time = HORIZON * 60.0 / fast
    return "\n".join([
        f"{neutral}:",
        f"  HFM fast          : {fast * 1e3:8.2f} ms per 400-min trajectory per core "
        f"({real_time:.2e} x real time; {N_SAMPLES} draws, step {h * 60:.3g} s)",
        f"    accuracy        : max |Δθ| vs 10x smaller step over 400 min = {err:.2e} rad "
        f"(contract 1e-5, 4 draws)",
        f"  RK4 all states 5ms: {base * 1e3:8.0f} ms per 400-min trajectory per core "
        f"(measured over {BASELINE_HORIZON:g} min on the same {N_SAMPLES} draws, "
        f"scaled x{HORIZON / BASELINE_HORIZON:g})",
        f"  RK4 5ms compiled  : {comp * 1e3:8.0f} ms per 400-min trajectory per core "
        f"(numba, one sample, no event location; measured over 10 min, scaled x40)",
        f"  ratio             : {base / fast:8.1f}x vs numpy RK4, {comp / fast:.1f}x vs compiled "
        f"RK4  (target >= 20x)",
    ])  # fmt: skip


def main() -> None:
    batch = _draws(N_SAMPLES)
    rk4 = _compiled_rk4()
    for neutral in ("release", "rotate"):
        print(_scheme(neutral, batch, rk4), flush=True)


if __name__ == "__main__":
    main()
