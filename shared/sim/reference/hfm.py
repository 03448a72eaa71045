"""The straightforward HFM integrator: fixed-step RK4 of all states, vectorised over samples.

The same model as :mod:`bpicert.shared.sim.hfm` (see its docstring; both neutral-phase
schemes), integrated the obvious way: every state (θ_inc, θ_azi, φ, ω, ∫(ω_ref − ω)) by
classical RK4 with a fixed step ``dt`` (1–10 ms) that divides the cycle, numpy over the
samples. It is an accuracy reference for the fast simulator and the baseline its speed is
measured against.

Only what RK4 cannot do blindly is treated specially, per sample:

- the steps are split at the known switching instants inside the cycle (end of the steer
  phase D·t_cycle, the measurement instant t − τ_d), so no step straddles them;
- the wrap of φ_ref − φ through ±π (a jump of 2π k_p in ω_ref) is located inside the step
  on the step's cubic Hermite interpolant of φ − φ_ref and the step is redone up to it.

The rate limit clip(·, ±ω̂_tf) is continuous and left to RK4. A wrap crossing is only seen
at step ends, so one hidden in a dip of φ_ref − φ shorter than a step (depth ≲ 1e-5 rad at
1 ms) is missed; the fast simulator looks inside such dips. ``k_p`` may differ per sample
(``batch.k_p``); the cycle length must be one for the whole batch (one grid). Output times
must be multiples of ``dt``. Cost: about 100 numpy operations per step, whatever the batch
size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
B = NDArray[np.bool_]
TWO_PI = 2.0 * math.pi
_OUTPUTS = ("inc", "azi", "u_inc", "u_azi", "duty", "tf", "tfa")


def _wrap_np(a: F) -> F:
    """Angles into (−π, π]."""
    w = a - TWO_PI * np.floor((a + math.pi) / TWO_PI)
    return np.where(w == -math.pi, math.pi, w)


@dataclass
class _Loop:
    """The closed loop's constants and right-hand side; arrays are (n,)."""

    rop: F
    kdls: F
    drop: F
    turn: F
    t_a: float
    k_vp: float
    k_vi: float
    k_p: F
    w_tf: float
    release: bool

    def rhs(self, y: tuple[F, ...], phi_ref: F, branch: F, steer: B) -> tuple[F, ...]:
        """d/dt of (θ_inc, θ_azi, φ, ω, ∫(ω_ref − ω)); the position loop acts in the steer
        phase (and throughout under ``release``), the force in the steer phase (and
        throughout under ``rotate``)."""
        y_inc, _y_azi, y_phi, y_om, y_z = y
        e = phi_ref + branch - y_phi
        track = steer | self.release
        w_ref = np.where(track, np.clip(self.k_p * e, -self.w_tf, self.w_tf), self.w_tf)
        u = self.k_vp * (w_ref - y_om) + self.k_vi * y_z
        s = np.where(steer | (not self.release), self.kdls, 0.0)
        sin_inc = np.sin(y_inc)
        return (
            self.rop * (s * np.cos(y_phi) - self.drop * sin_inc),
            self.rop * (s * np.sin(y_phi) - self.turn) / sin_inc,
            y_om,
            (u - y_om) / self.t_a,
            w_ref - y_om,
        )

    def rk4(self, y: tuple[F, ...], h: F, phi_ref: F, branch: F, steer: B) -> tuple[F, ...]:
        """One classical RK4 step of length h (n,) from y."""
        def f(f_y: tuple[F, ...]) -> tuple[F, ...]:
            return self.rhs(f_y, phi_ref, branch, steer)

        k1 = f(y)
        k2 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k1, strict=True)))
        k3 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k2, strict=True)))
        k4 = f(tuple(a + h * b for a, b in zip(y, k3, strict=True)))
        return tuple(
            a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True)
        )


def _wrap_fraction(e0: F, e1: F, d0: F, d1: F, h: F, target: F) -> F:
    """s ∈ [0, 1] where the cubic Hermite of e on [0, h] (values e0, e1, slopes d0, d1)
    reaches ``target``; Newton from the linear guess, clipped to the step."""
    s = np.clip((target - e0) / np.where(e1 != e0, e1 - e0, 1.0), 0.0, 1.0)
    for _ in range(30):
        f = (
            (2 * s**3 - 3 * s**2 + 1) * e0
            + (s**3 - 2 * s**2 + s) * h * d0
            + (-2 * s**3 + 3 * s**2) * e1
            + (s**3 - s**2) * h * d1
            - target
        )
        df = (
            (6 * s**2 - 6 * s) * e0
            + (3 * s**2 - 4 * s + 1) * h * d0
            + (-6 * s**2 + 6 * s) * e1
            + (3 * s**2 - 2 * s) * h * d1
        )
        s = np.clip(s - f / np.where(df != 0, df, 1.0), 0.0, 1.0)
    return s


def _status(inc: F, azi: F, ref_inc: F, ref_azi: F, options: SimOptions) -> NDArray[np.int8]:
    """The :class:`SampleStatus` of each sample's current attitude (OK = 0)."""
    bad = ~np.isfinite(inc) | ~np.isfinite(azi)
    lo = options.min_inclination
    sing = ~bad & ((inc <= lo) | (inc >= math.pi - lo))
    div = (
        ~bad
        & ~sing
        & (
            (np.abs(ref_inc - inc) > options.divergence_bound)
            | (np.abs(ref_azi - azi) > options.divergence_bound)
        )
    )
    st = np.zeros(inc.shape, np.int8)
    st[div] = SampleStatus.DIVERGED
    st[sing] = SampleStatus.SINGULAR
    st[bad] = SampleStatus.NONFINITE
    return st


def reference_hfm(batch: Batch, options: SimOptions, *, dt: float = 0.005 / 60.0) -> SimResult:
    """Integrate the HFM by fixed-step RK4 with step ``dt`` (min, default 5 ms).

    Returns a :class:`SimResult` like :func:`bpicert.shared.sim.hfm.simulate_hfm` with extras
    ``toolface_actual`` (n, n_t), ``cycle_t`` (n_cycles,), ``cycle_duty`` and
    ``cycle_toolface_ref`` (n, n_cycles).
    """
    batch.check_domain(options.min_inclination)
    act = options.actuator
    T = act.t_cycle
    if batch.t_cycle is not None:
        if not np.all(batch.t_cycle == batch.t_cycle[0]):
            raise SpecError(
                "t_cycle", float(batch.t_cycle[0]), "one cycle length for the whole batch"
            )
        T = float(batch.t_cycle[0])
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
    loop = _Loop(
        batch.rop, batch.kdls, batch.drop, batch.turn, act.t_a, act.k_vp, act.k_vi,
        np.full(n, act.k_p) if batch.k_p is None else batch.k_p, act.w_tf,
        act.neutral == "release",
    )  # fmt: skip
    ref_inc, ref_azi = batch.inc0 + batch.step_inc, batch.azi0 + batch.step_azi

    # measurement instant: θ(cT − τ_d) is recorded in cycle c − lag at offset s_rec
    q = batch.delay / T
    integral = np.abs(q - np.rint(q)) <= 1e-9 * np.maximum(1.0, q)
    lag = np.where(integral, np.rint(q), np.ceil(q)).astype(np.int64)
    s_rec = np.where(integral, 0.0, T * (lag - q))
    rec_inc = np.full((n_cyc + 1, n), np.nan)
    rec_azi = np.full((n_cyc + 1, n), np.nan)

    # release: the tool starts at rest; rotate: rotating at ω̂_tf with the integrator holding it
    w0 = 0.0 if loop.release else act.w_tf
    z0 = np.full(n, w0 / act.k_vi)
    y = (batch.inc0.copy(), batch.azi0.copy(), np.zeros(n), np.full(n, w0), z0)
    i_inc, i_azi = equilibrium_integrators(batch, options)
    out = {k: np.full((n, n_t), np.nan) for k in _OUTPUTS}
    c_duty = np.full((n, n_cyc), np.nan)
    c_tf = np.full((n, n_cyc), np.nan)
    status = np.zeros(n, dtype=np.int8)
    alive = np.ones(n, dtype=bool)
    ar = np.arange(n)
    j = 0
    controls = (np.zeros(n),) * 4  # u_inc, u_azi, duty, φ_ref of the running cycle

    def emit_due(k_now: int, y: tuple[F, ...]) -> None:
        """Write every output column whose time is grid point ``k_now`` (state ``y``)."""
        nonlocal j
        while j < n_t and k_out[j] == k_now:
            values = dict(zip(_OUTPUTS, (y[0], y[1], *controls, _wrap_np(y[2])), strict=True))
            for key, val in values.items():
                out[key][alive, j] = val[alive]
            j += 1

    for c in range(n_cyc + 1):
        st = _status(y[0], y[1], ref_inc, ref_azi, options)
        status[alive & (st != 0)] = st[alive & (st != 0)]
        alive &= st == 0
        now = s_rec == 0.0
        rec_inc[c, now], rec_azi[c, now] = y[0][now], y[1][now]
        mc = c - lag
        mi = np.where(mc < 0, batch.inc0, rec_inc[np.maximum(mc, 0), ar])
        ma = np.where(mc < 0, batch.azi0, rec_azi[np.maximum(mc, 0), ar])
        e_inc, e_azi = ref_inc - mi, ref_azi - ma
        # the control law and its anti-windup exactly as defined in controllers.py
        u_inc, u_azi, sat = control_law(e_inc, e_azi, i_inc, i_azi, mi, batch, options)
        phi_ref, d = toolface_duty(u_inc, u_azi)
        controls = (u_inc, u_azi, np.minimum(d, 1.0), phi_ref)
        r_inc, r_azi = integrator_rates(e_inc, e_azi, u_inc, u_azi, sat)
        i_inc, i_azi = i_inc + r_inc * T, i_azi + r_azi * T
        emit_due(c * m, y)
        if c == n_cyc or not alive.any():
            break
        c_duty[alive, c] = controls[2][alive]
        c_tf[alive, c] = phi_ref[alive]
        first = c * m

        def inside(k: int, yk: tuple[F, ...], first: int = first) -> None:
            if k + 1 < m:  # the cycle's end is the next cycle's start
                emit_due(first + k + 1, yk)

        y = _cycle(loop, y, phi_ref, controls[2] * T, s_rec, T, m, alive, rec_inc[c], rec_azi[c],
                   inside)  # fmt: skip
        y = (y[0], y[1], _wrap_np(y[2]), y[3], y[4])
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


def _cycle(
    loop: _Loop, y: tuple[F, ...], phi_ref: F, steer_end: F, s_rec: F, T: float, m: int,
    alive: B, rec_inc: F, rec_azi: F, after_step,
) -> tuple[F, ...]:  # fmt: skip
    """Integrate one cycle in m grid steps, each split at the steer end, at the measurement
    instant (recorded into ``rec_inc``/``rec_azi``) and at wraps; ``after_step(k, y)`` runs
    after grid step k. Returns the state at the cycle end (φ unwrapped)."""
    n = phi_ref.shape[0]
    dt = T / m
    branch = _wrap_np(phi_ref - y[2]) - (phi_ref - y[2])  # e = φ_ref + branch − φ
    recorded = s_rec == 0.0
    grid = np.append(np.arange(m) * dt, T)  # consecutive steps share their end points
    for step in range(m):
        tl = np.full(n, grid[step])
        t1 = grid[step + 1]
        while np.any(t1 - tl > 0.0):
            rem = t1 - tl
            cand_s = np.where((steer_end > tl) & (steer_end - tl <= rem), steer_end - tl, np.inf)
            cand_r = np.where(~recorded & (s_rec > tl) & (s_rec - tl <= rem), s_rec - tl, np.inf)
            h = np.minimum(rem, np.minimum(cand_s, cand_r))
            hit_steer, hit_rec, hit_end = cand_s == h, cand_r == h, rem == h
            steer = tl < steer_end
            y1 = loop.rk4(y, h, phi_ref, branch, steer)
            e0 = phi_ref + branch - y[2]
            e1 = phi_ref + branch - y1[2]
            ev = (steer | loop.release) & alive & ((e1 < -math.pi) | (e1 > math.pi))
            if ev.any():
                target = np.where(e1 < -math.pi, -math.pi, math.pi)
                s = _wrap_fraction(e0, e1, -y[3], -y1[3], h, target)  # e' = −ω
                h = np.where(ev, s * h, h)
                hit_steer, hit_rec, hit_end = hit_steer & ~ev, hit_rec & ~ev, hit_end & ~ev
                y1 = loop.rk4(y, h, phi_ref, branch, steer)
                # the wrap: e jumps by ∓2π, i.e. the branch of φ_ref moves by ±2π
                branch = np.where(ev, branch + np.where(target < 0, TWO_PI, -TWO_PI), branch)
            y = tuple(np.where(alive, a, b) for a, b in zip(y1, y, strict=True))
            tl = np.where(
                hit_end, t1, np.where(hit_steer, steer_end, np.where(hit_rec, s_rec, tl + h))
            )
            new_rec = hit_rec & alive
            rec_inc[new_rec], rec_azi[new_rec] = y[0][new_rec], y[1][new_rec]
            recorded = recorded | hit_rec
        after_step(step, y)
    return y
