"""The straightforward HFM integrator: fixed-step RK4 of all states, vectorised over samples.

The same model as :mod:`bpicert.shared.sim.hfm` (see its docstring), integrated the obvious
way: every state (θ_inc, θ_azi, φ, ω, ∫(ω_ref − ω)) by classical RK4 with a fixed step
``dt`` (1–10 ms) that divides the cycle, numpy over the samples. It is the accuracy
reference for the fast simulator and the baseline its speed is measured against.

Only what RK4 cannot do blindly is treated specially, per sample:

- the steps are split at the known switching instants inside the cycle (end of the steer
  phase D·t_cycle, the measurement instant t − τ_d), so no step straddles them;
- the wrap of φ_ref − φ through ±π (a jump of 2π k_p in ω_ref) is located inside the step
  on the step's cubic Hermite interpolant of φ − φ_ref and the step is redone up to it.

The rate limit clip(·, ±ω̂_tf) is continuous and left to RK4. A wrap crossing is only seen
at step ends, so one hidden in a dip of φ_ref − φ shorter than a step (depth ≲ 1e-5 rad at
1 ms) is missed; the fast simulator looks inside such dips. Output times must be multiples of
``dt``. Cost: about 100 numpy operations per step, whatever the batch size.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.errors import SpecError
from bpicert.shared.sim.contract import Batch, SampleStatus, SimOptions, SimResult
from bpicert.shared.sim.controllers import (
    control_law,
    equilibrium_integrators,
    integrator_rates,
    toolface_duty,
)

__all__ = ["reference_hfm"]

F = NDArray[np.float64]
TWO_PI = 2.0 * math.pi


def _wrap_np(a: F) -> F:
    """Angles into (−π, π]."""
    w = a - TWO_PI * np.floor((a + math.pi) / TWO_PI)
    return np.where(w == -math.pi, math.pi, w)


def _emit(out: dict[str, F], j: int, sel: NDArray[np.bool_], **values: F) -> None:
    """Write output column ``j`` for the live samples (``tfa`` is wrapped into (−π, π])."""
    values["tfa"] = _wrap_np(values["tfa"])
    for key, val in values.items():
        out[key][sel, j] = val[sel]


def reference_hfm(
    batch: Batch, options: SimOptions, *, dt: float = 0.005 / 60.0
) -> SimResult:
    """Integrate the HFM by fixed-step RK4 with step ``dt`` (min, default 5 ms).

    Returns a :class:`SimResult` like :func:`bpicert.shared.sim.hfm.simulate_hfm` with extras
    ``toolface_actual`` (n, n_t), ``cycle_t`` (n_cycles,), ``cycle_duty`` and
    ``cycle_toolface_ref`` (n, n_cycles).
    """
    batch.check_domain(options.min_inclination)
    act = options.actuator
    T = act.t_cycle
    m = int(round(T / dt))
    if m < 1:
        raise SpecError("dt", dt, f"a step no longer than t_cycle = {T} min")
    dt = T / m
    t_out = options.t_out
    k_out = np.rint(t_out / dt).astype(np.int64)
    if np.any(np.abs(k_out * dt - t_out) > 1e-9 * T):
        raise SpecError("dt_out", options.dt_out, f"a multiple of the reference step {dt} min")
    n, n_t = batch.n, t_out.size
    n_cyc = int(math.ceil(options.horizon / T - 1e-9))
    rop, kdls, drop, turn = batch.rop, batch.kdls, batch.drop, batch.turn
    ref_inc, ref_azi = batch.inc0 + batch.step_inc, batch.azi0 + batch.step_azi
    ta, kvp, kvi, kp, w = act.t_a, act.k_vp, act.k_vi, act.k_p, act.w_tf

    # measurement instant: θ(cT − τ_d) is recorded in cycle c − lag at offset s_rec
    q = batch.delay / T
    integral = np.abs(q - np.rint(q)) <= 1e-9 * np.maximum(1.0, q)
    lag = np.where(integral, np.rint(q), np.ceil(q)).astype(np.int64)
    s_rec = np.where(integral, 0.0, T * (lag - q))
    rec_inc = np.full((n_cyc + 1, n), np.nan)
    rec_azi = np.full((n_cyc + 1, n), np.nan)

    inc, azi = batch.inc0.copy(), batch.azi0.copy()
    phi = np.zeros(n)
    om = np.full(n, w)
    z = np.full(n, w / kvi)
    i_inc, i_azi = equilibrium_integrators(batch, options)
    branch = np.zeros(n)  # e = φ_ref + branch − φ

    out = {
        k: np.full((n, n_t), np.nan) for k in ("inc", "azi", "u_inc", "u_azi", "duty", "tf", "tfa")
    }
    c_duty = np.full((n, n_cyc), np.nan)
    c_tf = np.full((n, n_cyc), np.nan)
    status = np.zeros(n, dtype=np.int8)
    alive = np.ones(n, dtype=bool)
    ar = np.arange(n)

    def rhs(y: tuple[F, ...], phi_ref: F, steer: NDArray[np.bool_]) -> tuple[F, ...]:
        y_inc, _y_azi, y_phi, y_om, y_z = y
        e = phi_ref + branch - y_phi
        w_ref = np.where(steer, np.clip(kp * e, -w, w), w)
        u = kvp * (w_ref - y_om) + kvi * y_z
        s = np.sin(y_inc)
        return (
            rop * (kdls * np.cos(y_phi) - drop * s),
            rop * (kdls * np.sin(y_phi) - turn) / s,
            y_om,
            (u - y_om) / ta,
            w_ref - y_om,
        )

    def rk4(
        y: tuple[F, ...], h: F, phi_ref: F, steer: NDArray[np.bool_]
    ) -> tuple[tuple[F, ...], tuple[F, ...]]:
        k1 = rhs(y, phi_ref, steer)
        k2 = rhs(tuple(a + 0.5 * h * b for a, b in zip(y, k1, strict=True)), phi_ref, steer)
        k3 = rhs(tuple(a + 0.5 * h * b for a, b in zip(y, k2, strict=True)), phi_ref, steer)
        k4 = rhs(tuple(a + h * b for a, b in zip(y, k3, strict=True)), phi_ref, steer)
        y1 = tuple(
            a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True)
        )
        return y1, k1

    u_inc = u_azi = duty = phi_ref = np.zeros(n)
    j = 0
    for c in range(n_cyc + 1):
        bad = ~np.isfinite(inc) | ~np.isfinite(azi)
        sing = ~bad & (
            (inc <= options.min_inclination) | (inc >= math.pi - options.min_inclination)
        )
        div = (
            ~bad
            & ~sing
            & (
                (np.abs(ref_inc - inc) > options.divergence_bound)
                | (np.abs(ref_azi - azi) > options.divergence_bound)
            )
        )
        for mask, st in (
            (bad, SampleStatus.NONFINITE),
            (sing, SampleStatus.SINGULAR),
            (div, SampleStatus.DIVERGED),
        ):
            status[alive & mask] = st
        alive &= ~(bad | sing | div)
        rec_inc[c, s_rec == 0.0] = inc[s_rec == 0.0]
        rec_azi[c, s_rec == 0.0] = azi[s_rec == 0.0]
        mc = c - lag
        before = mc < 0
        mi = np.where(before, batch.inc0, rec_inc[np.maximum(mc, 0), ar])
        ma = np.where(before, batch.azi0, rec_azi[np.maximum(mc, 0), ar])
        e_inc, e_azi = ref_inc - mi, ref_azi - ma
        # the control law and its anti-windup exactly as defined in controllers.py
        u_inc, u_azi, sat = control_law(e_inc, e_azi, i_inc, i_azi, mi, batch, options)
        phi_ref, d = toolface_duty(u_inc, u_azi)
        duty = np.minimum(d, 1.0)
        r_inc, r_azi = integrator_rates(e_inc, e_azi, u_inc, u_azi, sat)
        i_inc = i_inc + r_inc * T
        i_azi = i_azi + r_azi * T

        while j < n_t and k_out[j] == c * m:
            _emit(
                out,
                j,
                alive,
                inc=inc,
                azi=azi,
                u_inc=u_inc,
                u_azi=u_azi,
                duty=duty,
                tf=phi_ref,
                tfa=phi,
            )
            j += 1
        if c == n_cyc or not alive.any():
            break
        c_duty[alive, c] = duty[alive]
        c_tf[alive, c] = phi_ref[alive]
        steer_end = duty * T
        branch = _wrap_np(phi_ref - phi) - (phi_ref - phi)
        recorded = s_rec == 0.0
        grid = np.append(np.arange(m) * dt, T)  # consecutive steps share their end points
        for step in range(m):
            tl = np.full(n, grid[step])
            t1 = grid[step + 1]
            while True:
                rem = t1 - tl
                if not np.any(rem > 0.0):
                    break
                inf = np.inf
                cand_s = np.where((steer_end > tl) & (steer_end - tl <= rem), steer_end - tl, inf)
                cand_r = np.where(~recorded & (s_rec > tl) & (s_rec - tl <= rem), s_rec - tl, inf)
                h = np.minimum(rem, np.minimum(cand_s, cand_r))
                hit_steer = cand_s == h
                hit_rec = cand_r == h
                hit_end = rem == h
                steer = tl < steer_end
                y = (inc, azi, phi, om, z)
                y1, k1 = rk4(y, h, phi_ref, steer)
                e0 = phi_ref + branch - phi
                e1 = phi_ref + branch - y1[2]
                ev = steer & alive & ((e1 < -math.pi) | (e1 > math.pi))
                if ev.any():
                    target = np.where(e1 < -math.pi, -math.pi, math.pi)
                    # cubic Hermite of e on [0, h]: e' = −ω at both ends
                    d0, d1 = -om, -y1[3]
                    s = np.clip((target - e0) / np.where(e1 != e0, e1 - e0, 1.0), 0.0, 1.0)
                    for _ in range(30):
                        h00 = 2 * s**3 - 3 * s**2 + 1
                        h10 = s**3 - 2 * s**2 + s
                        h01 = -2 * s**3 + 3 * s**2
                        h11 = s**3 - s**2
                        f = h00 * e0 + h10 * h * d0 + h01 * e1 + h11 * h * d1 - target
                        df = (
                            (6 * s**2 - 6 * s) * e0
                            + (3 * s**2 - 4 * s + 1) * h * d0
                            + (-6 * s**2 + 6 * s) * e1
                            + (3 * s**2 - 2 * s) * h * d1
                        )
                        s = np.clip(s - f / np.where(df != 0, df, 1.0), 0.0, 1.0)
                    h = np.where(ev, s * h, h)
                    hit_steer &= ~ev
                    hit_rec &= ~ev
                    hit_end &= ~ev
                    y1, k1 = rk4(y, h, phi_ref, steer)
                inc, azi, phi, om, z = (np.where(alive, a, b) for a, b in zip(y1, y, strict=True))
                if ev.any():
                    # the wrap: e jumps by ∓2π, i.e. the branch of φ_ref moves by ±2π
                    branch = np.where(ev, branch + np.where(target < 0, TWO_PI, -TWO_PI), branch)
                tl = np.where(
                    hit_end, t1, np.where(hit_steer, steer_end, np.where(hit_rec, s_rec, tl + h))
                )
                new_rec = hit_rec & alive
                rec_inc[c, new_rec] = inc[new_rec]
                rec_azi[c, new_rec] = azi[new_rec]
                recorded = recorded | hit_rec
            while j < n_t and k_out[j] == c * m + step + 1 and step + 1 < m:
                _emit(
                    out,
                    j,
                    alive,
                    inc=inc,
                    azi=azi,
                    u_inc=u_inc,
                    u_azi=u_azi,
                    duty=duty,
                    tf=phi_ref,
                    tfa=phi,
                )
                j += 1
        phi = _wrap_np(phi)
    extras = {
        "toolface_actual": out["tfa"],
        "cycle_t": np.arange(n_cyc) * T,
        "cycle_duty": c_duty,
        "cycle_toolface_ref": c_tf,
    }
    return SimResult(
        t=t_out, inc=out["inc"], azi=out["azi"], ref_inc=ref_inc, ref_azi=ref_azi,
        u_inc=out["u_inc"], u_azi=out["u_azi"], duty=out["duty"], toolface=out["tf"],
        status=status, extras=extras,
    )  # fmt: skip
