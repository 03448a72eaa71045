"""Both drilling-cycle schemes against an independent integration written for this test.

:func:`_oracle` integrates the HFM of docs/simulation.md §2 the straightforward way: classical
RK4 of all five states (θ_inc, θ_azi, φ, ω, ∫(ω_ref − ω)) at a fixed step, one sample,
compiled. It shares nothing with the product but the model's definition — its own controller
(the BPI with the secant series 1 + β²/2 + 5β⁴/24 written out), its own equilibrium start, its
own timing of the delayed measurement. What a fixed-step RK4 cannot do blindly it does the
plain way: every phase is cut into equal steps that end exactly on the steer end and on the
measurement instant, and when φ_ref − φ crosses ±π (the wrap) or the rate limit's bound
±ω̂_tf/k_p inside a step, the crossing is found by bisection on the step length and the step
is redone up to it. At 5–10 ms it agrees with itself at half the step to ~1e-13 rad
(``release``) and ~1e-9 rad (``rotate``) over 400 min.

What is shown: the fast simulator agrees with it on random draws (per-sample cycle lengths and
position-loop gains, rate-limited ones included, delays that are not multiples of the cycle,
saturation on and off), and on the paper's HFM scenario (Table 4, θ_inc0 = θ_azi0 = π/2,
τ_d = 14.997 ft / 200 ft/h, drop 1°/100 ft, turn 0.5°/100 ft), where the *oracle's* numbers
pin the scheme's behaviour: with the degree-reading gains ``release`` settles into the 10 %
band after about 178 min and ends about 1e-4 rad off; ``rotate`` and the printed gains in
radians do not settle within 400 min (docs/simulation.md §2.6).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from bpicert.shared.sim.contract import Actuator, Batch, SimOptions, SimResult
from bpicert.shared.sim.hfm import simulate_hfm
from bpicert.shared.sim.metrics import compute_metrics

FT = 0.3048
DEG_100FT = math.pi / 180 / (100 * FT)
PRINTED = (0.15, 0.01, 0.13, 0.01)  # the paper's Table 3 gains (kpi, kii, kpa, kia)
DEGREE = tuple(g * 180 / math.pi for g in PRINTED)  # the same numbers read per degree


@numba.njit(cache=True)
def _rhs(y, release, steer, phi_ref, branch, p, a, out):
    rop, kdls, drop, turn = p[0], p[1], p[2], p[3]
    ta, kvp, kvi, kp, w = a[0], a[1], a[2], a[3], a[4]
    e = phi_ref + branch - y[2]
    w_ref = min(max(kp * e, -w), w) if (steer or release) else w
    s = kdls if (steer or not release) else 0.0  # the steering force acts
    si = math.sin(y[0])
    out[0] = rop * (s * math.cos(y[2]) - drop * si)
    out[1] = rop * (s * math.sin(y[2]) - turn) / si
    out[2] = y[3]
    out[3] = (kvp * (w_ref - y[3]) + kvi * y[4] - y[3]) / ta
    out[4] = w_ref - y[3]


@numba.njit(cache=True)
def _rk4(y, h, release, steer, phi_ref, branch, p, a, k, tmp, y1):
    for st in range(4):
        f = 0.0 if st == 0 else (h if st == 3 else 0.5 * h)
        for q in range(5):
            tmp[q] = y[q] + f * k[st - 1, q] if st > 0 else y[q]
        _rhs(tmp, release, steer, phi_ref, branch, p, a, k[st])
    for q in range(5):
        y1[q] = y[q] + h / 6.0 * (k[0, q] + 2.0 * k[1, q] + 2.0 * k[2, q] + k[3, q])


@numba.njit(cache=True)
def _zone(e, b_sw):
    """Which piece of ω_ref's definition e is in: ±3 past ±π, ±1 rate-limited, 0 linear."""
    if e > math.pi:
        return 3
    if e <= -math.pi:
        return -3
    if e > b_sw:
        return 1
    if e < -b_sw:
        return -1
    return 0


@numba.njit(cache=True)
def _oracle(p, a, release, saturate, horizon, dt_out, h_max):
    """(θ_inc, θ_azi) every ``dt_out`` (a multiple of the cycle) of one BPI sample.

    p: V_rop, K_dls, α, V_tr, τ_d, θ_inc0, θ_azi0, r_inc, r_azi, k_pi, k_ii, k_pa, k_ia,
    I_inc(0), I_azi(0); a: T_a, k_vp, k_vi, k_p, ω̂_tf, t_cycle (internal units)."""
    delay, inc0, azi0, r_inc, r_azi = p[4], p[5], p[6], p[7], p[8]
    kpi, kii, kpa, kia, i_inc, i_azi = p[9], p[10], p[11], p[12], p[13], p[14]
    w, T = a[4], a[5]
    b_sw = w / a[3]
    n_cyc = int(round(horizon / T))
    every = int(round(dt_out / T))
    o_inc = np.full(n_cyc // every + 1, np.nan)
    o_azi = np.full(n_cyc // every + 1, np.nan)
    # the controller at t = cT reads θ(cT − τ_d): a record at offset s_rec of cycle c − lag
    q = delay / T
    if abs(q - round(q)) < 1e-9:
        lag, s_rec = int(round(q)), 0.0
    else:
        lag = int(math.ceil(q))
        s_rec = T * lag - delay
    rec_i = np.full(n_cyc + 1, np.nan)
    rec_a = np.full(n_cyc + 1, np.nan)
    y = np.zeros(5)
    y[0], y[1] = inc0, azi0
    if not release:  # rotating at ω̂_tf, the velocity integrator holding it
        y[3], y[4] = w, w / a[2]
    k = np.empty((4, 5))
    tmp, y1, y2 = np.empty(5), np.empty(5), np.empty(5)
    cuts = np.empty(3)
    for c in range(n_cyc + 1):
        if s_rec == 0.0:
            rec_i[c], rec_a[c] = y[0], y[1]
        if c % every == 0:
            o_inc[c // every], o_azi[c // every] = y[0], y[1]
        if c == n_cyc:
            break
        m = c - lag
        mi = inc0 if m < 0 else rec_i[m]
        ma = azi0 if m < 0 else rec_a[m]
        e_inc, e_azi = r_inc - mi, r_azi - ma
        b2 = (0.5 * math.pi - mi) ** 2
        u_inc = kpi * e_inc + kii * i_inc
        u_azi = (kpa * e_azi + kia * i_azi) / (1.0 + b2 / 2.0 + 5.0 * b2 * b2 / 24.0)
        d = math.sqrt(u_inc * u_inc + u_azi * u_azi)
        sat = saturate and d > 1.0
        if sat:
            u_inc, u_azi, d = u_inc / d, u_azi / d, 1.0
        phi_ref = math.atan2(u_azi, u_inc)
        if not (sat and e_inc * u_inc > 0):
            i_inc += e_inc * T
        if not (sat and e_azi * u_azi > 0):
            i_azi += e_azi * T
        e0 = phi_ref - y[2]
        branch = (e0 - 2 * math.pi * math.floor((e0 + math.pi) / (2 * math.pi))) - e0
        t_st = min(d, 1.0) * T
        nc = 0
        for b in (s_rec, t_st):
            if 0.0 < b < T:
                cuts[nc] = b
                nc += 1
        cuts[nc] = T
        cuts[: nc + 1].sort()
        t0 = 0.0
        for jc in range(nc + 1):
            t1 = cuts[jc]
            if t1 <= t0:
                continue
            steer = t0 < t_st
            n = int(math.ceil((t1 - t0) / h_max - 1e-9))
            for _ in range(n):
                rem = (t1 - t0) / n
                while rem > 0.0:
                    _rk4(y, rem, release, steer, phi_ref, branch, p, a, k, tmp, y1)
                    z0 = _zone(phi_ref + branch - y[2], b_sw)
                    z1 = _zone(phi_ref + branch - y1[2], b_sw)
                    if (steer or release) and z1 != z0:
                        lo, hi = 0.0, rem  # bisection for the first crossing
                        for _it in range(60):
                            mid = 0.5 * (lo + hi)
                            _rk4(y, mid, release, steer, phi_ref, branch, p, a, k, tmp, y2)
                            if _zone(phi_ref + branch - y2[2], b_sw) == z0:
                                lo = mid
                            else:
                                hi = mid
                        _rk4(y, hi, release, steer, phi_ref, branch, p, a, k, tmp, y1)
                        y[:] = y1
                        e1 = phi_ref + branch - y[2]
                        if e1 > math.pi:
                            branch -= 2 * math.pi
                        elif e1 <= -math.pi:
                            branch += 2 * math.pi
                        rem -= hi
                    else:
                        y[:] = y1
                        rem = 0.0
            t0 = t1
            if t1 == s_rec:
                rec_i[c], rec_a[c] = y[0], y[1]
    return o_inc, o_azi


def _params(b: Batch, s: int, saturate: bool) -> np.ndarray:
    """The oracle's parameter vector of sample s, with its own equilibrium start: θ̇ = 0 at
    zero error needs U_inc = α sin θ₀ / K_dls and U_azi = V_tr / K_dls, Ũ_azi = U_azi·(1 +
    β₀²/2 + 5β₀⁴/24)."""
    b2 = (0.5 * math.pi - b.inc0[s]) ** 2
    u_inc = b.drop[s] * math.sin(b.inc0[s]) / b.kdls[s]
    u_azi = b.turn[s] / b.kdls[s] * (1.0 + b2 / 2.0 + 5.0 * b2 * b2 / 24.0)
    return np.array([
        b.rop[s], b.kdls[s], b.drop[s], b.turn[s], b.delay[s], b.inc0[s], b.azi0[s],
        b.inc0[s] + b.step_inc[s], b.azi0[s] + b.step_azi[s], b.kpi[s], b.kii[s], b.kpa[s],
        b.kia[s], u_inc / b.kii[s], u_azi / b.kia[s],
    ])  # fmt: skip


def _oracle_run(b: Batch, opts: SimOptions, h_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The oracle for every sample of ``b`` (gains with integral action, init equilibrium)."""
    inc, azi = [], []
    act = opts.actuator
    for s in range(b.n):
        t_c = act.t_cycle if b.t_cycle is None else float(b.t_cycle[s])
        k_p = act.k_p if b.k_p is None else float(b.k_p[s])
        a = np.array([act.t_a, act.k_vp, act.k_vi, k_p, act.w_tf, t_c])
        release = act.neutral == "release"
        i, z = _oracle(_params(b, s, opts.saturate), a, release, opts.saturate, opts.horizon,
                       opts.dt_out, h_max)  # fmt: skip
        inc.append(i)
        azi.append(z)
    return np.array(inc), np.array(azi)


def _draws(seed: int, n: int) -> Batch:
    """Random envelope draws: ROP, curvature capability, disturbances, inclination, steps of
    up to 0.25 rad, gains from the printed to the degree reading, cycles of 5–20 s (whole
    divisors of a minute, so the outputs fall on cycle starts), position-loop gains 0.5–20 s⁻¹
    (rate-limited above 2 s⁻¹) and delays between cycle starts."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    scale = np.exp(rng.uniform(0.0, math.log(180 / math.pi), n))
    t_cycle = rng.choice([5.0, 7.5, 10.0, 12.0, 15.0, 20.0], n) / 60.0
    return Batch.from_scalars(
        n=n,
        rop=rng.uniform(50.0, 300.0, n) * FT / 60.0,
        kdls=rng.uniform(6.0, 10.0, n) * DEG_100FT,
        drop=rng.uniform(0.0, 1.0, n) * DEG_100FT,
        turn=rng.uniform(-0.5, 0.5, n) * DEG_100FT,
        delay=(rng.integers(0, 30, n) + rng.uniform(0.1, 0.9, n)) * t_cycle,
        inc0=rng.uniform(math.radians(20.0), math.radians(160.0), n),
        azi0=rng.uniform(0.0, 2 * math.pi, n),
        step_inc=rng.uniform(-0.25, 0.25, n),
        step_azi=rng.uniform(-0.25, 0.25, n),
        kpi=PRINTED[0] * scale,
        kii=PRINTED[1] * scale,
        kpa=PRINTED[2] * scale,
        kia=PRINTED[3] * scale,
        t_cycle=t_cycle,
        k_p=np.exp(rng.uniform(math.log(0.5), math.log(20.0), n)) * 60.0,
    )


def _max_diff(r: SimResult, inc: np.ndarray, azi: np.ndarray) -> float:
    assert np.all(r.status == 0)
    return float(max(np.max(np.abs(r.inc - inc)), np.max(np.abs(r.azi - azi))))


@pytest.mark.slow
@pytest.mark.parametrize(("neutral", "tol"), [("release", 1e-9), ("rotate", 1e-7)])
@pytest.mark.parametrize("saturate", [True, False])
def test_random_draws_against_the_independent_rk4(neutral: str, tol: float, saturate: bool) -> None:
    b = _draws(20261216 + saturate, 6)
    assert np.any(b.k_p > 2 * 60.0) and np.any(b.k_p < 2 * 60.0)  # rate-limited and not
    opts = SimOptions(horizon=30.0, dt_out=1.0, saturate=saturate,
                      actuator=Actuator(neutral=neutral))  # type: ignore[arg-type]  # fmt: skip
    inc, azi = _oracle_run(b, opts, 0.005 / 60)
    r = simulate_hfm(b, opts)
    assert np.nanmax(r.extras["cycle_duty"]) == 1.0  # duty cycles up to 1 (saturated) occur
    # measured: release 3e-12 rad, rotate 4e-10 rad (its steer phases start anywhere)
    assert _max_diff(r, inc, azi) < tol


def _paper(gains: tuple[float, ...], neutral: str) -> tuple[Batch, SimOptions]:
    b = Batch.from_scalars(
        n=1, rop=200 * FT / 60, kdls=8 * DEG_100FT, drop=DEG_100FT, turn=0.5 * DEG_100FT,
        delay=14.997 / 200 * 60, inc0=math.pi / 2, azi0=math.pi / 2, step_inc=0.015,
        step_azi=0.015, kpi=gains[0], kii=gains[1], kpa=gains[2], kia=gains[3],
    )  # fmt: skip
    opts = SimOptions(horizon=400.0, dt_out=1.0, saturate=True,
                      actuator=Actuator(neutral=neutral))  # type: ignore[arg-type]  # fmt: skip
    return b, opts


def _as_result(b: Batch, opts: SimOptions, inc: np.ndarray, azi: np.ndarray) -> SimResult:
    """The oracle's trajectory wrapped for :func:`compute_metrics` (attitude only)."""
    z = np.zeros_like(inc)
    return SimResult(
        t=opts.t_out, inc=inc, azi=azi, ref_inc=b.inc0 + b.step_inc, ref_azi=b.azi0 + b.step_azi,
        u_inc=z, u_azi=z, duty=z, toolface=z, status=np.zeros(b.n, np.int8),
    )  # fmt: skip


@pytest.mark.slow
def test_paper_scenario_release_settles_as_the_independent_integration_does() -> None:
    b, opts = _paper(DEGREE, "release")
    inc, azi = _oracle_run(b, opts, 0.01 / 60)
    want = compute_metrics(_as_result(b, opts, inc, azi), settle_band=0.1)
    # the oracle: the inclination is in the band for good from 124 min, the azimuth from
    # 179 min (178.0–178.2 at the cycle resolution); final errors 2.7e-5 and 1.26e-4 rad —
    # the figures README.md and docs/simulation.md §2.6 state
    assert (want.settle_inc_min[0], want.settle_azi_min[0]) == (124.0, 179.0)
    final_inc, final_azi = abs(inc[0, -1] - 0.015 - b.inc0[0]), abs(azi[0, -1] - 0.015 - b.azi0[0])
    assert (f"{final_inc:.2g}", f"{final_azi:.3g}") == ("2.7e-05", "0.000126")
    r = simulate_hfm(b, opts)
    got = compute_metrics(r, settle_band=0.1)
    assert got.settle_inc_min[0] == want.settle_inc_min[0]
    assert got.settle_azi_min[0] == want.settle_azi_min[0]
    assert _max_diff(r, inc, azi) < 1e-9  # measured 1e-12 rad


@pytest.mark.slow
@pytest.mark.parametrize(
    ("gains", "neutral", "tol"),
    [(PRINTED, "release", 1e-9), (DEGREE, "rotate", 1e-5), (PRINTED, "rotate", 1e-5)],
    ids=["printed-release", "degree-rotate", "printed-rotate"],
)
def test_paper_scenario_that_does_not_settle(gains: tuple, neutral: str, tol: float) -> None:
    """The printed gains in radians are too slow under either scheme; ``rotate`` scrambles
    the delivered curvature whatever the gains (the oracle shows both); the fast simulator
    follows the oracle to within the accuracy contract all the same."""
    b, opts = _paper(gains, neutral)
    inc, azi = _oracle_run(b, opts, 0.01 / 60)
    want = compute_metrics(_as_result(b, opts, inc, azi), settle_band=0.1)
    assert not np.isfinite(want.settle_min[0])
    late = opts.t_out >= 300.0
    err = np.maximum(np.abs(inc[0] - 0.015 - b.inc0[0]), np.abs(azi[0] - 0.015 - b.azi0[0]))
    assert np.max(err[late]) > 0.1 * 0.015  # still outside the band in the last 100 min
    r = simulate_hfm(b, opts)
    assert not np.isfinite(compute_metrics(r, settle_band=0.1).settle_min[0])
    # measured: 1e-12 (release), 2e-6 (rotate: the closed loop amplifies 1e-12 per cycle)
    assert _max_diff(r, inc, azi) < tol
