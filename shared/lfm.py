"""The batched low-fidelity simulator (SPEC §5): kinematic model + controller + delay.

Per sample the closed loop is a delay differential equation with one constant delay τ_d:

    θ̇_inc = V_rop (K_dls U_inc − α sin θ_inc)
    θ̇_azi = V_rop (K_dls U_azi − V_tr) / sin θ_inc
    d/dt ∫e = e (conditional integration when saturated),   e = r − θ(t − τ_d)

with θ(t) = θ(0) for t < 0 and the controls of :mod:`bpicert.shared.controllers`.

Method
------
Classical RK4 on a per-sample uniform grid whose step divides the delay, h = τ_d / m.
Then every breakpoint of the solution (t = 0, τ_d, 2τ_d, …: the delayed measurement sees the
step's derivative jump one delay later, smoothed by one order each time) lies on the grid,
the delayed value at the stage times t_n and t_n + h is a stored grid value, and at t_n + h/2
it is the cubic Hermite midpoint of a finished step, exact to O(h⁴) like RK4 itself. A ring
buffer of m + 2 grid points holds the history. Outputs are cubic Hermite interpolants of
the steps that contain them.

The step is chosen per sample from its loop bandwidth (see :func:`step_size`) so that every
output is within 1e-6 rad of a tight-tolerance method-of-steps reference
(:mod:`bpicert.shared.reference`) across the envelope; ``tests/test_lfm.py`` checks this
on the paper scenario and on random draws.

**With saturation on the 1e-6 rad contract does not hold.** The right-hand side then has
kinks (D reaching 1) and jumps (conditional integration freezing or releasing an
integrator). Typically D = 1 becomes a sliding surface — below it the integrators run and
push D up, above it they freeze — and a fixed-step method chatters across it, so RK4 drops
to first order (substepping the steps where the branch changes did not help: measured). Measured against the same kernel at a
32× finer step (20 draws: degree gains ×0.4–1.6, steps up to 0.3 rad, ~6 % of the time
saturated): max 1.0e-3 rad, median 5e-4 rad at the default step, halving with the step;
clipping alone (no freezing) contributes 4e-5 rad. Good enough for settle/overshoot criteria
on such steps, not for the contract; event location would be needed for more.

The control law is compiled into the kernel (:func:`_controls`); it must stay the law of
:mod:`bpicert.shared.controllers`, which ``tests/test_lfm.py`` checks on the outputs.

The kernel is compiled by numba (``cache=True``: the first call of a fresh install compiles
for a few seconds, later processes load it from the cache). It loops over samples serially;
run several processes for more cores.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from bpicert.shared.controllers import equilibrium_integrators
from bpicert.shared.errors import SpecError
from bpicert.shared.series import sec_coefficients
from bpicert.shared.simulation import Batch, SimOptions, SimResult
from numpy.typing import NDArray

__all__ = [
    "simulate_lfm",
    "step_size",
    "TINY_DELAY_MIN",
    "INVARIANCE_INC0_RAD",
    "invariance_study",
    "azimuth_spread",
]

F = NDArray[np.float64]

#: delays below this (min, 6 ms) are integrated as zero delay: a grid step would have to be
#: that short, and the difference is far below the accuracy contract (measured 9e-8 rad at
#: τ = 1e-4 min, ROP 400 ft/h, degree gains)
TINY_DELAY_MIN = 1e-4
#: λ·h of the RK4 step at the reference amplitude (chosen against the reference, see step_size)
_OMEGA_H = 0.15
_H_MAX = 1.0  # min; bounds the step where the loop is very slow


def step_size(batch: Batch, options: SimOptions) -> F:
    """The RK4 target step per sample, shape ``(n,)``, min (before it is fitted to τ_d).

    The fastest closed-loop rate of either channel, λ = a k_p p + √(a k_i p) with
    a = V_rop K_dls and p the largest loop-gain multiplier on the way (1/sin θ_inc for the
    azimuth — the BPI's K_b ≤ 1 only lowers it, so it is left out —, 1 for the inclination),
    bounds how fast the trajectory turns; RK4's error scales as (λh)⁴ times the size of the
    transient, so h = ω_h/λ · (0.015 rad / size)^¼, at most ``_H_MAX``. ω_h = 0.15 keeps
    random draws over the envelope ~10× inside the 1e-6 rad contract (tests/test_lfm.py).
    """
    a = batch.rop * batch.kdls
    inc_lo = np.minimum(batch.inc0, batch.inc0 + batch.step_inc)
    s = np.sin(np.maximum(inc_lo, options.min_inclination))
    p_azi = 1.0 / s
    lam_inc = a * np.abs(batch.kpi) + np.sqrt(a * np.abs(batch.kii))
    lam_azi = a * np.abs(batch.kpa) * p_azi + np.sqrt(a * np.abs(batch.kia) * p_azi)
    lam = np.maximum(np.maximum(lam_inc, lam_azi), 1e-12)
    size = np.maximum(np.maximum(np.abs(batch.step_inc), np.abs(batch.step_azi)), 0.015)
    if options.init == "zero":
        # the integrators then start away from equilibrium: the transient is the disturbance's
        size = size + (batch.drop + np.abs(batch.turn)) / batch.kdls
    return np.minimum(_OMEGA_H / lam * (0.015 / size) ** 0.25, _H_MAX)


def _grid(batch: Batch, options: SimOptions) -> tuple[F, NDArray[np.int64]]:
    """Per-sample step h and delay in steps m (τ_d = m h; m = 0 for no delay)."""
    h_target = step_size(batch, options)
    tau = batch.delay
    m = np.where(tau < TINY_DELAY_MIN, 0, np.maximum(np.ceil(tau / h_target - 1e-9), 1)).astype(
        np.int64
    )
    h = np.where(m == 0, h_target, tau / np.maximum(m, 1))
    return h, m


@numba.njit(cache=True, inline="always")
def _controls(mi, ma, ii, ia, prm, coef, sat):  # noqa: ANN001, ANN202 - numba kernel
    """(U_inc, U_azi, d∫e_inc/dt, d∫e_azi/dt) from the measured attitude and the integrators:
    the law of :func:`bpicert.shared.controllers.control_law` and ``integrator_rates``."""
    e_i = prm[6] - mi
    e_a = prm[7] - ma
    ui = prm[8] * e_i + prm[9] * ii
    b2 = (0.5 * math.pi - mi) ** 2
    poly = 0.0
    for k in range(coef.size - 1, -1, -1):
        poly = poly * b2 + coef[k]
    ua = (prm[10] * e_a + prm[11] * ia) / poly
    di, da = e_i, e_a
    if sat:
        d = math.sqrt(ui * ui + ua * ua)
        if d > 1.0:
            ui /= d
            ua /= d
            if e_i * ui > 0.0:
                di = 0.0
            if e_a * ua > 0.0:
                da = 0.0
    return ui, ua, di, da


@numba.njit(cache=True, inline="always")
def _rhs(th_i, th_a, ii, ia, mi, ma, prm, coef, sat):  # noqa: ANN001, ANN202 - numba kernel
    ui, ua, di, da = _controls(mi, ma, ii, ia, prm, coef, sat)
    rop = prm[0]
    return (
        rop * (prm[1] * ui - prm[2] * math.sin(th_i)),
        rop * (prm[1] * ua - prm[3]) / math.sin(th_i),
        di,
        da,
    )


@numba.njit(cache=True, inline="always")
def _herm(y0, y1, f0, f1, h, s):  # noqa: ANN001, ANN202 - numba kernel
    """Cubic Hermite on a step of length h at fraction s ∈ [0, 1]."""
    s2 = s * s
    s3 = s2 * s
    return (
        (2 * s3 - 3 * s2 + 1) * y0
        + (s3 - 2 * s2 + s) * h * f0
        + (-2 * s3 + 3 * s2) * y1
        + (s3 - s2) * h * f1
    )


@numba.njit(cache=True, inline="always")
def _record_controls(out, s, k, p, coef, sat):  # noqa: ANN001, ANN202 - numba kernel
    ui, ua, _, _ = _controls(out[4, s, k], out[5, s, k], out[2, s, k], out[3, s, k], p, coef, sat)
    out[6, s, k] = ui
    out[7, s, k] = ua
    out[8, s, k] = math.sqrt(ui * ui + ua * ua)
    out[9, s, k] = math.atan2(ua, ui)


@numba.njit(cache=True)
def _kernel(prm, h_arr, m_arr, coef, sat, t_out, bound, inc_lo, inc_hi, out, status):  # noqa: ANN001, ANN202, C901
    """Integrate every sample; ``out`` (10, n, n_t) receives θ_inc, θ_azi, ∫e_inc, ∫e_azi,
    θ_meas,inc, θ_meas,azi, U_inc, U_azi, D, U_tf at ``t_out`` (pre-filled with NaN)."""
    n = prm.shape[0]
    n_t = t_out.size
    horizon = t_out[n_t - 1]
    for s in range(n):
        p = prm[s]
        h = h_arr[s]
        m = m_arr[s]
        ring = m + 2
        yb_i = np.empty(ring)
        yb_a = np.empty(ring)
        fb_i = np.empty(ring)
        fb_a = np.empty(ring)
        th0_i, th0_a = p[4], p[5]
        tau = m * h
        y0, y1, y2, y3 = th0_i, th0_a, p[12], p[13]
        k1 = _rhs(y0, y1, y2, y3, th0_i, th0_a, p, coef, sat)
        yb_i[0], yb_a[0], fb_i[0], fb_a[0] = y0, y1, k1[0], k1[1]
        out[0, s, 0], out[1, s, 0], out[2, s, 0], out[3, s, 0] = y0, y1, y2, y3
        out[4, s, 0], out[5, s, 0] = th0_i, th0_a
        _record_controls(out, s, 0, p, coef, sat)
        k_out = 1
        n_steps = int(math.ceil(horizon / h - 1e-9))
        st = 0
        for nn in range(n_steps):
            # delayed measurements at t_n + h/2 and t_n + h
            # (the one at t_n entered k1, computed at the end of the previous step)
            dhi, dha, d1i, d1a = th0_i, th0_a, th0_i, th0_a
            if m > 0:
                j = nn - m
                if j >= 0:
                    r0, r1 = j % ring, (j + 1) % ring
                    dhi = 0.5 * (yb_i[r0] + yb_i[r1]) + 0.125 * h * (fb_i[r0] - fb_i[r1])
                    dha = 0.5 * (yb_a[r0] + yb_a[r1]) + 0.125 * h * (fb_a[r0] - fb_a[r1])
                j1 = nn - m + 1
                if j1 > 0:
                    d1i, d1a = yb_i[j1 % ring], yb_a[j1 % ring]
            hh = 0.5 * h
            if m == 0:
                a0, a1, a2, a3 = y0 + hh * k1[0], y1 + hh * k1[1], y2 + hh * k1[2], y3 + hh * k1[3]
                k2 = _rhs(a0, a1, a2, a3, a0, a1, p, coef, sat)
                a0, a1, a2, a3 = y0 + hh * k2[0], y1 + hh * k2[1], y2 + hh * k2[2], y3 + hh * k2[3]
                k3 = _rhs(a0, a1, a2, a3, a0, a1, p, coef, sat)
                a0, a1, a2, a3 = y0 + h * k3[0], y1 + h * k3[1], y2 + h * k3[2], y3 + h * k3[3]
                k4 = _rhs(a0, a1, a2, a3, a0, a1, p, coef, sat)
            else:
                a0, a1, a2, a3 = y0 + hh * k1[0], y1 + hh * k1[1], y2 + hh * k1[2], y3 + hh * k1[3]
                k2 = _rhs(a0, a1, a2, a3, dhi, dha, p, coef, sat)
                a0, a1, a2, a3 = y0 + hh * k2[0], y1 + hh * k2[1], y2 + hh * k2[2], y3 + hh * k2[3]
                k3 = _rhs(a0, a1, a2, a3, dhi, dha, p, coef, sat)
                a0, a1, a2, a3 = y0 + h * k3[0], y1 + h * k3[1], y2 + h * k3[2], y3 + h * k3[3]
                k4 = _rhs(a0, a1, a2, a3, d1i, d1a, p, coef, sat)
            h6 = h / 6.0
            z0 = y0 + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            z1 = y1 + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            z2 = y2 + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            z3 = y3 + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            if not (
                math.isfinite(z0) and math.isfinite(z1) and math.isfinite(z2) and math.isfinite(z3)
            ):
                st = 3
            elif abs(p[6] - z0) > bound or abs(p[7] - z1) > bound:
                st = 1
            elif z0 <= inc_lo or z0 >= inc_hi:
                st = 2
            if st != 0:
                break
            # derivative at the new grid point (the next step's first stage)
            if m == 0:
                q = _rhs(z0, z1, z2, z3, z0, z1, p, coef, sat)
            else:
                j = nn + 1 - m
                if j <= 0:
                    q = _rhs(z0, z1, z2, z3, th0_i, th0_a, p, coef, sat)
                else:
                    q = _rhs(z0, z1, z2, z3, yb_i[j % ring], yb_a[j % ring], p, coef, sat)
            w = (nn + 1) % ring
            yb_i[w], yb_a[w], fb_i[w], fb_a[w] = z0, z1, q[0], q[1]
            t0 = nn * h
            t1 = t0 + h
            while k_out < n_t and t_out[k_out] <= t1 + 1e-9 * h:
                to = t_out[k_out]
                sf = min((to - t0) / h, 1.0)
                out[0, s, k_out] = _herm(y0, z0, k1[0], q[0], h, sf)
                out[1, s, k_out] = _herm(y1, z1, k1[1], q[1], h, sf)
                out[2, s, k_out] = _herm(y2, z2, k1[2], q[2], h, sf)
                out[3, s, k_out] = _herm(y3, z3, k1[3], q[3], h, sf)
                if m == 0:
                    out[4, s, k_out] = out[0, s, k_out]
                    out[5, s, k_out] = out[1, s, k_out]
                else:
                    sd = to - tau
                    if sd <= 0.0:
                        out[4, s, k_out], out[5, s, k_out] = th0_i, th0_a
                    else:
                        jd = min(int(sd / h), nn)
                        sj = min((sd - jd * h) / h, 1.0)
                        r0, r1 = jd % ring, (jd + 1) % ring
                        out[4, s, k_out] = _herm(yb_i[r0], yb_i[r1], fb_i[r0], fb_i[r1], h, sj)
                        out[5, s, k_out] = _herm(yb_a[r0], yb_a[r1], fb_a[r0], fb_a[r1], h, sj)
                _record_controls(out, s, k_out, p, coef, sat)
                k_out += 1
            y0, y1, y2, y3, k1 = z0, z1, z2, z3, q
        status[s] = st


def simulate_lfm(batch: Batch, options: SimOptions) -> SimResult:
    """Simulate every sample of ``batch`` with the LFM.

    Parameters
    ----------
    batch : Batch
        Per-sample parameters, each of shape ``(n,)``, internal units (m, rad, min).
    options : SimOptions
        Controller, compensator order, saturation, initial integrators, horizon, output step,
        divergence bound and inclination limit.

    Returns
    -------
    SimResult
        ``inc``, ``azi``, ``u_inc``, ``u_azi``, ``duty``, ``toolface``: shape ``(n, n_t)`` at
        ``options.t_out``. ``status`` per sample: DIVERGED when |r − θ| exceeded
        ``options.divergence_bound`` (rad) in either channel, SINGULAR when θ_inc left
        (min_inclination, π − min_inclination), NONFINITE on NaN/inf; outputs after that
        moment are NaN. ``extras``: ``int_inc``, ``int_azi`` (integrator states, rad·min) and
        ``inc_meas``, ``azi_meas`` (the delayed measurements, rad), all ``(n, n_t)``, and
        ``step_min`` ``(n,)``, the RK4 step used.

    Raises
    ------
    ModelError
        If the batch's initial or reference inclination lies outside the model's domain.
    """
    batch.check_domain(options.min_inclination)
    if np.any(batch.delay < 0):
        raise SpecError("delay", float(batch.delay[batch.delay < 0][0]), "a delay >= 0 min")
    t_out = options.t_out
    n, n_t = batch.n, t_out.size
    i_inc0, i_azi0 = equilibrium_integrators(batch, options)
    prm = np.column_stack(
        [
            batch.rop,
            batch.kdls,
            batch.drop,
            batch.turn,
            batch.inc0,
            batch.azi0,
            batch.inc0 + batch.step_inc,
            batch.azi0 + batch.step_azi,
            batch.kpi,
            batch.kii,
            batch.kpa,
            batch.kia,
            i_inc0,
            i_azi0,
        ]
    )
    if options.controller == "bpi":
        coef = np.array([float(c) for c in sec_coefficients(options.compensator_terms)])
    else:
        coef = np.ones(1)
    h, m = _grid(batch, options)
    out = np.full((10, n, n_t), np.nan)
    status = np.zeros(n, dtype=np.int8)
    _kernel(
        prm,
        h,
        m,
        coef,
        bool(options.saturate),
        t_out,
        float(options.divergence_bound),
        float(options.min_inclination),
        float(math.pi - options.min_inclination),
        out,
        status,
    )
    return SimResult(
        t=t_out,
        inc=out[0],
        azi=out[1],
        ref_inc=prm[:, 6].copy(),
        ref_azi=prm[:, 7].copy(),
        u_inc=out[6],
        u_azi=out[7],
        duty=out[8],
        toolface=out[9],
        status=status,
        extras={
            "int_inc": out[2],
            "int_azi": out[3],
            "inc_meas": out[4],
            "azi_meas": out[5],
            "step_min": h,
        },
    )


#: the invariance study's initial inclinations (SPEC §5): π/18, π/9, π/6, π/3, π/2
INVARIANCE_INC0_RAD = (math.pi / 18, math.pi / 9, math.pi / 6, math.pi / 3, math.pi / 2)


def invariance_study(
    options: SimOptions, *, inc0: tuple[float, ...] = INVARIANCE_INC0_RAD, **overrides: float
) -> SimResult:
    """The same set-point step started at each ``inc0`` (rad); other fields from Table 3
    unless overridden (any :class:`Batch` field, scalar). One sample per inclination."""
    batch = Batch.from_scalars(len(inc0), inc0=np.asarray(inc0, float), **overrides)
    return simulate_lfm(batch, options)


def azimuth_spread(result: SimResult) -> float:
    """max_t (max − min over samples) of the azimuth response normalised by its step.

    0 means the azimuth responses of all samples coincide (perfect invariance); a sample
    that did not finish makes it +inf.
    """
    if not np.all(result.success):
        return math.inf
    step = result.ref_azi - result.azi[:, 0]
    y = (result.azi - result.azi[:, :1]) / np.where(step != 0, step, 1.0)[:, None]
    return float(np.max(y.max(axis=0) - y.min(axis=0)))
