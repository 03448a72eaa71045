"""``delay-margin``: the exact delay margin of the frozen azimuth loop (docs/lmi.md §4).

The loop with a measurement delay h (docs/simulation.md §1: θ_meas(t) = θ_azi(t − h); the error
integrator
integrates the *delayed* error, the compensator gain is frozen at p):

    ė_aa(t)   = −θ_azi(t − h)
    θ̇_azi(t) = a p (k_ia e_aa(t) − k_pa θ_azi(t − h))

i.e. ẋ = A₀ x + A_d x(t − h) with x = [e_aa, θ_azi],

    A₀ = [[0, 0], [a₁p, 0]],   A_d = [[0, −1], [0, −a₂p]],   A₀ + A_d = A(p) (paper eq. 28).

Eliminating e_aa (s E = −e^{−sh}Θ) gives the characteristic quasi-polynomial

    s² + a p (k_pa s + k_ia) e^{−sh} = 0,    loop transfer L(s) = a p (k_pa s + k_ia) e^{−sh} / s².

Gain crossovers: |L(jω)|² = (ap)² (k_ia²/ω⁴ + k_pa²/ω²) is strictly decreasing in ω > 0, so there
is exactly one crossover, ω_c² = ((a₂p)² + √((a₂p)⁴ + 4(a₁p)²)) / 2. The phase of L(jω) without
the delay is −π + atan(k_pa ω / k_ia), so PM = atan(k_pa ω_c / k_ia) ∈ (0, π/2). A root can only
reach the imaginary axis at ±jω_c, at the delays (PM + 2πm)/ω_c; the loop is stable at h = 0
(positive gains), so the margin is h* = PM/ω_c. Since ω_c grows with p and atan(x)/x falls with x,
h*(p) is strictly decreasing: over p ∈ [1, p̄] the smallest margin is at p̄ (the code still
evaluates a curve and takes its minimum, so the claim is checked, not assumed).

:func:`matrix_delay_margin` is the general n×n version for ẋ = A x + A_d x(t − h) (used on the
published benchmark and to re-check the closed form a posteriori).

The default β̄ is the quadratic-polytope bound (:func:`quadratic_bound`): the other notion's
result when its module is importable, otherwise a local Shorten–Narendra CQLF test (a common
quadratic Lyapunov function for Hurwitz 2×2 A₁, A₂ exists iff A₁A₂ and A₁A₂⁻¹ have no negative
real eigenvalue). ``result.extra["beta_max_source"]`` says which.

Units: time in min, so margins are in min and ω in rad/min.
"""

from __future__ import annotations

import importlib
import math
import time

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

from bpicert.shared.errors import SpecError
from bpicert.shared.lmi.bisect import bisect
from bpicert.shared.lmi.result import NOTIONS, AzimuthLoop, LmiResult, LmiStatus, SolverStats

__all__ = [
    "delay_matrices",
    "frozen_delay_margin",
    "matrix_delay_margin",
    "beta_of_p",
    "cqlf_exists_2x2",
    "quadratic_bound",
    "check_beta_max",
    "delay_beta_bar",
    "delay_margin",
]

F = NDArray[np.float64]
BETA_LIMIT = 0.5 * math.pi


def delay_matrices(loop: AzimuthLoop, p: float) -> tuple[F, F]:
    """(A₀, A_d) of the delayed-measurement azimuth loop at frozen p, 1/min, shape (2, 2) each."""
    a0 = np.array([[0.0, 0.0], [loop.a1 * p, 0.0]])
    ad = np.array([[0.0, -1.0], [0.0, -loop.a2 * p]])
    return a0, ad


def frozen_delay_margin(loop: AzimuthLoop, p: ArrayLike) -> tuple[F, F, F]:
    """Closed-form delay margin of the frozen loop.

    Parameters
    ----------
    loop : AzimuthLoop
    p : array_like, shape (m,)
        Loop-gain multipliers p = f(β) ≥ 1.

    Returns
    -------
    h : ndarray, shape (m,)
        Delay margin PM/ω_c in min.
    omega_c : ndarray, shape (m,)
        The (unique) gain crossover in rad/min.
    phase_margin : ndarray, shape (m,)
        PM in rad.
    """
    p = np.atleast_1d(np.asarray(p, dtype=float))
    g1 = loop.a1 * p  # a k_ia p
    g2 = loop.a2 * p  # a k_pa p
    # ω_c² = (g2² + √(g2⁴ + 4 g1²))/2, written to avoid cancellation when g2 ≪ g1.
    w2 = 0.5 * (g2**2 + np.sqrt(g2**4 + 4.0 * g1**2))
    wc = np.sqrt(w2)
    pm = np.arctan2(loop.kpa * wc, loop.kia)
    return pm / wc, wc, pm


def _real_part_product(a: F, ad: F, theta: float) -> float:
    lam = np.linalg.eigvals(a + ad * np.exp(-1j * theta))
    return float(np.prod(lam.real))


def matrix_delay_margin(a: ArrayLike, ad: ArrayLike, *, n_theta: int = 4096) -> tuple[float, float]:
    """Exact delay margin of ẋ = A x + A_d x(t − h) (constant delay, any n).

    A root s = jω exists at delay h iff jω is an eigenvalue of M(θ) = A + A_d e^{−jθ} with
    θ = ωh mod 2π. The crossing set is found by scanning θ ∈ [0, 2π] for sign changes of
    Π_k Re λ_k(M(θ)) (a symmetric function, so eigenvalue ordering does not matter) and refining
    each with Brent's method; each crossing gives h = θ/ω (ω > 0) or (2π − θ)/|ω| (ω < 0).

    Parameters
    ----------
    a, ad : array_like, shape (n, n)
        Undelayed and delayed system matrices (1/time).
    n_theta : int
        Scan resolution; crossings closer than 2π/n_theta may be missed.

    Returns
    -------
    h : float
        The smallest delay at which a root reaches the imaginary axis (time units of A);
        0.0 if A + A_d is not Hurwitz, inf if no crossing exists (delay-independent stability).
    omega : float
        The crossing frequency |ω| (rad/time), NaN when h is 0 or inf.
    """
    a = np.asarray(a, dtype=float)
    ad = np.asarray(ad, dtype=float)
    if np.max(np.linalg.eigvals(a + ad).real) >= 0.0:
        return 0.0, math.nan
    thetas = np.linspace(0.0, 2.0 * math.pi, n_theta + 1)
    vals = np.array([_real_part_product(a, ad, t) for t in thetas])
    best_h, best_w = math.inf, math.nan
    for k in np.flatnonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) <= 0):
        lo, hi = thetas[k], thetas[k + 1]
        if vals[k] == 0.0:
            th = lo
        elif vals[k + 1] == 0.0:
            continue  # picked up as the next interval's left end
        else:
            th = brentq(lambda t: _real_part_product(a, ad, t), lo, hi, xtol=1e-15, rtol=1e-15)
        lam = np.linalg.eigvals(a + ad * np.exp(-1j * th))
        lam_c = lam[np.argmin(np.abs(lam.real))]
        w = float(lam_c.imag)
        if abs(w) < 1e-14 * (1.0 + np.max(np.abs(lam))):
            continue  # a root at s = 0 is delay independent; excluded by the Hurwitz check
        h = th / w if w > 0 else (2.0 * math.pi - th) / (-w)
        if h <= 0.0:
            h += 2.0 * math.pi / abs(w)
        if h < best_h:
            best_h, best_w = h, abs(w)
    return best_h, best_w


def beta_of_p(loop: AzimuthLoop, p: float) -> float:
    """β ∈ [0, π/2) with f(β) = p (f is strictly increasing for the BPI and the PI)."""
    if p <= 1.0:
        return 0.0
    return float(brentq(lambda b: loop.p_of_beta(b) - p, 0.0, BETA_LIMIT - 1e-15, xtol=1e-14))


def check_beta_max(beta_max: float | None) -> float | None:
    """Validate a user β̄ (rad)."""
    if beta_max is None:
        return None
    if not (isinstance(beta_max, (int, float)) and 0.0 <= beta_max < BETA_LIMIT):
        raise SpecError("beta_max", beta_max, "a number of radians in [0, π/2)")
    return float(beta_max)


def delay_beta_bar(loop: AzimuthLoop, beta_max: float | None, tol: float) -> tuple[float, str]:
    """The β̄ a delay notion certifies over, and its source: the user's ``beta_max`` if given,
    else the quadratic-polytope bound (:func:`quadratic_bound`)."""
    beta_user = check_beta_max(beta_max)
    if beta_user is None:
        return quadratic_bound(loop, tol=tol)
    return beta_user, "beta_max"


def _balanced(m1: F, m2: F) -> tuple[F, F]:
    """Two 2×2 matrices under one diagonal similarity and time scale (keeps the CQLF question)."""
    d = math.sqrt(max(abs(m1[1, 0]), abs(m2[1, 0]), 1e-300) / max(abs(m1[0, 1]), 1e-300))
    s = np.diag([1.0, d])
    si = np.diag([1.0, 1.0 / d])
    b1, b2 = si @ m1 @ s, si @ m2 @ s
    t = 1.0 / max(np.linalg.norm(b1, 2), np.linalg.norm(b2, 2))
    return t * b1, t * b2


def _has_negative_real_eig_2x2(m: F) -> bool:
    tr, det = float(np.trace(m)), float(np.linalg.det(m))
    disc = tr * tr - 4.0 * det
    if disc < 0.0:
        return False
    return tr - math.sqrt(disc) < 0.0  # the smaller real eigenvalue


def cqlf_exists_2x2(a1: ArrayLike, a2: ArrayLike) -> bool:
    """Shorten–Narendra: a strict CQLF for Hurwitz 2×2 A₁, A₂ exists iff A₁A₂ and A₁A₂⁻¹ have no
    negative real eigenvalue. Returns False when either matrix is not Hurwitz."""
    b1, b2 = _balanced(np.asarray(a1, float), np.asarray(a2, float))
    if max(np.linalg.eigvals(b1).real.max(), np.linalg.eigvals(b2).real.max()) >= 0.0:
        return False
    return not (
        _has_negative_real_eig_2x2(b1 @ b2) or _has_negative_real_eig_2x2(b1 @ np.linalg.inv(b2))
    )


def _local_quadratic_bound(loop: AzimuthLoop, tol: float) -> float:
    a_lo = loop.A(1.0)

    def ok(beta: float) -> bool:
        return cqlf_exists_2x2(a_lo, loop.A(loop.p_of_beta(beta)))

    top = BETA_LIMIT - 1e-9
    if ok(top):
        return top
    # lo = 0 is not tested: at β̄ = 0 both vertices are A(1), which has a quadratic Lyapunov
    # function whenever it is Hurwitz (positive gains)
    return bisect(ok, 0.0, top, stop=lambda lo, hi: hi - lo <= tol)[0]


def quadratic_bound(loop: AzimuthLoop, *, tol: float = 1e-4) -> tuple[float, str]:
    """The quadratic-polytope β̄ (rad) and where it came from.

    Uses the registered ``quadratic-polytope`` notion when its module exists and certifies;
    otherwise the local Shorten–Narendra bisection (source ``"local-cqlf"``).
    """
    module, _, attr = NOTIONS["quadratic-polytope"].partition(":")
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError):
        return _local_quadratic_bound(loop, tol), "local-cqlf"
    res = fn(loop, tol=tol)
    if res.status is LmiStatus.CERTIFIED and math.isfinite(res.beta_max_rad):
        return float(res.beta_max_rad), "quadratic-polytope"
    return _local_quadratic_bound(loop, tol), f"local-cqlf (quadratic-polytope: {res.status})"


def delay_margin(
    loop: AzimuthLoop,
    *,
    beta_max: float | None = None,
    tol: float = 1e-4,
    n_grid: int = 257,
    **opts: object,
) -> LmiResult:
    """Exact delay margin of the frozen loop for every p ∈ [1, p̄] (notion ``delay-margin``).

    Parameters
    ----------
    loop : AzimuthLoop
    beta_max : float, optional
        β̄ in rad; default: the quadratic-polytope bound (:func:`quadratic_bound`).
    tol : float
        Bisection tolerance of the default β̄ (rad).
    n_grid : int
        Points of the margin curve over β ∈ [0, β̄] (plus p̄ itself).

    Returns
    -------
    LmiResult
        ``extra``: ``delay_max_min`` (smallest margin over the range, min), ``worst_beta_rad``,
        ``worst_p``, ``omega_c_rad_per_min``, ``phase_margin_rad``, ``beta_max_source``;
        ``matrices``: ``beta_rad``, ``p``, ``delay_margin_min`` (curve, shape (n_grid,)).
        ``margins``: a-posteriori checks (positive = satisfied): the closed form re-derived by
        :func:`matrix_delay_margin`, and the quasi-polynomial residual at (jω_c, h*).
    """
    if opts:
        raise SpecError("options", sorted(opts), "delay-margin takes beta_max, tol, n_grid")
    t0 = time.perf_counter()
    beta_bar, source = delay_beta_bar(loop, beta_max, tol)
    p_bar = loop.p_of_beta(beta_bar)
    betas = np.linspace(0.0, beta_bar, max(int(n_grid), 2))
    ps = np.array([loop.p_of_beta(b) for b in betas])
    h, wc, pm = frozen_delay_margin(loop, ps)
    k = int(np.argmin(h))
    h_min, w_min, p_worst = float(h[k]), float(wc[k]), float(ps[k])

    # A-posteriori: the general matrix method, on the time-scaled system (entries ~1e-5
    # otherwise), must find the same crossing, and the quasi-polynomial must vanish there.
    a0, ad = delay_matrices(loop, p_worst)
    h_mat_scaled, _ = matrix_delay_margin(a0 / w_min, ad / w_min)
    h_mat = h_mat_scaled / w_min
    rel_dev = abs(h_mat - h_min) / max(h_min, 1e-300) if math.isfinite(h_mat) else math.inf
    s = 1j * w_min
    resid = s * s + loop.build_rate * p_worst * (loop.kpa * s + loop.kia) * np.exp(-s * h_min)
    rel_resid = float(abs(resid) / w_min**2)
    margins = {"matrix_method_agreement": 1e-6 - rel_dev, "quasi_polynomial_root": 1e-9 - rel_resid}
    ok = all(v > 0 for v in margins.values()) and h_min > 0
    if not h_min > 0:  # k_pa = 0: the undelayed loop is only marginally stable, nothing to certify
        status = LmiStatus.NOT_CERTIFIED
    else:
        status = LmiStatus.CERTIFIED if ok else LmiStatus.INACCURATE
    elapsed = time.perf_counter() - t0
    return LmiResult(
        notion="delay-margin",
        loop=loop,
        status=status,
        beta_max_rad=beta_bar,
        p_bar=p_bar,
        margins=margins,
        stats=SolverStats(solver="closed-form", n_solves=len(betas), solve_time_s=elapsed),
        matrices={"beta_rad": betas, "p": ps, "delay_margin_min": h},
        extra={
            "delay_max_min": h_min,
            "worst_beta_rad": float(betas[k]),
            "worst_p": p_worst,
            "omega_c_rad_per_min": w_min,
            "phase_margin_rad": float(pm[k]),
            "delay_margin_at_p1_min": float(h[0]),
            "beta_max_source": source,
        },
        message=(
            f"frozen-loop delay margin ≥ {h_min:.4g} min for β ∈ [0, {beta_bar:.4f}] rad"
            if ok
            else f"a-posteriori check failed: {margins}"
        ),
    )
