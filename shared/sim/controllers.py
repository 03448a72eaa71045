"""PI and BPI attitude controllers (docs/model.md §3), vectorised over samples.

    U_inc = k_pi e_inc + k_ii ∫e_inc          e = r − θ_measured
    Ũ_azi = k_pa e_azi + k_ia ∫e_azi
    PI:  U_azi = Ũ_azi          BPI:  U_azi = K_b(β̂) Ũ_azi,  K_b = 1/Σ_{n<N_c} s_n β̂^{2n}

β̂ = π/2 − θ_inc,measured. The functions here are the single definition of the control
law; simulators that compile their own kernels (numba) must agree with them (tested).
Every array argument has shape ``(n,)``.

Saturation and the sliding surface D = 1
----------------------------------------
Off the surface D = 1 the law is :func:`saturate` (clip D to 1 by scaling both channels)
and :func:`integrator_rates` (conditional integration: while D > 1 a channel whose error has
the sign of its control freezes). That right-hand side jumps on D = 1: just below it every
integrator runs, just above it the freezing ones stop. When the integrators drive D up from
below and D falls back once they are frozen, trajectories cannot leave D = 1 and the
solution is Filippov's: the state *slides* on D = 1 while the freezing channels' integrators
run at σ·e, σ ∈ [0, 1] chosen so that d(D²)/dt = 0 (the equivalent control,
:func:`sliding_integrator_scale`). The sliding regime is entered when D reaches 1 (from
either side) with a non-empty freeze set F = {c : e_c U_c > 0} and σ ∈ (0, 1) — i.e.
d(D²)/dt < 0 with F frozen and > 0 with F integrating —, and it is left when σ leaves
[0, 1] (σ < 0: D rises even with F frozen, the state goes above D = 1; σ > 1: D falls even
with F integrating, it goes below) or when F changes. Simulators that integrate the
saturated loop accurately locate these switches (:mod:`bpicert.shared.sim.lfm`,
:mod:`bpicert.shared.sim.reference.lfm`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.model.series import bpi_gain, sec_coefficients
from bpicert.shared.sim.contract import Batch, SimOptions

__all__ = [
    "compensator_gain",
    "equilibrium_integrators",
    "control_law",
    "saturate",
    "integrator_rates",
    "toolface_duty",
    "sliding_integrator_scale",
]

F = NDArray[np.float64]


def compensator_gain(inc_measured: F, options: SimOptions) -> F:
    """K_b(β̂) for the BPI, 1 for the PI. Shape ``(n,)``."""
    if options.controller == "pi":
        return np.ones_like(np.asarray(inc_measured, float))
    return bpi_gain(0.5 * math.pi - np.asarray(inc_measured, float), options.compensator_terms)


def equilibrium_integrators(batch: Batch, options: SimOptions) -> tuple[F, F]:
    """Integrator states (∫e_inc, ∫e_azi) at t = 0.

    ``init = "equilibrium"``: the initial attitude is an equilibrium under the sample's own
    disturbances (θ̇ = 0 with zero error): U_inc = α sin θ_inc0 / K_dls, U_azi = V_tr / K_dls,
    and Ũ_azi = U_azi / K_b(β_0). ``init = "zero"``: both zero. Where an integral gain is zero
    the integrator cannot hold the equilibrium and starts at zero.
    """
    n = batch.n
    if options.init == "zero":
        return np.zeros(n), np.zeros(n)
    u_inc = batch.drop * np.sin(batch.inc0) / batch.kdls
    u_azi = batch.turn / batch.kdls
    u_azi_tilde = u_azi / compensator_gain(batch.inc0, options)
    with np.errstate(divide="ignore", invalid="ignore"):
        i_inc = np.where(batch.kii != 0, u_inc / batch.kii, 0.0)
        i_azi = np.where(batch.kia != 0, u_azi_tilde / batch.kia, 0.0)
    return i_inc, i_azi


def saturate(u_inc: F, u_azi: F) -> tuple[F, F, NDArray[np.bool_]]:
    """Clip D = √(U_inc² + U_azi²) to 1 by scaling both together.

    Returns (U_inc, U_azi, saturated)."""
    d = np.hypot(u_inc, u_azi)
    sat = d > 1.0
    scale = np.where(sat, 1.0 / np.where(sat, d, 1.0), 1.0)
    return u_inc * scale, u_azi * scale, sat


def control_law(
    e_inc: F, e_azi: F, i_inc: F, i_azi: F, inc_measured: F, batch: Batch, options: SimOptions
) -> tuple[F, F, NDArray[np.bool_]]:
    """Virtual controls (U_inc, U_azi) and the saturation flag (all False without saturation)."""
    u_inc = batch.kpi * e_inc + batch.kii * i_inc
    u_azi = compensator_gain(inc_measured, options) * (batch.kpa * e_azi + batch.kia * i_azi)
    if options.saturate:
        return saturate(u_inc, u_azi)
    return u_inc, u_azi, np.zeros(np.shape(u_inc), dtype=bool)


def integrator_rates(
    e_inc: F, e_azi: F, u_inc: F, u_azi: F, saturated: NDArray[np.bool_]
) -> tuple[F, F]:
    """d/dt of (∫e_inc, ∫e_azi) with conditional-integration anti-windup.

    While saturated, a channel's integrator freezes when its error has the sign of its
    control (integrating would deepen the saturation); otherwise it integrates e.
    """
    freeze_inc = saturated & (e_inc * u_inc > 0)
    freeze_azi = saturated & (e_azi * u_azi > 0)
    return np.where(freeze_inc, 0.0, e_inc), np.where(freeze_azi, 0.0, e_azi)


def toolface_duty(u_inc: F, u_azi: F) -> tuple[F, F]:
    """The virtual control → (toolface U_tf = atan2(U_azi, U_inc), duty D = √(U_inc²+U_azi²))."""
    return np.arctan2(u_azi, u_inc), np.hypot(u_inc, u_azi)


def sliding_integrator_scale(
    e_inc: F,
    e_azi: F,
    i_inc: F,
    i_azi: F,
    inc_measured: F,
    dinc_measured: F,
    dazi_measured: F,
    freeze_inc: NDArray[np.bool_],
    freeze_azi: NDArray[np.bool_],
    batch: Batch,
    options: SimOptions,
) -> tuple[F, F, F]:
    """The equivalent-control scale σ of the freezing integrators on D = 1, shape ``(n,)``.

    With the *unclipped* controls U_inc = k_pi e_inc + k_ii I_inc and
    U_azi = K_b(θ̂_inc)·(k_pa e_azi + k_ia I_azi), e = r − θ̂ (θ̂ the delayed measurement,
    rad; its rates ``dinc_measured``, ``dazi_measured`` in rad/min), and the freezing
    channels' integrators running at σ e (the others at e),

        ½ d(D²)/dt = U_inc U̇_inc + U_azi U̇_azi = r₀ + σ (r₁ − r₀),

    affine in σ. Returns ``(σ, r₀, r₁)``: r₀ (1/min) the rate with the freezing channels
    frozen, r₁ with them integrating, σ = −r₀ / (r₁ − r₀) the scale that keeps D = 1
    (NaN where no channel freezes, r₁ = r₀). The state slides on D = 1 exactly when
    r₀ < 0 < r₁, i.e. σ ∈ (0, 1) (module docstring).
    """
    e_inc, e_azi = np.asarray(e_inc, float), np.asarray(e_azi, float)
    th = np.asarray(inc_measured, float)
    u_inc = batch.kpi * e_inc + batch.kii * np.asarray(i_inc, float)
    u_tilde = batch.kpa * e_azi + batch.kia * np.asarray(i_azi, float)
    k_b = compensator_gain(th, options)
    if options.controller == "pi":
        dk_b = np.zeros_like(th)
    else:
        # K_b = 1/P(β²), β = π/2 − θ̂_inc: dK_b/dt = P'(β²)·2β·θ̂̇_inc / P²
        beta = 0.5 * math.pi - th
        b2 = beta * beta
        dpoly = np.zeros_like(th)
        for k, c in enumerate(sec_coefficients(options.compensator_terms)):
            if k > 0:
                dpoly = dpoly + k * float(c) * b2 ** (k - 1)
        dk_b = dpoly * 2.0 * beta * np.asarray(dinc_measured, float) * k_b * k_b
    u_azi = k_b * u_tilde
    fi = np.asarray(freeze_inc, bool)
    fa = np.asarray(freeze_azi, bool)
    a_inc = -batch.kpi * np.asarray(dinc_measured, float)
    a_azi = dk_b * u_tilde - k_b * batch.kpa * np.asarray(dazi_measured, float)
    g_inc = batch.kii * e_inc  # U̇_inc per unit of integration
    g_azi = k_b * batch.kia * e_azi
    r0 = u_inc * (a_inc + np.where(fi, 0.0, g_inc)) + u_azi * (a_azi + np.where(fa, 0.0, g_azi))
    r1 = u_inc * (a_inc + g_inc) + u_azi * (a_azi + g_azi)
    den = r1 - r0
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.where(den != 0.0, -r0 / np.where(den != 0.0, den, 1.0), np.nan)
    return sigma, r0, r1
