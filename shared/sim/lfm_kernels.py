"""The numba kernel of the low-fidelity simulator (see :mod:`bpicert.shared.sim.lfm` for the
method): RK4 on the delay grid, and with saturation the loop's Filippov solution with located
regime switches. One sample after another, internal units (rad, min).

Speed (the "Kernel structure" section of the lfm module docstring): no array enters an inlined
helper of the hot loop, since numba reference-counts every array bound to an inlined
function's argument with an atomic NRT_incref/NRT_decref call pair that its pruning pass cannot
remove across the helper's branches and loops (measured: a quarter of the kernel's time). The
per-sample parameters travel as a tuple, the compensator's coefficients are the global
constant :data:`_SEC`, and a grid step whose history holds no switch node (the rule) is
integrated in the kernel's body; the rest goes to :func:`_general_step`, not inlined.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from bpicert.shared.model.series import sec_coefficients

__all__ = ["kernel", "MAX_COMPENSATOR_TERMS"]

#: the most BPI compensator terms the kernel knows (SimOptions allows 1..30)
MAX_COMPENSATOR_TERMS = 30
#: s_0, s_1, … of the truncated secant series; a global array is a compile-time constant for
#: numba (no reference counting); the PI law is the series cut after s_0 = 1
_SEC = np.array([float(c) for c in sec_coefficients(MAX_COMPENSATOR_TERMS)])

#: switch nodes stored per grid step (more are integrated through, slightly less accurately)
_NSUB = 8
#: a switch at t is a breakpoint again at t + τ, t + 2τ, … (one order smoother each time):
#: the steps there are split at it this many times
_GEN_MAX = 3
#: switches handled per grid step (guards against an accumulation of switches)
_MAX_EVENTS = 16
_BISECT = 50
#: hysteresis of the D = 1 switch: when D is held exactly at 1 (all channels frozen while the
#: measurement is still constant, t < τ), rounding would otherwise flip below/above forever
_D_BAND = 1e-12
#: "no delayed measurement" (nodelay: the measurement is the state)
_NO_MEAS = (0.0, 0.0, 0.0, 0.0)


@numba.njit(cache=True, inline="always")
def _meas(mi, ma, p, nc):
    """The measurement's part of the law: (e_i, e_a, K_b, P'(β²), β), K_b = 1/P(β²) with P
    the first ``nc`` terms of the secant series, β = π/2 − θ_meas,inc."""
    beta = 0.5 * math.pi - mi
    b2 = beta * beta
    poly = 0.0
    dpoly = 0.0
    for k in range(nc - 1, -1, -1):
        dpoly = dpoly * b2 + poly
        poly = poly * b2 + _SEC[k]
    return p[6] - mi, p[7] - ma, 1.0 / poly, dpoly, beta


@numba.njit(cache=True, inline="always")
def _controls(mm, ii, ia, p, sat):
    """(U_inc, U_azi, D), clipped to D ≤ 1 if ``sat``, from the measurement pieces ``mm``
    (:func:`_meas`) and the integrators: the law of
    :func:`bpicert.shared.sim.controllers.control_law` (for the recorded outputs)."""
    ui = p[8] * mm[0] + p[9] * ii
    ua = (p[10] * mm[1] + p[11] * ia) * mm[2]
    d = math.sqrt(ui * ui + ua * ua)
    if sat and d > 1.0:
        ui /= d
        ua /= d
        d = math.sqrt(ui * ui + ua * ua)
    return ui, ua, d


@numba.njit(cache=True, inline="always")
def _slide_rates(e_i, e_a, ui, ua, ut, kb, dpoly, beta, dmi, dma, fi, fa, p):
    """(r₀, r₁): ½ d(D²)/dt with the freezing channels frozen / integrating
    (:func:`bpicert.shared.sim.controllers.sliding_integrator_scale`)."""
    dkb = dpoly * 2.0 * beta * dmi * kb * kb
    a_i = -p[8] * dmi
    a_a = dkb * ut - kb * p[10] * dma
    g_i = p[9] * e_i
    g_a = kb * p[11] * e_a
    r1 = ui * (a_i + g_i) + ua * (a_a + g_a)
    r0 = r1
    if fi:
        r0 -= ui * g_i
    if fa:
        r0 -= ua * g_a
    return r0, r1


@numba.njit(cache=True, inline="always")
def _eval(mode, fi, fa, y0, y1, y2, y3, mm, dmi, dma, nodelay, p):
    """Right-hand side in regime ``mode`` (−1 no saturation, 0 below D = 1, 1 above,
    2 sliding on it) with the freeze flags, and the switching quantities:
    (θ̇_i, θ̇_a, İ_i, İ_a, D, e_i U_i, e_a U_a, σ). ``mm``: :func:`_meas` of the measurement,
    (dmi, dma) its rate (sliding only; ``nodelay``: the measurement is the state).
    Each regime's right-hand side is smooth (its extension past the switch is used inside
    a step that is then cut at the switch). The switching quantities of a stage whose
    values are not used cost nothing: the inlined code drops them."""
    e_i, e_a, kb, dpoly, beta = mm
    ui = p[8] * e_i + p[9] * y2
    ut = p[10] * e_a + p[11] * y3
    ua = ut * kb
    d, p_i, p_a = 1.0, 0.0, 0.0
    if mode >= 0:
        d = math.sqrt(ui * ui + ua * ua)
        p_i = e_i * ui
        p_a = e_a * ua
    ci, ca = ui, ua
    if mode > 0:
        ci, ca = ui / d, ua / d
    rop = p[0]
    f0 = rop * (p[1] * ci - p[2] * math.sin(y0))
    f1 = rop * (p[1] * ca - p[3]) / math.sin(y0)
    f2, f3, sig = e_i, e_a, 1.0
    if mode == 1:
        if fi:
            f2 = 0.0
        if fa:
            f3 = 0.0
    elif mode == 2:
        if nodelay:
            dmi, dma = f0, f1
        r0, r1 = _slide_rates(e_i, e_a, ui, ua, ut, kb, dpoly, beta, dmi, dma, fi, fa, p)
        den = r1 - r0
        sig = -r0 / den if den != 0.0 else 0.0
        if fi:
            f2 = sig * e_i
        if fa:
            f3 = sig * e_a
    return f0, f1, f2, f3, d, p_i, p_a, sig


@numba.njit(cache=True, inline="always")
def _rk4(mode, fi, fa, y, k1, hs, mh, mb, nodelay, p, nc):
    """One RK4 step of length ``hs`` from ``y`` (first stage ``k1``), the delayed measurement
    (θ_i, θ_a, θ̇_i, θ̇_a) being ``mh`` at the midpoint and ``mb`` at the end (unused if
    ``nodelay``); returns the end state, :func:`_eval` there and at the midpoint stage."""
    hh = 0.5 * hs
    zero = (0.0, 0.0, 0.0, 0.0, 0.0)
    mm_h, mm_b = zero, zero
    if not nodelay:
        # two distinct measurements per step: the k2/k3 stages share one, k4 and the end
        mm_h = _meas(mh[0], mh[1], p, nc)
        mm_b = _meas(mb[0], mb[1], p, nc)
    a0, a1, a2, a3 = y[0] + hh * k1[0], y[1] + hh * k1[1], y[2] + hh * k1[2], y[3] + hh * k1[3]
    if nodelay:
        mm_h = _meas(a0, a1, p, nc)
    k2 = _eval(mode, fi, fa, a0, a1, a2, a3, mm_h, mh[2], mh[3], nodelay, p)
    a0, a1, a2, a3 = y[0] + hh * k2[0], y[1] + hh * k2[1], y[2] + hh * k2[2], y[3] + hh * k2[3]
    if nodelay:
        mm_h = _meas(a0, a1, p, nc)
    k3 = _eval(mode, fi, fa, a0, a1, a2, a3, mm_h, mh[2], mh[3], nodelay, p)
    a0, a1, a2, a3 = y[0] + hs * k3[0], y[1] + hs * k3[1], y[2] + hs * k3[2], y[3] + hs * k3[3]
    if nodelay:
        mm_b = _meas(a0, a1, p, nc)
    k4 = _eval(mode, fi, fa, a0, a1, a2, a3, mm_b, mb[2], mb[3], nodelay, p)
    h6 = hs / 6.0
    z = (
        y[0] + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
        y[1] + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
        y[2] + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
        y[3] + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]),
    )
    if nodelay:
        mm_b = _meas(z[0], z[1], p, nc)
    q = _eval(mode, fi, fa, z[0], z[1], z[2], z[3], mm_b, mb[2], mb[3], nodelay, p)
    return z, q, k2


@numba.njit(cache=True, inline="always")
def _violated(mode, fi, fa, q):
    """Which switch the quantities ``q`` of :func:`_eval` show (−1: none). Priority: σ leaving
    [0, 1], then D crossing 1, then a freeze flag changing."""
    if mode == 2:
        if q[7] > 1.0:
            return 4
        if q[7] < 0.0:
            return 3
    elif mode == 0:
        return 0 if q[4] > 1.0 + _D_BAND else -1
    elif q[4] < 1.0 - _D_BAND:
        return 0
    if (q[5] > 0.0) != fi:
        return 1
    if (q[6] > 0.0) != fa:
        return 2
    return -1


@numba.njit(cache=True, inline="always")
def _classify(kind, mode, fi, fa, z, mr, nodelay, p, nc):
    """(mode, fi, fa) after the switch ``kind`` (:func:`_violated`) at the state ``z``, the
    delayed measurement and its rate being ``mr``."""
    if kind == 4:
        return 0, False, False
    if kind == 3:
        return 1, fi, fa
    e_i, e_a, kb, dpoly, beta = _meas(mr[0], mr[1], p, nc)
    ui = p[8] * e_i + p[9] * z[2]
    ut = p[10] * e_a + p[11] * z[3]
    ua = ut * kb
    nfi = (not fi) if kind == 1 else (e_i * ui > 0.0)
    nfa = (not fa) if kind == 2 else (e_a * ua > 0.0)
    if mode == 1 and kind != 0:
        return 1, nfi, nfa
    dmi, dma = mr[2], mr[3]
    if nodelay:
        d = max(math.sqrt(ui * ui + ua * ua), 1.0)
        dmi = p[0] * (p[1] * ui / d - p[2] * math.sin(z[0]))
        dma = p[0] * (p[1] * ua / d - p[3]) / math.sin(z[0])
    r0, r1 = _slide_rates(e_i, e_a, ui, ua, ut, kb, dpoly, beta, dmi, dma, nfi, nfa, p)
    if (nfi or nfa) and r0 < 0.0 < r1:
        return 2, nfi, nfa
    if kind == 0:
        if mode == 0:
            return 1, nfi, nfa
        return 0, False, False
    if r1 > 0.0:
        return 1, nfi, nfa
    return 0, False, False


@numba.njit(cache=True, inline="always")
def _herm(y0, y1, f0, f1, h, s):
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
def _dherm(y0, y1, f0, f1, h, s):
    """d/dt of :func:`_herm` (exact to O(h⁴) at the midpoint s = ½, where RK4 stages sit)."""
    s2 = s * s
    return (
        (6 * s2 - 6 * s) * y0 / h
        + (3 * s2 - 4 * s + 1) * f0
        + (-6 * s2 + 6 * s) * y1 / h
        + (3 * s2 - 2 * s) * f1
    )


@numba.njit(cache=True, inline="always")
def _hist(j, s, h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, rate):
    """(θ_i, θ_a, θ̇_i, θ̇_a) at fraction s of grid step j: the cubic Hermite of the smooth
    piece (between grid points and switch nodes) containing it; θ(0) before t = 0. The rates
    only if ``rate`` (else 0). Takes arrays: for :func:`_general_step` and
    :func:`_hist_nodes`, not the hot loop."""
    if j < 0:
        return th0[0], th0[1], 0.0, 0.0
    ring = sn_cnt.size  # the sample's ring length (gy, gf may be longer)
    r = j % ring
    r1 = (j + 1) % ring
    s0 = 0.0
    a_i, a_a, fa_i, fa_a = gy[0, r], gy[1, r], gf[0, r], gf[1, r]
    s1 = 1.0
    b_i, b_a, fb_i, fb_a = gy[0, r1], gy[1, r1], gf[0, r1], gf[1, r1]
    for k in range(sn_cnt[r]):
        if s >= sn_s[r, k]:
            s0 = sn_s[r, k]
            a_i, a_a, fa_i, fa_a = sn_y[0, r, k], sn_y[1, r, k], sn_f[0, r, k], sn_f[1, r, k]
        else:
            s1 = sn_s[r, k]
            b_i, b_a, fb_i, fb_a = sn_y[0, r, k], sn_y[1, r, k], sn_f[0, r, k], sn_f[1, r, k]
            break
    length = (s1 - s0) * h
    w = min(max((s - s0) / (s1 - s0), 0.0), 1.0)
    d_i, d_a = 0.0, 0.0
    if rate:
        d_i = _dherm(a_i, b_i, fa_i, fb_i, length, w)
        d_a = _dherm(a_a, b_a, fa_a, fb_a, length, w)
    return (
        _herm(a_i, b_i, fa_i, fb_i, length, w),
        _herm(a_a, b_a, fa_a, fb_a, length, w),
        d_i,
        d_a,
    )


@numba.njit(cache=True)
def _hist_nodes(j, s, h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f):
    """:func:`_hist` without rates, as a call: the hot loop's outputs use it only when the
    history step holds switch nodes."""
    return _hist(j, s, h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, False)


@numba.njit(cache=True, inline="always")
def _output(y, z, k1, q, hs, sf, mi, ma, nodelay, p, nc, sat):
    """The recorded values at fraction ``sf`` of an accepted (sub)step of length ``hs``:
    θ_inc, θ_azi, ∫e_inc, ∫e_azi (cubic Hermite of the step), the measurement (mi, ma; the
    state if ``nodelay``), U_inc, U_azi, D, U_tf."""
    c0 = _herm(y[0], z[0], k1[0], q[0], hs, sf)
    c1 = _herm(y[1], z[1], k1[1], q[1], hs, sf)
    c2 = _herm(y[2], z[2], k1[2], q[2], hs, sf)
    c3 = _herm(y[3], z[3], k1[3], q[3], hs, sf)
    if nodelay:
        mi, ma = c0, c1
    ui, ua, d = _controls(_meas(mi, ma, p, nc), c2, c3, p, sat)
    return c0, c1, c2, c3, mi, ma, ui, ua, d, math.atan2(ua, ui)


@numba.njit(cache=True, inline="always")
def _status(z, p, bound, inc_lo, inc_hi):
    """0 OK, 1 diverged (|r − θ| > bound), 2 singular (θ_inc out of the domain), 3 NaN/inf."""
    if not (
        math.isfinite(z[0]) and math.isfinite(z[1]) and math.isfinite(z[2]) and math.isfinite(z[3])
    ):
        return 3
    if abs(p[6] - z[0]) > bound or abs(p[7] - z[1]) > bound:
        return 1
    if z[0] <= inc_lo or z[0] >= inc_hi:
        return 2
    return 0


@numba.njit(cache=True)
def _locate(mode, fi, fa, kind, hi, y, z, k1, q, sa, sb, h, j, nodelay, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, p, nc):  # noqa: E501
    """Locate the switch of a trial step on its cubic Hermite interpolant by bisection in the
    step fraction (0, ``hi``]; returns (fraction, kind, found)."""
    hs = (sb - sa) * h
    lo = 0.0
    found = hi == 1.0  # the end is violated; the midpoint stage only hints
    for _ in range(_BISECT):
        w = 0.5 * (lo + hi)
        c0 = _herm(y[0], z[0], k1[0], q[0], hs, w)
        c1 = _herm(y[1], z[1], k1[1], q[1], hs, w)
        c2 = _herm(y[2], z[2], k1[2], q[2], hs, w)
        c3 = _herm(y[3], z[3], k1[3], q[3], hs, w)
        if nodelay:
            mw = (c0, c1, 0.0, 0.0)
        else:
            mw = _hist(
                j, sa + w * (sb - sa), h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, mode == 2
            )
        qw = _eval(
            mode, fi, fa, c0, c1, c2, c3, _meas(mw[0], mw[1], p, nc), mw[2], mw[3], nodelay, p
        )
        kw = _violated(mode, fi, fa, qw)
        if kw >= 0:
            hi = w
            kind = kw
            found = True
        else:
            lo = w
    return hi, kind, found


@numba.njit(cache=True)
def _general_step(mode, fi, fa, y, k1, nn, m, h, p, nc, sat, th0, gy, gf, sn_cnt, sn_s, sn_gen, sn_y, sn_f, out, s, k_out, t_out, bound, inc_lo, inc_hi):  # noqa: E501
    """Grid step ``nn`` in pieces: split at the breakpoints carried from one delay back, and
    at every switch located inside it (which then become switch nodes of this step's
    history). Returns (y, k1, mode, fi, fa, status, switches located, per-step limit hit,
    k_out) at the step's end; writes the outputs inside it."""
    n_t = t_out.size
    nodelay = m == 0
    tau = m * h
    slot = nn % sn_cnt.size
    j = nn - m
    jr = j % sn_cnt.size
    n_hist = sn_cnt[jr] if (m > 0 and j >= 0) else 0
    # the first stage is evaluated anew where the regime changed, and at t = τ when sliding:
    # the measurement's rate θ̂̇ jumps there (from 0 to θ̇(0)) and σ needs it from the right
    fresh = mode == 2 and m > 0 and j == 0
    ip = 0
    n_ev = 0
    n_sw = 0
    limit_hit = False
    st = 0
    sa = 0.0
    t0 = nn * h
    while True:
        if fresh:
            mr = (y[0], y[1], 0.0, 0.0)
            if not nodelay:
                mr = _hist(j, sa, h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, mode == 2)
            mm = _meas(mr[0], mr[1], p, nc)
            k1 = _eval(mode, fi, fa, y[0], y[1], y[2], y[3], mm, mr[2], mr[3], nodelay, p)
            fresh = False
        if sa >= 1.0:
            break
        # the next breakpoint carried over from one delay back
        sb = 1.0
        gen_b = -1
        while ip < n_hist and (sn_s[jr, ip] <= sa or sn_gen[jr, ip] >= _GEN_MAX):
            ip += 1
        if ip < n_hist:
            sb = sn_s[jr, ip]
            gen_b = sn_gen[jr, ip] + 1
        rate = mode == 2
        # a trial step to sb; if it shows a switch, the step again up to the located switch
        kind = -1
        se = sb
        for attempt in range(2):
            mh, mb = _NO_MEAS, _NO_MEAS
            if not nodelay:
                mh = _hist(j, 0.5 * (sa + se), h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, rate)
                mb = _hist(j, se, h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, rate)
            z, q, qm = _rk4(mode, fi, fa, y, k1, (se - sa) * h, mh, mb, nodelay, p, nc)
            if attempt == 1 or not sat or n_ev >= _MAX_EVENTS:
                break
            hi = 1.0
            kind = _violated(mode, fi, fa, q)
            if kind < 0:
                # a switch and back within the step shows at the midpoint stage
                kind = _violated(mode, fi, fa, qm)
                hi = 0.5
            if kind < 0:
                break
            hi, kind, found = _locate(
                mode, fi, fa, kind, hi, y, z, k1, q, sa, sb, h, j, nodelay, th0,
                gy, gf, sn_cnt, sn_s, sn_y, sn_f, p, nc,
            )  # fmt: skip
            if not found:
                kind = -1  # only the midpoint hinted, and bisection found nothing
                break
            se = sa + hi * (sb - sa)
        new_mode, nfi, nfa = mode, fi, fa
        if kind >= 0:
            mr = (z[0], z[1], 0.0, 0.0)
            if not nodelay:
                mr = _hist(j, se, h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, True)
            new_mode, nfi, nfa = _classify(kind, mode, fi, fa, z, mr, nodelay, p, nc)
            n_ev += 1
            n_sw += 1
            limit_hit = limit_hit or n_ev >= _MAX_EVENTS
            sb = se
            gen_b = 0
        st = _status(z, p, bound, inc_lo, inc_hi)
        if st != 0:
            break
        # outputs inside the accepted piece [sa, sb] of the step
        ta = t0 + sa * h
        hs = (sb - sa) * h
        tb = t0 + sb * h + (1e-9 * h if sb >= 1.0 else 0.0)
        while hs > 0.0 and k_out < n_t and t_out[k_out] <= tb:
            to = t_out[k_out]
            sf = min(max((to - ta) / hs, 0.0), 1.0)
            mi, ma = th0
            if not nodelay:
                sd = to - tau
                if sd > 0.0:
                    jd = min(int(sd / h), j)
                    sj = min((sd - jd * h) / h, 1.0)
                    md = _hist(jd, sj, h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, False)
                    mi, ma = md[0], md[1]
            v = _output(y, z, k1, q, hs, sf, mi, ma, nodelay, p, nc, sat)
            for c in range(10):
                out[c, s, k_out] = v[c]
            k_out += 1
        # a switch or carried breakpoint inside the step becomes a node of the history
        if gen_b >= 0 and 1e-12 < sb - sa and sb < 1.0 - 1e-12:
            c = sn_cnt[slot]
            if c < _NSUB:
                sn_s[slot, c] = sb
                sn_gen[slot, c] = gen_b
                sn_y[0, slot, c], sn_y[1, slot, c] = z[0], z[1]
                sn_f[0, slot, c], sn_f[1, slot, c] = q[0], q[1]
                sn_cnt[slot] = c + 1
        y = z
        k1 = q
        if new_mode != mode or nfi != fi or nfa != fa:
            mode, fi, fa = new_mode, nfi, nfa
            fresh = True
        sa = sb
    return y, k1, mode, fi, fa, st, n_sw, limit_hit, k_out


@numba.njit(cache=True)
def kernel(prm, h_arr, m_arr, nc, sat, t_out, bound, inc_lo, inc_hi, out, status, switches):
    """Integrate every sample.

    ``prm`` (n, 14): V_rop, K_dls, α, V_tr, θ_inc(0), θ_azi(0), r_inc, r_azi, k_pi, k_ii,
    k_pa, k_ia, ∫e_inc(0), ∫e_azi(0); ``h_arr`` (n,) the grid step, ``m_arr`` (n,) the delay
    in steps (0: none); ``nc`` the compensator's terms (1 for PI); ``sat`` saturation.
    ``out`` (10, n, n_t) receives θ_inc, θ_azi, ∫e_inc, ∫e_azi, θ_meas,inc, θ_meas,azi,
    U_inc, U_azi, D, U_tf at ``t_out`` (every entry is written: NaN after a stop);
    ``status`` (n,) the sample's status; ``switches`` (n,) the located regime switches
    (negative: the per-step limit was hit).
    """
    n = prm.shape[0]
    n_t = t_out.size
    horizon = t_out[n_t - 1]
    ring_max = 2 + (np.max(m_arr) if n > 0 else 0)
    # the history (grid values and rates, switch nodes), reused by every sample
    gy = np.empty((2, ring_max))
    gf = np.empty((2, ring_max))
    sn_s = np.empty((ring_max, _NSUB))
    sn_gen = np.zeros((ring_max, _NSUB), dtype=np.int64)
    sn_y = np.empty((2, ring_max, _NSUB))
    sn_f = np.empty((2, ring_max, _NSUB))
    for s in range(n):
        p = (
            prm[s, 0], prm[s, 1], prm[s, 2], prm[s, 3], prm[s, 4], prm[s, 5], prm[s, 6],
            prm[s, 7], prm[s, 8], prm[s, 9], prm[s, 10], prm[s, 11], prm[s, 12], prm[s, 13],
        )  # fmt: skip
        h = h_arr[s]
        m = m_arr[s]
        nodelay = m == 0
        ring = m + 2
        # switch nodes per grid step of the history; its size is the ring length (_hist)
        sn_cnt = np.zeros(ring, dtype=np.int64)
        th0 = (p[4], p[5])
        y = (p[4], p[5], p[12], p[13])
        mm0 = _meas(p[4], p[5], p, nc)
        mode, fi, fa = -1, False, False
        if sat:
            mode = 0
            q0 = _eval(0, False, False, y[0], y[1], y[2], y[3], mm0, 0.0, 0.0, nodelay, p)
            if q0[4] > 1.0:
                mode, fi, fa = 1, q0[5] > 0.0, q0[6] > 0.0
        k1 = _eval(mode, fi, fa, y[0], y[1], y[2], y[3], mm0, 0.0, 0.0, nodelay, p)
        gy[0, 0], gy[1, 0], gf[0, 0], gf[1, 0] = y[0], y[1], k1[0], k1[1]
        v = _output(y, y, k1, k1, h, 0.0, p[4], p[5], False, p, nc, sat)
        for c in range(10):
            out[c, s, 0] = v[c]
        k_out = np.int64(1)  # not a literal: _general_step is compiled for one type
        n_steps = int(math.ceil(horizon / h - 1e-9))
        st = 0
        n_sw = 0
        limit_hit = False
        tau = m * h
        slot = ring - 1  # nn % ring, kept without a division
        for nn in range(n_steps):
            slot = slot + 1 if slot + 1 < ring else 0
            sn_cnt[slot] = 0
            j = nn - m
            # ring slots of grid points j, j + 1 and nn + 1: j ≡ nn + 2 (mod m + 2)
            jr = slot + 2 - ring if slot + 2 >= ring else slot + 2
            r1 = jr + 1 if jr + 1 < ring else 0
            w = slot + 1 if slot + 1 < ring else 0
            general = False
            if not nodelay and j >= 0:
                general = sn_cnt[jr] > 0 or (mode == 2 and j == 0)
            if not general:
                # the rule: one RK4 step over the grid step, the delayed measurement being
                # the history's grid step j (no switch node in it) at its midpoint and end
                mh, mb = _NO_MEAS, _NO_MEAS
                if not nodelay:
                    if j < 0:
                        mh = (p[4], p[5], 0.0, 0.0)
                        mb = mh
                    else:
                        a_i, a_a, fa_i, fa_a = gy[0, jr], gy[1, jr], gf[0, jr], gf[1, jr]
                        b_i, b_a, fb_i, fb_a = gy[0, r1], gy[1, r1], gf[0, r1], gf[1, r1]
                        d_i, d_a, e_i, e_a = 0.0, 0.0, 0.0, 0.0
                        if mode == 2:
                            d_i = _dherm(a_i, b_i, fa_i, fb_i, h, 0.5)
                            d_a = _dherm(a_a, b_a, fa_a, fb_a, h, 0.5)
                            e_i = _dherm(a_i, b_i, fa_i, fb_i, h, 1.0)
                            e_a = _dherm(a_a, b_a, fa_a, fb_a, h, 1.0)
                        mh = (
                            _herm(a_i, b_i, fa_i, fb_i, h, 0.5),
                            _herm(a_a, b_a, fa_a, fb_a, h, 0.5),
                            d_i,
                            d_a,
                        )
                        mb = (
                            _herm(a_i, b_i, fa_i, fb_i, h, 1.0),
                            _herm(a_a, b_a, fa_a, fb_a, h, 1.0),
                            e_i,
                            e_a,
                        )
                z, q, qm = _rk4(mode, fi, fa, y, k1, h, mh, mb, nodelay, p, nc)
                if sat and (_violated(mode, fi, fa, q) >= 0 or _violated(mode, fi, fa, qm) >= 0):
                    general = True  # a switch inside: redo the step in pieces
            if general:
                y, k1, mode, fi, fa, st, dn, hit, k_out = _general_step(
                    mode, fi, fa, y, k1, nn, m, h, p, nc, sat, th0, gy, gf, sn_cnt, sn_s, sn_gen,
                    sn_y, sn_f, out, s, k_out, t_out, bound, inc_lo, inc_hi,
                )  # fmt: skip
                n_sw += dn
                limit_hit = limit_hit or hit
                if st != 0:
                    break
            else:
                st = _status(z, p, bound, inc_lo, inc_hi)
                if st != 0:
                    break
                t0 = nn * h
                tb = t0 + h + 1e-9 * h
                while k_out < n_t and t_out[k_out] <= tb:
                    to = t_out[k_out]
                    sf = min(max((to - t0) / h, 0.0), 1.0)
                    mi, ma = p[4], p[5]
                    if not nodelay:
                        sd = to - tau
                        if sd > 0.0:
                            jd = min(int(sd / h), j)
                            sj = min(max(sd - jd * h, 0.0) / h, 1.0)
                            r0 = jd % ring
                            r0b = r0 + 1 if r0 + 1 < ring else 0
                            if sn_cnt[r0] == 0:
                                mi = _herm(gy[0, r0], gy[0, r0b], gf[0, r0], gf[0, r0b], h, sj)
                                ma = _herm(gy[1, r0], gy[1, r0b], gf[1, r0], gf[1, r0b], h, sj)
                            else:
                                md = _hist_nodes(jd, sj, h, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f)
                                mi, ma = md[0], md[1]
                    v = _output(y, z, k1, q, h, sf, mi, ma, nodelay, p, nc, sat)
                    for c in range(10):
                        out[c, s, k_out] = v[c]
                    k_out += 1
                y, k1 = z, q
            gy[0, w], gy[1, w], gf[0, w], gf[1, w] = y[0], y[1], k1[0], k1[1]
        for k in range(k_out, n_t):  # after a stop (out is not pre-filled)
            for c in range(10):
                out[c, s, k] = math.nan
        status[s] = st
        switches[s] = -n_sw if limit_hit else n_sw
