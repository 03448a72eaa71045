"""numba kernels of the high-fidelity simulator (see :mod:`bpicert.shared.sim.hfm` for the model).

Everything here works on one sample at a time in internal units (rad, min). The actuator
state is ``x = [e, ω, ζ]``: ``e = φ_ref − φ`` on the current branch (wrapped into (−π, π]
while the position loop acts, unwrapped while the tool rotates freely), ω the toolface rate
and ``ζ = k_vi·∫(ω_ref − ω)`` the velocity integrator scaled to rad/min. In each actuator
*regime* the dynamics are linear with constant input, ``ẋ = A_r x + b_r``:

    regime 0  "linear"   ω_ref = k_p e        (position loop, |k_p e| < ω̂_tf)
    regime 1  "plus"     ω_ref = +ω̂_tf        (rotating neutral phase; position loop clipped)
    regime 2  "minus"    ω_ref = −ω̂_tf        (position loop clipped at −ω̂_tf)

so ``x(τ)`` is known exactly: through precomputed transition matrices for the standard step
sizes and their Gauss nodes, or through the eigen-decomposition ``A_r = V Λ V⁻¹`` for any
other τ (``x(τ) = V (e^{Λτ} V⁻¹x₀ + τ φ₁(Λτ) V⁻¹b)``, φ₁(z) = (e^z − 1)/z), used for the
partial steps that end at switching times and for locating events. Regime 0 is homogeneous
(b₀ = 0), so when its modes decay, |e(t)| ≤ Σ_k |V_0k (V⁻¹x)_k| for all later t: below the
regime's bound no switch can happen any more (:func:`_modal_e`). The borehole is integrated
by 4-stage Gauss–Legendre collocation on the exact toolface values while the steering force
acts, and in closed form while it is released (:func:`_released_borehole`).
"""

from __future__ import annotations

import cmath
import math

import numba
import numpy as np

__all__ = ["control_step", "run_batch", "modal_tables", "P_COLUMNS"]

#: column order of the per-sample parameter matrix handed to :func:`run_batch`
P_COLUMNS = (
    "rop", "kdls", "drop", "turn", "delay", "inc0", "azi0", "ref_inc", "ref_azi",
    "kpi", "kii", "kpa", "kia", "i_inc0", "i_azi0",
)  # fmt: skip

_TWO_PI = 2.0 * math.pi
_EV_TOL = 1e-12  # rad: slack before a point counts as outside its regime's interval


@numba.njit(cache=True)
def _wrap(a: float) -> float:
    """Angle into (−π, π]."""
    w = a - _TWO_PI * math.floor((a + math.pi) / _TWO_PI)  # [−π, π)
    return math.pi if w == -math.pi else w


@numba.njit(cache=True)
def control_step(
    e_inc, e_azi, i_inc, i_azi, inc_meas, kpi, kii, kpa, kia, coef, bpi, saturate, t_cycle
):
    """One cycle of the attitude controller (the law of :mod:`bpicert.shared.sim.controllers`).

    Returns ``(U_inc, U_azi, D, φ_ref, I_inc', I_azi', saturated)``: virtual controls (scaled
    to |U| ≤ 1 when ``saturate``), physical duty cycle D = min(1, |U|), toolface reference,
    integrators after the update I ← I + e·t_cycle (frozen per channel while saturated and
    integrating would deepen the saturation).
    """
    kb = 1.0
    if bpi:
        b2 = (0.5 * math.pi - inc_meas) ** 2
        acc = 0.0
        for k in range(coef.shape[0] - 1, -1, -1):
            acc = acc * b2 + coef[k]
        kb = 1.0 / acc
    u_inc = kpi * e_inc + kii * i_inc
    u_azi = kb * (kpa * e_azi + kia * i_azi)
    d = math.hypot(u_inc, u_azi)
    sat = False
    if saturate and d > 1.0:
        u_inc /= d
        u_azi /= d
        sat = True
        d = 1.0
    duty = min(d, 1.0)
    phi_ref = math.atan2(u_azi, u_inc)
    if not (sat and e_inc * u_inc > 0.0):
        i_inc = i_inc + e_inc * t_cycle
    if not (sat and e_azi * u_azi > 0.0):
        i_azi = i_azi + e_azi * t_cycle
    return u_inc, u_azi, duty, phi_ref, i_inc, i_azi, sat


@numba.njit(cache=True, inline="always")
def _mode(reg, k, x0, tau, lam, vinv, vb):
    """Modal coordinate k of x(τ): e^{λτ}(V⁻¹x₀)_k + τ φ₁(λτ)(V⁻¹b)_k."""
    m = vinv[reg, k, 0] * x0[0] + vinv[reg, k, 1] * x0[1] + vinv[reg, k, 2] * x0[2]
    z = lam[reg, k] * tau
    ez = cmath.exp(z)
    if abs(z) < 1e-5:
        phi1 = 1.0 + z * (0.5 + z / 6.0)
    else:
        phi1 = (ez - 1.0) / z
    return ez * m + tau * phi1 * vb[reg, k]


@numba.njit(cache=True)
def modal_tables(lam, vec, vinv, vb, taus, pre):
    """pre[m, r, l, k] = [Φ | γ] of x(τ) = Φ x₀ + γ, τ = taus[m, l, k], for table m, regime r:
    Φ = V e^{Λτ} V⁻¹, γ = V (τ φ₁(Λτ) V⁻¹b). Plain loops, so every table is computed the same
    way whatever else is in the batch (a sample's trajectory must not depend on its batch)."""
    for m in range(lam.shape[0]):
        for r in range(lam.shape[1]):
            for lv in range(taus.shape[1]):
                for k in range(taus.shape[2]):
                    tau = taus[m, lv, k]
                    for i in range(3):
                        g = 0.0
                        for j in range(3):
                            acc = 0.0
                            for q in range(3):
                                acc += (vec[m, r, i, q] * cmath.exp(lam[m, r, q] * tau)
                                        * vinv[m, r, q, j]).real  # fmt: skip
                            pre[m, r, lv, k, i, j] = acc
                        for q in range(3):
                            z = lam[m, r, q] * tau
                            phi1 = 1.0 + 0.0j if z == 0 else (cmath.exp(z) - 1.0) / z
                            g += (vec[m, r, i, q] * (tau * phi1) * vb[m, r, q]).real
                        pre[m, r, lv, k, i, 3] = g


@numba.njit(cache=True, inline="always")
def _eval(reg, x0, tau, tab, out, row):
    """out[row] = x(τ) in regime ``reg`` from x0 (exact, via the eigen-decomposition)."""
    lam, vec, vinv, vb = tab[0], tab[1], tab[2], tab[3]
    y0 = _mode(reg, 0, x0, tau, lam, vinv, vb)
    y1 = _mode(reg, 1, x0, tau, lam, vinv, vb)
    y2 = _mode(reg, 2, x0, tau, lam, vinv, vb)
    for i in range(3):
        out[row, i] = (vec[reg, i, 0] * y0 + vec[reg, i, 1] * y1 + vec[reg, i, 2] * y2).real


@numba.njit(cache=True)
def _apply(pre, reg, lev, k, x0, pts):
    """pts[k] = Φ x0 + γ for the precomputed augmented transition matrix pre[reg, lev, k]."""
    for i in range(3):
        pts[k, i] = (
            pre[reg, lev, k, i, 0] * x0[0]
            + pre[reg, lev, k, i, 1] * x0[1]
            + pre[reg, lev, k, i, 2] * x0[2]
            + pre[reg, lev, k, i, 3]
        )


@numba.njit(cache=True)
def _locate(comp, reg, x0, ta, tb, fa, target, ftol, tab, tmp):
    """τ in (ta, tb] with |x_comp(τ) − target| ≤ ftol, given the sign change on [ta, tb].

    Safeguarded Newton on x_comp(τ) − target with ẋ = A x + b; bisection whenever Newton
    would leave the bracket. The event slack ``_EV_TOL`` absorbs the 1e-13 rad left.
    """
    amat, bvec = tab[4], tab[5]
    sa = fa > 0.0
    tau = 0.5 * (ta + tb)
    for _ in range(100):
        _eval(reg, x0, tau, tab, tmp, 0)
        f = tmp[0, comp] - target
        if abs(f) <= ftol:
            return tau
        if (f > 0.0) == sa:
            ta = tau
        else:
            tb = tau
        if tb - ta <= 1e-16 * (1.0 + tb):
            return tb
        df = (
            amat[reg, comp, 0] * tmp[0, 0]
            + amat[reg, comp, 1] * tmp[0, 1]
            + amat[reg, comp, 2] * tmp[0, 2]
        )
        df += bvec[reg, comp]
        tn = tau - f / df if df != 0.0 else 0.5 * (ta + tb)
        if not (ta < tn < tb):
            tn = 0.5 * (ta + tb)
        tau = tn
    return tau


@numba.njit(cache=True)
def _sin_near(d, sb, cb):
    """sin(θ_b + d) from sin θ_b, cos θ_b, for |d| ≲ 1e-3 (error below 1e-20)."""
    d2 = d * d
    return sb * (1.0 - d2 * (0.5 - d2 / 24.0)) + cb * d * (1.0 - d2 * (1.0 / 6.0 - d2 / 120.0))


@numba.njit(cache=True)
def _interval(reg, clip, b_sw):
    """The interval of e = wrap(φ_ref − φ) in which steer regime ``reg`` holds."""
    if not clip:
        return -math.pi, math.pi
    if reg == 0:
        return -b_sw, b_sw
    if reg == 1:
        return b_sw, math.pi
    return -math.pi, -b_sw


@numba.njit(cache=True)
def _next_regime(reg, up, clip):
    """(regime, shift of e) after leaving ``reg`` through its upper (``up``) or lower bound.

    Leaving through ±π is the wrap: e jumps by ∓2π and the far rate-limit regime (or the
    linear one, without a rate limit) takes over.
    """
    if not clip:
        return 0, (-_TWO_PI if up else _TWO_PI)
    if reg == 0:
        return (1 if up else 2), 0.0
    if reg == 1:
        return (2, -_TWO_PI) if up else (0, 0.0)
    return (0, 0.0) if up else (1, _TWO_PI)


@numba.njit(cache=True)
def _first_exit(reg, x, r, pts, clip, b_sw, w_tf, gl_c, tab, tmp, tmp2):
    """First τ in (0, r] at which e leaves the regime's interval, and whether upwards.

    Checked at the Gauss nodes and the step end (``pts``), and inside every dip of e between
    them (where ω changes sign a crossing may hide between two points in range). Returns
    (−1, False) when e stays inside.
    """
    ns = gl_c.shape[0]
    lo, hi = _interval(reg, clip, b_sw)
    t_in = 0.0
    e_in = x[0]
    w_in = x[1]
    for k in range(ns + 1):
        ek = pts[k, 0]
        wk = pts[k, 1]
        tk = gl_c[k] * r if k < ns else r
        hit = ek < lo - _EV_TOL or ek > hi + _EV_TOL
        t_hit = tk
        if not hit and w_in != 0.0 and (wk > 0.0) != (w_in > 0.0):
            tm = _locate(1, reg, x, t_in, tk, w_in, 0.0, 1e-9 * w_tf, tab, tmp)
            _eval(reg, x, tm, tab, tmp2, 0)
            if tmp2[0, 0] < lo - _EV_TOL or tmp2[0, 0] > hi + _EV_TOL:
                hit = True
                ek = tmp2[0, 0]
                t_hit = tm
        if hit:
            up = ek > hi
            target = hi if up else lo
            return _locate(0, reg, x, t_in, t_hit, e_in - target, target, 1e-13, tab, tmp), up
        t_in = tk
        e_in = ek
        w_in = wk
    return -1.0, False


@numba.njit(cache=True)
def _reach_time(reg, x, r, pts, tol, gl_c, tab, tmp):
    """First τ in [0, r] with |e(τ)| ≤ tol, or −1: between consecutive points (step start,
    Gauss nodes, step end) where |e| falls into the band or e changes sign across it."""
    ns = gl_c.shape[0]
    e_prev = x[0]
    if abs(e_prev) <= tol:
        return 0.0
    t_prev = 0.0
    for k in range(ns + 1):
        ek = pts[k, 0]
        tk = gl_c[k] * r if k < ns else r
        if abs(ek) <= tol or (ek > 0.0) != (e_prev > 0.0):
            target = tol if e_prev > 0.0 else -tol
            return _locate(0, reg, x, t_prev, tk, e_prev - target, target, 1e-9, tab, tmp)
        t_prev = tk
        e_prev = ek
    return -1.0


@numba.njit(cache=True)
def _g1(u):
    """(e^u − 1)/u, 1 at u = 0."""
    return 1.0 if u == 0.0 else math.expm1(u) / u


@numba.njit(cache=True)
def _released_borehole(inc, azi, r, rop, drop, turn):
    """θ after r min without steering force, exactly (the toolface does not enter).

    θ̇_inc = −V_rop α sin θ_inc gives tan(θ_inc/2) = T₀ e^{−u} with u = V_rop α r, and then
    dθ_azi/dθ_inc = (V_tr/α)/sin² θ_inc gives θ_azi − θ_azi,0 = −V_rop V_tr r ·
    ½[g₁(u)/T₀ + T₀ g₁(−u)] (g₁(u) = (e^u − 1)/u; 1/sin θ_inc at α = 0). The increment of
    θ_inc is formed as one atan of a difference, so it keeps full relative precision.
    """
    u = rop * drop * r
    t0 = math.tan(0.5 * inc)
    em = math.expm1(-u)
    d_inc = 2.0 * math.atan(t0 * em / (1.0 + t0 * t0 * (1.0 + em)))
    d_azi = -rop * turn * r * 0.5 * (_g1(u) / t0 + t0 * _g1(-u))
    return inc + d_inc, azi + d_azi


@numba.njit(cache=True)
def _modal_e(x, h, tab):
    """(B, Q) of x in regime 0: B = Σ_k |V_0k m_k| ≥ |e(t)| for every t ≥ 0 (stable modes,
    m = V⁻¹x) and Q = Σ_k |V_0k m_k| (|λ_k| h)⁸, the size of e's 8th derivative times h⁸ —
    what the error of a Gauss–Legendre step of length h is proportional to."""
    lam, vec, vinv = tab[0], tab[1], tab[2]
    b = 0.0
    q = 0.0
    for k in range(3):
        m = vinv[0, k, 0] * x[0] + vinv[0, k, 1] * x[1] + vinv[0, k, 2] * x[2]
        a = abs(vec[0, 0, k] * m)
        z = abs(lam[0, k]) * h
        z2 = z * z
        z4 = z2 * z2
        b += a
        q += a * z4 * z4
    return b, q


@numba.njit(cache=True)
def _advance(reg, x, r, h, clip, b_sw, w_tf, stable0, gl_c, tab, pts, tmp, tmp2):
    """Move the actuator on by r (min) exactly, through every switch; returns the regime.

    Used while the steering force is released (the borehole does not need the toolface):
    once regime 0 is entered with its bound B below the regime's limit nothing switches any
    more and one evaluation reaches the end; until then steps of at most h locate the switches.
    """
    ns = gl_c.shape[0]
    lim = b_sw if clip else math.pi
    t = 0.0
    while t < r:
        rem = r - t
        if reg == 0 and stable0:
            bnd, _q = _modal_e(x, 0.0, tab)
            if bnd < lim - _EV_TOL:
                _eval(0, x, rem, tab, tmp, 0)
                for i in range(3):
                    x[i] = tmp[0, i]
                return reg
        last = rem <= h
        s = rem if last else h
        for k in range(ns):
            _eval(reg, x, gl_c[k] * s, tab, pts, k)
        _eval(reg, x, s, tab, pts, ns)
        tau, up = _first_exit(reg, x, s, pts, clip, b_sw, w_tf, gl_c, tab, tmp, tmp2)
        if tau >= 0.0:
            _eval(reg, x, tau, tab, tmp, 0)
            new_reg, shift = _next_regime(reg, up, clip)
            x[0] = tmp[0, 0] + shift
            x[1] = tmp[0, 1]
            x[2] = tmp[0, 2]
            reg = new_reg
            t += tau
        else:
            for i in range(3):
                x[i] = pts[ns, i]
            if last:
                break
            t += s
    return reg


@numba.njit(cache=True)
def _run_sample(
    p, coef, bpi, saturate, release, t_cycle, n_cyc, hs, n_std, tab, pre, w_tf,
    b_sw, clip, stable0, q_max, gl_c, gl_b, gl_a, t_out, min_inc, bound, reach_tol,
    o_inc, o_azi, o_uinc, o_uazi, o_duty, o_tf, o_tfa,
    c_duty, c_tfref, c_tfact, c_reach, c_eff, c_lat,
):  # fmt: skip
    rop, kdls, drop, turn, delay = p[0], p[1], p[2], p[3], p[4]
    inc, azi, r_inc, r_azi = p[5], p[6], p[7], p[8]
    kpi, kii, kpa, kia, i_inc, i_azi = p[9], p[10], p[11], p[12], p[13], p[14]
    inc0, azi0 = inc, azi
    n_t = t_out.shape[0]
    ns = gl_c.shape[0]
    lim0 = b_sw if clip else math.pi
    # measurement timing: θ(cT − τ_d) is the record taken in cycle c − lag at offset s_rec
    q = delay / t_cycle
    qr = round(q)
    if abs(q - qr) <= 1e-9 * max(1.0, q):
        lag = int(qr)
        s_rec = 0.0
    else:
        lag = int(math.ceil(q))
        s_rec = t_cycle * (lag - q)
    rec_inc = np.full(n_cyc + 1, np.nan)  # NaN: a read before its record would show
    rec_azi = np.full(n_cyc + 1, np.nan)

    x = np.zeros(3)
    if not release:
        x[1] = w_tf  # start rotating: ω = ω̂_tf, ∫(ω_ref − ω) = ω̂_tf / k_vi
        x[2] = w_tf
    phi = 0.0  # release: the tool starts at rest, φ = ω = ∫ = 0
    pts = np.empty((ns + 1, 3))
    tmp = np.empty((1, 3))
    tmp2 = np.empty((1, 3))
    cs = np.empty(ns)
    sn = np.empty(ns)
    fi = np.empty(ns)
    fa = np.empty(ns)
    stg = np.empty(ns)
    # levels above n_std − 1 (steps longer than h) only in the release scheme's position loop
    n_lev = hs.shape[0] if release else n_std

    j_out = 0
    tol_t = 1e-9 * t_cycle
    inc_b = inc
    sb = math.sin(inc)
    cb = math.cos(inc)
    status = 0
    for c in range(n_cyc + 1):
        t_c = c * t_cycle
        # -- status at the cycle start ------------------------------------------------------
        if not (math.isfinite(inc) and math.isfinite(azi)):
            status = 3
        elif inc <= min_inc or inc >= math.pi - min_inc:
            status = 2
        elif abs(r_inc - inc) > bound or abs(r_azi - azi) > bound:
            status = 1
        if status != 0:
            break
        if s_rec == 0.0:
            rec_inc[c] = inc
            rec_azi[c] = azi
        # -- controller on the delayed measurement ------------------------------------------
        m = c - lag
        if m < 0:  # before t = 0 the attitude is θ(0)
            mi, ma = inc0, azi0
        else:
            mi, ma = rec_inc[m], rec_azi[m]
        u_inc, u_azi, duty, phi_ref, i_inc, i_azi, _sat = control_step(
            r_inc - mi,
            r_azi - ma,
            i_inc,
            i_azi,
            mi,
            kpi,
            kii,
            kpa,
            kia,
            coef,
            bpi,
            saturate,
            t_cycle,
        )
        # -- outputs at the cycle start ------------------------------------------------------
        while j_out < n_t and t_out[j_out] <= t_c + tol_t:
            o_inc[j_out] = inc
            o_azi[j_out] = azi
            o_uinc[j_out] = u_inc
            o_uazi[j_out] = u_azi
            o_duty[j_out] = duty
            o_tf[j_out] = phi_ref
            o_tfa[j_out] = phi
            j_out += 1
        if c == n_cyc:
            break
        # -- one drilling cycle ----------------------------------------------------------------
        x[0] = _wrap(phi_ref - phi)
        steer_end = duty * t_cycle
        reg = 0
        if clip:
            if x[0] > b_sw:
                reg = 1
            elif x[0] < -b_sw:
                reg = 2
        if steer_end <= 0.0 and not release:
            reg = 1
        lev = 0
        recorded = s_rec == 0.0
        reached = False
        t_reach = steer_end
        c_tot = 0.0
        s_tot = 0.0
        c_st = 0.0
        s_st = 0.0
        t_loc = 0.0
        while t_loc < t_cycle:
            steer = t_loc < steer_end
            nb = t_cycle
            if steer and steer_end < nb:
                nb = steer_end
            if not recorded and s_rec < nb:
                nb = s_rec
            o_off = -1.0
            if j_out < n_t and t_out[j_out] < t_c + t_cycle - tol_t:
                o_off = t_out[j_out] - t_c
                if o_off < nb:
                    nb = o_off
            if release and not steer:
                # ---- steering force released: borehole in closed form, actuator exact ------
                inc, azi = _released_borehole(inc, azi, nb - t_loc, rop, drop, turn)
                reg = _advance(
                    reg, x, nb - t_loc, hs[n_std - 1], clip, b_sw, w_tf, stable0, gl_c, tab,
                    pts, tmp, tmp2,
                )  # fmt: skip
                t = nb
            else:
                t = t_loc
            # ---- integrate [t_loc, nb] in steps of at most hs[lev] ----------------------------
            while t < nb:
                rem = nb - t
                hl = hs[lev]
                last = rem <= hl
                r = rem if last else hl
                if r == hl:
                    for k in range(ns + 1):
                        _apply(pre, reg, lev, k, x, pts)
                else:
                    for k in range(ns):
                        _eval(reg, x, gl_c[k] * r, tab, pts, k)
                    _eval(reg, x, r, tab, pts, ns)
                new_reg = reg
                shift = 0.0
                # the position loop acts: in the steer phase, and throughout under release;
                # no switch is possible once regime 0's bound is below its limit
                free = False
                if release and reg == 0 and stable0:
                    bnd, _q = _modal_e(x, 0.0, tab)
                    free = bnd < lim0 - _EV_TOL
                if steer and not free:
                    tau, up = _first_exit(reg, x, r, pts, clip, b_sw, w_tf, gl_c, tab, tmp, tmp2)
                    if tau >= 0.0:  # the step ends at the switch instead
                        r = tau
                        last = False
                        for k in range(ns):
                            _eval(reg, x, gl_c[k] * r, tab, pts, k)
                        _eval(reg, x, r, tab, pts, ns)
                        new_reg, shift = _next_regime(reg, up, clip)
                # ---- borehole: Gauss collocation on the exact toolface -----------------------
                if abs(inc - inc_b) > 1e-3:
                    inc_b = inc
                    sb = math.sin(inc)
                    cb = math.cos(inc)
                s_k = _sin_near(inc - inc_b, sb, cb)
                for k in range(ns):
                    ph = phi_ref - pts[k, 0]
                    cs[k] = math.cos(ph)
                    sn[k] = math.sin(ph)
                    fi[k] = rop * (kdls * cs[k] - drop * s_k)
                # one fixed-point sweep: θ_inc moves ≲ 2e-5 rad per step and enters only through
                # sin θ_inc, so the stage error left is ~1e-4 of that (two sweeps: same to 1e-12)
                for _it in range(1):
                    for i in range(ns):
                        acc = 0.0
                        for k in range(ns):
                            acc += gl_a[i, k] * fi[k]
                        stg[i] = inc + r * acc
                    for i in range(ns):
                        s_i = _sin_near(stg[i] - inc_b, sb, cb)
                        fi[i] = rop * (kdls * cs[i] - drop * s_i)
                        fa[i] = rop * (kdls * sn[i] - turn) / s_i
                d_inc = 0.0
                d_azi = 0.0
                qc = 0.0
                qs = 0.0
                for k in range(ns):
                    d_inc += gl_b[k] * fi[k]
                    d_azi += gl_b[k] * fa[k]
                    qc += gl_b[k] * cs[k]
                    qs += gl_b[k] * sn[k]
                inc += r * d_inc
                azi += r * d_azi
                c_tot += r * qc
                s_tot += r * qs
                if steer:
                    c_st += r * qc
                    s_st += r * qs
                    # ---- first time |φ_ref − φ| ≤ tolerance ---------------------------------
                    if not reached:
                        tau = _reach_time(reg, x, r, pts, reach_tol, gl_c, tab, tmp)
                        if tau >= 0.0:
                            reached = True
                            t_reach = t + tau
                x[0] = pts[ns, 0] + shift
                x[1] = pts[ns, 1]
                x[2] = pts[ns, 2]
                if new_reg != reg or shift != 0.0:
                    lev = 0  # ω_ref switched: resolve the fast actuator transient again
                elif lev < n_std - 1:
                    lev += 1
                elif lev < n_lev - 1 and free:
                    # release, settling in regime 0: a longer step once the modes that would
                    # spoil its quadrature have decayed
                    _b, qn = _modal_e(x, hs[lev + 1], tab)
                    if qn <= q_max:
                        lev += 1
                reg = new_reg
                t = nb if last else t + r
            t_loc = nb
            if steer and t_loc >= steer_end and not release:
                reg = 1  # neutral rotation: ω_ref = +ω̂_tf
                lev = 0
            if not recorded and t_loc == s_rec:
                rec_inc[c] = inc
                rec_azi[c] = azi
                recorded = True
            if o_off >= 0.0 and t_loc == o_off:
                o_inc[j_out] = inc
                o_azi[j_out] = azi
                o_uinc[j_out] = u_inc
                o_uazi[j_out] = u_azi
                o_duty[j_out] = duty
                o_tf[j_out] = phi_ref
                o_tfa[j_out] = _wrap(phi_ref - x[0])
                j_out += 1
        phi = _wrap(phi_ref - x[0])
        c_duty[c] = duty
        c_tfref[c] = phi_ref
        if steer_end > 0.0:
            c_tfact[c] = math.atan2(s_st, c_st)
            c_reach[c] = t_reach / steer_end
        c_eff[c] = (c_tot * math.cos(phi_ref) + s_tot * math.sin(phi_ref)) / t_cycle
        c_lat[c] = (s_tot * math.cos(phi_ref) - c_tot * math.sin(phi_ref)) / t_cycle
    return status


@numba.njit(cache=True)
def run_batch(
    prm, coef, bpi, saturate, release, t_cycle, n_cyc, hs, n_std, tidx, lam, vec, vinv, vb,
    amat, bvec, pre, stable0, w_tf, b_sw, q_max, gl_c, gl_b, gl_a, t_out, min_inc, bound,
    reach_tol, out, cyc, status,
):  # fmt: skip
    """Simulate every sample; ``out`` (7, n, n_t) and ``cyc`` (6, n, n_cyc_max) pre-filled
    with NaN. Per sample s: ``t_cycle[s]``, ``n_cyc[s]``, the step sizes ``hs[s]`` and the
    actuator tables number ``tidx[s]`` (``lam`` … ``pre``, ``stable0``, ``b_sw``, leading axis:
    the distinct (k_p, step) pairs of the batch)."""
    for s in range(prm.shape[0]):
        j = tidx[s]
        tab = (lam[j], vec[j], vinv[j], vb[j], amat[j], bvec[j])
        status[s] = _run_sample(
            prm[s], coef, bpi, saturate, release, t_cycle[s], n_cyc[s], hs[s], n_std, tab,
            pre[j], w_tf, b_sw[j], b_sw[j] < math.pi, stable0[j], q_max, gl_c, gl_b, gl_a,
            t_out, min_inc, bound, reach_tol,
            out[0, s], out[1, s], out[2, s], out[3, s], out[4, s], out[5, s], out[6, s],
            cyc[0, s], cyc[1, s], cyc[2, s], cyc[3, s], cyc[4, s], cyc[5, s],
        )  # fmt: skip
