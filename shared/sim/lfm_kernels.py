"""numba kernels of the low-fidelity simulator (see :mod:`bpicert.shared.sim.lfm` for the
method): the plain RK4 kernel and the switching kernel that integrates the saturated loop's
Filippov solution. One sample after another, internal units (rad, min)."""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["kernel_plain", "kernel_switching"]


@numba.njit(cache=True, inline="always")
def _controls(mi, ma, ii, ia, prm, coef, sat):
    """(U_inc, U_azi, d∫e_inc/dt, d∫e_azi/dt) from the measured attitude and the integrators:
    the law of :func:`bpicert.shared.sim.controllers.control_law` and ``integrator_rates``
    (off the sliding surface; used for the recorded outputs)."""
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
def _unclipped(mi, ma, ii, ia, prm, coef):
    """Errors, unclipped controls and the compensator pieces: (e_i, e_a, U_i, U_a, Ũ_a, K_b,
    P'(β²), β) with K_b = 1/P(β²)."""
    e_i = prm[6] - mi
    e_a = prm[7] - ma
    ui = prm[8] * e_i + prm[9] * ii
    beta = 0.5 * math.pi - mi
    b2 = beta * beta
    poly = 0.0
    dpoly = 0.0
    for k in range(coef.size - 1, -1, -1):
        dpoly = dpoly * b2 + poly
        poly = poly * b2 + coef[k]
    ut = prm[10] * e_a + prm[11] * ia
    kb = 1.0 / poly
    return e_i, e_a, ui, ut * kb, ut, kb, dpoly, beta


@numba.njit(cache=True, inline="always")
def _slide_rates(e_i, e_a, ui, ua, ut, kb, dpoly, beta, dmi, dma, fi, fa, prm):
    """(r₀, r₁): ½ d(D²)/dt with the freezing channels frozen / integrating
    (:func:`bpicert.shared.sim.controllers.sliding_integrator_scale`)."""
    dkb = dpoly * 2.0 * beta * dmi * kb * kb
    a_i = -prm[8] * dmi
    a_a = dkb * ut - kb * prm[10] * dma
    g_i = prm[9] * e_i
    g_a = kb * prm[11] * e_a
    r1 = ui * (a_i + g_i) + ua * (a_a + g_a)
    r0 = r1
    if fi:
        r0 -= ui * g_i
    if fa:
        r0 -= ua * g_a
    return r0, r1


@numba.njit(cache=True, inline="always")
def _eval(mode, fi, fa, y0, y1, y2, y3, mi, ma, dmi, dma, nodelay, prm, coef):
    """Right-hand side in regime ``mode`` (−1 no saturation, 0 below D = 1, 1 above,
    2 sliding on it) with the freeze flags, and the switching quantities:
    (θ̇_i, θ̇_a, İ_i, İ_a, D, e_i U_i, e_a U_a, σ).
    Each regime's right-hand side is smooth (its extension past the switch is used inside
    a step that is then cut at the switch). ``nodelay``: the measurement is the state."""
    e_i, e_a, ui, ua, ut, kb, dpoly, beta = _unclipped(mi, ma, y2, y3, prm, coef)
    d, p_i, p_a = 1.0, 0.0, 0.0
    if mode >= 0:
        d = math.sqrt(ui * ui + ua * ua)
        p_i = e_i * ui
        p_a = e_a * ua
    ci, ca = ui, ua
    if mode > 0:
        ci, ca = ui / d, ua / d
    rop = prm[0]
    f0 = rop * (prm[1] * ci - prm[2] * math.sin(y0))
    f1 = rop * (prm[1] * ca - prm[3]) / math.sin(y0)
    f2, f3, sig = e_i, e_a, 1.0
    if mode == 1:
        if fi:
            f2 = 0.0
        if fa:
            f3 = 0.0
    elif mode == 2:
        if nodelay:
            dmi, dma = f0, f1
        r0, r1 = _slide_rates(e_i, e_a, ui, ua, ut, kb, dpoly, beta, dmi, dma, fi, fa, prm)
        den = r1 - r0
        sig = -r0 / den if den != 0.0 else 0.0
        if fi:
            f2 = sig * e_i
        if fa:
            f3 = sig * e_a
    return f0, f1, f2, f3, d, p_i, p_a, sig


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
def _classify(kind, mode, fi, fa, z, mi, ma, dmi, dma, nodelay, prm, coef):
    """(mode, fi, fa) after the switch ``kind`` (:func:`_violated`) at the state ``z``."""
    if kind == 4:
        return 0, False, False
    if kind == 3:
        return 1, fi, fa
    e_i, e_a, ui, ua, ut, kb, dpoly, beta = _unclipped(mi, ma, z[2], z[3], prm, coef)
    nfi = (not fi) if kind == 1 else (e_i * ui > 0.0)
    nfa = (not fa) if kind == 2 else (e_a * ua > 0.0)
    if mode == 1 and kind != 0:
        return 1, nfi, nfa
    if nodelay:
        d = max(math.sqrt(ui * ui + ua * ua), 1.0)
        dmi = prm[0] * (prm[1] * ui / d - prm[2] * math.sin(z[0]))
        dma = prm[0] * (prm[1] * ua / d - prm[3]) / math.sin(z[0])
    r0, r1 = _slide_rates(e_i, e_a, ui, ua, ut, kb, dpoly, beta, dmi, dma, nfi, nfa, prm)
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
def _hist(j, s, h, th0_i, th0_a, gy, gf, sn_cnt, sn_s, sn_y, sn_f, rate):
    """(θ_i, θ_a, θ̇_i, θ̇_a) at fraction s of grid step j: the cubic Hermite of the smooth
    piece (between grid points and switch nodes) containing it; θ(0) before t = 0. The rates
    only if ``rate`` (else 0)."""
    if j < 0:
        return th0_i, th0_a, 0.0, 0.0
    ring = gy.shape[1]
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


@numba.njit(cache=True, inline="always")
def _record_controls(out, s, k, p, coef, sat):
    ui, ua, _, _ = _controls(out[4, s, k], out[5, s, k], out[2, s, k], out[3, s, k], p, coef, sat)
    out[6, s, k] = ui
    out[7, s, k] = ua
    out[8, s, k] = math.sqrt(ui * ui + ua * ua)
    out[9, s, k] = math.atan2(ua, ui)


@numba.njit(cache=True, inline="always")
def _substep(mode, fi, fa, y, k1, sa, sb, h, j, nodelay, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, prm, coef):  # noqa: E501
    """One RK4 step over fractions [sa, sb] of the grid step whose delayed history is grid
    step ``j``; returns the end state, :func:`_eval` there and at the midpoint stage."""
    hs = (sb - sa) * h
    hh = 0.5 * hs
    if nodelay:
        mh = (0.0, 0.0, 0.0, 0.0)
        mb = mh
    else:
        mh = _hist(
            j, 0.5 * (sa + sb), h, th0[0], th0[1], gy, gf, sn_cnt, sn_s, sn_y, sn_f, mode == 2,
        )  # fmt: skip
        mb = _hist(j, sb, h, th0[0], th0[1], gy, gf, sn_cnt, sn_s, sn_y, sn_f, mode == 2)
    a0, a1, a2, a3 = y[0] + hh * k1[0], y[1] + hh * k1[1], y[2] + hh * k1[2], y[3] + hh * k1[3]
    if nodelay:
        mh = (a0, a1, 0.0, 0.0)
    k2 = _eval(mode, fi, fa, a0, a1, a2, a3, mh[0], mh[1], mh[2], mh[3], nodelay, prm, coef)
    a0, a1, a2, a3 = y[0] + hh * k2[0], y[1] + hh * k2[1], y[2] + hh * k2[2], y[3] + hh * k2[3]
    if nodelay:
        mh = (a0, a1, 0.0, 0.0)
    k3 = _eval(mode, fi, fa, a0, a1, a2, a3, mh[0], mh[1], mh[2], mh[3], nodelay, prm, coef)
    a0, a1, a2, a3 = y[0] + hs * k3[0], y[1] + hs * k3[1], y[2] + hs * k3[2], y[3] + hs * k3[3]
    if nodelay:
        mb = (a0, a1, 0.0, 0.0)
    k4 = _eval(mode, fi, fa, a0, a1, a2, a3, mb[0], mb[1], mb[2], mb[3], nodelay, prm, coef)
    h6 = hs / 6.0
    z = (
        y[0] + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
        y[1] + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
        y[2] + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
        y[3] + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]),
    )
    if nodelay:
        mb = (z[0], z[1], 0.0, 0.0)
    q = _eval(mode, fi, fa, z[0], z[1], z[2], z[3], mb[0], mb[1], mb[2], mb[3], nodelay, prm, coef)
    return z, q, k2


@numba.njit(cache=True)
def _locate(mode, fi, fa, kind, hi, y, z, k1, q, sa, sb, h, j, nodelay, th0, gy, gf, sn_cnt, sn_s, sn_y, sn_f, p, coef):  # noqa: E501
    """Locate the switch of a trial step on its cubic Hermite interpolant by bisection in the
    step fraction (0, ``hi``]; returns (fraction, kind, found). A separate, not inlined
    function: switches are rare and the hot loop stays small."""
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
                j, sa + w * (sb - sa), h, th0[0], th0[1], gy, gf, sn_cnt, sn_s, sn_y, sn_f,
                mode == 2,
            )  # fmt: skip
        qw = _eval(mode, fi, fa, c0, c1, c2, c3, mw[0], mw[1], mw[2], mw[3], nodelay, p, coef)
        kw = _violated(mode, fi, fa, qw)
        if kw >= 0:
            hi = w
            kind = kw
            found = True
        else:
            lo = w
    return hi, kind, found


@numba.njit(cache=True)
def kernel_switching(prm, h_arr, m_arr, coef, sat, t_out, bound, inc_lo, inc_hi, out, status, switches):  # noqa: E501
    """Integrate every sample; ``out`` (10, n, n_t) receives θ_inc, θ_azi, ∫e_inc, ∫e_azi,
    θ_meas,inc, θ_meas,azi, U_inc, U_azi, D, U_tf at ``t_out`` (pre-filled with NaN);
    ``switches`` (n,) the located regime switches (negative: the per-step limit was hit)."""
    n = prm.shape[0]
    n_t = t_out.size
    horizon = t_out[n_t - 1]
    for s in range(n):
        p = prm[s]
        h = h_arr[s]
        m = m_arr[s]
        nodelay = m == 0
        ring = m + 2
        gy = np.empty((2, ring))
        gf = np.empty((2, ring))
        sn_cnt = np.zeros(ring, dtype=np.int64)
        sn_s = np.empty((ring, _NSUB))
        sn_gen = np.zeros((ring, _NSUB), dtype=np.int64)
        sn_y = np.empty((2, ring, _NSUB))
        sn_f = np.empty((2, ring, _NSUB))
        th0 = (p[4], p[5])
        tau = m * h
        y = (p[4], p[5], p[12], p[13])
        mode, fi, fa = -1, False, False
        if sat:
            mode = 0
            q0 = _eval(
                0, False, False, y[0], y[1], y[2], y[3], p[4], p[5], 0.0, 0.0, nodelay, p, coef
            )
            if q0[4] > 1.0:
                mode, fi, fa = 1, q0[5] > 0.0, q0[6] > 0.0
        k1 = _eval(mode, fi, fa, y[0], y[1], y[2], y[3], p[4], p[5], 0.0, 0.0, nodelay, p, coef)
        gy[0, 0], gy[1, 0], gf[0, 0], gf[1, 0] = y[0], y[1], k1[0], k1[1]
        out[0, s, 0], out[1, s, 0], out[2, s, 0], out[3, s, 0] = y
        out[4, s, 0], out[5, s, 0] = p[4], p[5]
        _record_controls(out, s, 0, p, coef, sat)
        k_out = 1
        n_steps = int(math.ceil(horizon / h - 1e-9))
        st = 0
        n_sw = 0
        limit_hit = False
        for nn in range(n_steps):
            slot = nn % ring
            sn_cnt[slot] = 0
            j = nn - m
            jr = j % ring
            n_hist = sn_cnt[jr] if (m > 0 and j >= 0) else 0
            if mode == 2 and m > 0 and j == 0:
                # θ̂̇ jumps at t = τ (from 0 to θ̇(0)): σ needs the rate from the right
                mr = _hist(0, 0.0, h, th0[0], th0[1], gy, gf, sn_cnt, sn_s, sn_y, sn_f, True)
                k1 = _eval(
                    mode, fi, fa, y[0], y[1], y[2], y[3], mr[0], mr[1], mr[2], mr[3], nodelay, p,
                    coef,
                )  # fmt: skip
            ip = 0
            n_ev = 0
            sa = 0.0
            t0 = nn * h
            while sa < 1.0:
                # the next breakpoint carried over from one delay back
                sb = 1.0
                gen_b = -1
                while ip < n_hist and (sn_s[jr, ip] <= sa or sn_gen[jr, ip] >= _GEN_MAX):
                    ip += 1
                if ip < n_hist:
                    sb = sn_s[jr, ip]
                    gen_b = sn_gen[jr, ip] + 1
                z, q, qm = _substep(
                    mode, fi, fa, y, k1, sa, sb, h, j, nodelay, th0, gy, gf, sn_cnt, sn_s, sn_y,
                    sn_f, p, coef,
                )  # fmt: skip
                kind, hi, found = -1, 1.0, False
                if sat and n_ev < _MAX_EVENTS:
                    kind = _violated(mode, fi, fa, q)
                    if kind < 0:
                        # a switch and back within the step shows at the midpoint stage
                        kind = _violated(mode, fi, fa, qm)
                        hi = 0.5
                new_mode, nfi, nfa = mode, fi, fa
                if kind >= 0:
                    hi, kind, found = _locate(
                        mode, fi, fa, kind, hi, y, z, k1, q, sa, sb, h, j, nodelay, th0,
                        gy, gf, sn_cnt, sn_s, sn_y, sn_f, p, coef,
                    )  # fmt: skip
                if kind >= 0 and found:
                    sr = sa + hi * (sb - sa)
                    z, q, _ = _substep(
                        mode, fi, fa, y, k1, sa, sr, h, j, nodelay, th0,
                        gy, gf, sn_cnt, sn_s, sn_y, sn_f, p, coef
                    )
                    if nodelay:
                        mr = (z[0], z[1], 0.0, 0.0)
                    else:
                        mr = _hist(j, sr, h, th0[0], th0[1], gy, gf, sn_cnt, sn_s, sn_y, sn_f, True)
                    new_mode, nfi, nfa = _classify(
                        kind, mode, fi, fa, z, mr[0], mr[1], mr[2], mr[3], nodelay, p, coef
                    )
                    n_ev += 1
                    n_sw += 1
                    limit_hit = limit_hit or n_ev >= _MAX_EVENTS
                    sb = sr
                    gen_b = 0
                if not (
                    math.isfinite(z[0])
                    and math.isfinite(z[1])
                    and math.isfinite(z[2])
                    and math.isfinite(z[3])
                ):
                    st = 3
                elif abs(p[6] - z[0]) > bound or abs(p[7] - z[1]) > bound:
                    st = 1
                elif z[0] <= inc_lo or z[0] >= inc_hi:
                    st = 2
                if st != 0:
                    break
                # outputs inside the accepted piece [sa, sb] of the step
                ta = t0 + sa * h
                hs = (sb - sa) * h
                tb = t0 + sb * h + (1e-9 * h if sb >= 1.0 else 0.0)
                while hs > 0.0 and k_out < n_t and t_out[k_out] <= tb:
                    to = t_out[k_out]
                    sf = min(max((to - ta) / hs, 0.0), 1.0)
                    for c in range(4):
                        out[c, s, k_out] = _herm(y[c], z[c], k1[c], q[c], hs, sf)
                    if nodelay:
                        out[4, s, k_out] = out[0, s, k_out]
                        out[5, s, k_out] = out[1, s, k_out]
                    else:
                        sd = to - tau
                        if sd <= 0.0:
                            out[4, s, k_out], out[5, s, k_out] = th0
                        else:
                            jd = min(int(sd / h), j)
                            sj = min((sd - jd * h) / h, 1.0)
                            md = _hist(
                                jd, sj, h, th0[0], th0[1], gy, gf, sn_cnt, sn_s, sn_y, sn_f, False,
                            )  # fmt: skip
                            out[4, s, k_out], out[5, s, k_out] = md[0], md[1]
                    _record_controls(out, s, k_out, p, coef, sat)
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
                if new_mode != mode or nfi != fi or nfa != fa:
                    mode, fi, fa = new_mode, nfi, nfa
                    if nodelay:
                        mr = (z[0], z[1], 0.0, 0.0)
                    else:
                        mr = _hist(
                            j, sb, h, th0[0], th0[1], gy, gf, sn_cnt, sn_s, sn_y, sn_f, mode == 2,
                        )  # fmt: skip
                    k1 = _eval(
                        mode, fi, fa, z[0], z[1], z[2], z[3], mr[0], mr[1], mr[2], mr[3], nodelay,
                        p, coef,
                    )  # fmt: skip
                else:
                    k1 = q
                sa = sb
            if st != 0:
                break
            w = (nn + 1) % ring
            gy[0, w], gy[1, w], gf[0, w], gf[1, w] = y[0], y[1], k1[0], k1[1]
        status[s] = st
        switches[s] = -n_sw if limit_hit else n_sw


@numba.njit(cache=True, inline="always")
def _rhs(th_i, th_a, ii, ia, mi, ma, prm, coef, sat):
    ui, ua, di, da = _controls(mi, ma, ii, ia, prm, coef, sat)
    rop = prm[0]
    return (
        rop * (prm[1] * ui - prm[2] * math.sin(th_i)),
        rop * (prm[1] * ua - prm[3]) / math.sin(th_i),
        di,
        da,
    )


@numba.njit(cache=True)
def kernel_plain(prm, h_arr, m_arr, coef, sat, t_out, bound, inc_lo, inc_hi, out, status):
    """The kernel without saturation (one RK4 step per grid step, no switching checks: the
    general kernel computes the same to rounding, measured 3e-15 rad, but ~2× slower).
    Integrate every sample; ``out`` (10, n, n_t) receives θ_inc, θ_azi, ∫e_inc, ∫e_azi,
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
