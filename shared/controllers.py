"""PI and BPI attitude controllers (SPEC §4), vectorised over samples.

    U_inc = k_pi e_inc + k_ii ∫e_inc          e = r − θ_measured
    Ũ_azi = k_pa e_azi + k_ia ∫e_azi
    PI:  U_azi = Ũ_azi          BPI:  U_azi = K_b(β̂) Ũ_azi,  K_b = 1/Σ_{n<N_c} s_n β̂^{2n}

β̂ = π/2 − θ_inc,measured. The functions here are the single definition of the control
law; simulators that compile their own kernels (numba) must agree with them (tested).
Every array argument has shape ``(n,)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.series import bpi_gain
from bpicert.shared.simulation import Batch, SimOptions

__all__ = [
    "compensator_gain",
    "equilibrium_integrators",
    "control_law",
    "saturate",
    "integrator_rates",
    "toolface_duty",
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
    """Clip D = √(U_inc² + U_azi²) to 1 by scaling both together; returns (U_inc, U_azi, saturated)."""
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
    """The virtual control → (toolface U_tf = atan2(U_azi, U_inc), duty cycle D = √(U_inc²+U_azi²))."""
    return np.arctan2(u_azi, u_inc), np.hypot(u_inc, u_azi)
