"""Periodic parameter trajectories of the azimuth loop and their monodromy matrices.

The falsifier (:mod:`.falsify`) looks for an admissible periodic β(t) that destabilises
ẋ = A(f(β(t))) x (paper eq. 28). This module is the machinery it searches with and verifies
by: the trapezoid family of β(t), a fast monodromy on precomputed ramp propagators, and an
independent ``solve_ivp`` flow.

Trapezoid wave (:class:`Trajectory`): dwell ``dwell_lo`` at β_lo, ramp up to β_hi at exactly
the maximal rate a, dwell ``dwell_hi`` at β_hi, ramp down at rate a (period T = dwell_lo +
dwell_hi + 2(β_hi − β_lo)/a). The slopes are continuous ramps, never staircase steps, so
|β̇| ≤ a holds.

Fast monodromy (:class:`RampGrid`): in balanced, time-scaled coordinates (z = diag(1, √a₁)⁻¹x,
time unit 1/√a₁) the loop is [[0, −1], [p, −κp]] with κ = a₂/√a₁. The max-rate ramp
propagators are precomputed on a β grid refined towards π/2 (where f blows up) with a
4th-order Magnus step, so a candidate's Φ(T) costs a few 2×2 exponentials, each in closed form
(:func:`expm2`).

Independent flow (:func:`flow`, :func:`monodromy`): ``solve_ivp`` segment by segment, split
at every kink of β(t), in scaled time for conditioning; shares nothing with the grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from bpicert.shared.lmi.result import AzimuthLoop
from bpicert.shared.model.series import lpv_parameter

__all__ = ["Trajectory", "expm2", "RampGrid", "spectral_radius", "flow", "monodromy"]

F = NDArray[np.float64]
_G = math.sqrt(3.0) / 6.0  # Gauss–Legendre nodes at 1/2 ∓ √3/6


@dataclass(frozen=True, slots=True)
class Trajectory:
    """One period of the trapezoid wave β(t) (rad, min, rad/min); starts at β_lo at t = 0."""

    beta_lo: float
    beta_hi: float
    dwell_lo: float
    dwell_hi: float
    rate: float

    @property
    def ramp(self) -> float:
        return (self.beta_hi - self.beta_lo) / self.rate

    @property
    def period(self) -> float:
        return self.dwell_lo + self.dwell_hi + 2.0 * self.ramp

    def beta(self, t: F) -> F:
        """β(t) for t (min) of any shape, periodic."""
        s = np.mod(np.asarray(t, float), self.period)
        t1 = self.dwell_lo
        t2 = t1 + self.ramp
        t3 = t2 + self.dwell_hi
        up = self.beta_lo + self.rate * (s - t1)
        down = self.beta_hi - self.rate * (s - t3)
        return np.where(
            s < t1, self.beta_lo, np.where(s < t2, up, np.where(s < t3, self.beta_hi, down))
        )

    def samples(self, n: int = 401) -> tuple[F, F]:
        """(t, β) over one period, shape (n,) each."""
        t = np.linspace(0.0, self.period, n)
        return t, self.beta(t)


def _scale(loop: AzimuthLoop) -> tuple[float, float]:
    """(√a₁, a₂/√a₁): in z, τ = √a₁ t the loop is [[0, −1], [p, −κp]] with κ = a₂/√a₁."""
    r = math.sqrt(loop.a1)
    return r, loop.a2 / r


def _a_scaled(p: F, kappa: float) -> F:
    p = np.asarray(p, float)
    out = np.zeros(p.shape + (2, 2))
    out[..., 0, 1] = -1.0
    out[..., 1, 0] = p
    out[..., 1, 1] = -kappa * p
    return out


def expm2(m: F) -> F:
    """exp of stacked real 2×2 matrices, shape (..., 2, 2), in closed form.

    exp(M) = e^μ (c(q) I + s(q) (M − μI)) with μ = tr/2, q = μ² − det, c = cosh √q and
    s = sinh √q / √q (cos, sin for q < 0); scipy's Padé ``expm`` costs ~100× more per call on
    these tiny matrices, and the search evaluates millions of them.
    """
    m = np.asarray(m, float)
    mu = 0.5 * (m[..., 0, 0] + m[..., 1, 1])
    det = m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]
    q = mu * mu - det
    r = np.sqrt(np.abs(q))
    small = r < 1e-6
    rs = np.where(small, 1.0, r)
    c = np.where(q >= 0, np.cosh(r), np.cos(r))
    sq = np.where(q >= 0, np.sinh(rs) / rs, np.sin(rs) / rs)
    s = np.where(small, 1.0 + q / 6.0, sq)
    e = np.exp(mu)
    out = (e * s)[..., None, None] * m
    diag = e * (c - s * mu)
    out[..., 0, 0] += diag
    out[..., 1, 1] += diag
    return out


def _magnus(a1: F, a2: F, tau: F) -> F:
    """exp of the 4th-order Magnus term of one step; a1, a2 at the Gauss nodes in time order."""
    tau = np.asarray(tau, float)[..., None, None]
    comm = a2 @ a1 - a1 @ a2
    return expm2(0.5 * tau * (a1 + a2) + (math.sqrt(3.0) / 12.0) * tau**2 * comm)


class RampGrid:
    """Max-rate ramp propagators of one loop on a β grid ending at β̄ (scaled coordinates)."""

    def __init__(
        self, loop: AzimuthLoop, beta_bar: float, *, dbeta: float = 2e-3, frac: float = 0.02
    ):
        self.loop = loop
        self.sqrt_a1, self.kappa = _scale(loop)
        self.rate = loop.build_rate / self.sqrt_a1  # dβ/dτ at the maximal rate
        nodes = [0.0]
        while nodes[-1] < beta_bar:
            nodes.append(nodes[-1] + min(dbeta, frac * (0.5 * math.pi - nodes[-1])))
        nodes[-1] = beta_bar
        self.nodes = np.array(nodes)
        self.up_cum, self.down_cum = self._cumulative(self.nodes[:-1], self.nodes[1:])

    def p(self, beta: F) -> F:
        """p = f(β) of the grid's loop, elementwise."""
        return lpv_parameter(beta, self.loop.controller, self.loop.compensator_terms)

    def _steps(self, b0: F, b1: F) -> tuple[F, F]:
        """Up (b0 → b1) and down (b1 → b0) propagators over [b0, b1], shape (m, 2, 2)."""
        d = b1 - b0
        lo = _a_scaled(self.p(b0 + (0.5 - _G) * d), self.kappa)
        hi = _a_scaled(self.p(b0 + (0.5 + _G) * d), self.kappa)
        tau = d / self.rate
        return _magnus(lo, hi, tau), _magnus(hi, lo, tau)

    def _cumulative(self, b0: F, b1: F) -> tuple[F, F]:
        up, down = self._steps(b0, b1)
        n = len(b0) + 1
        psi = np.empty((n, 2, 2))
        xi = np.empty((n, 2, 2))
        psi[0] = xi[0] = np.eye(2)
        for k in range(1, n):
            psi[k] = up[k - 1] @ psi[k - 1]  # state at β_0 → state at β_k
            xi[k] = xi[k - 1] @ down[k - 1]  # state at β_k → state at β_0
        return psi, xi

    def psi_xi(self, beta: F) -> tuple[F, F]:
        """Ψ(β) (β_0 → β along the up ramp) and Ξ(β) (β → β_0 down), shape (m, 2, 2)."""
        beta = np.clip(np.atleast_1d(np.asarray(beta, float)), 0.0, self.nodes[-1])
        k = np.clip(np.searchsorted(self.nodes, beta, side="right") - 1, 0, len(self.nodes) - 1)
        bk = self.nodes[k]
        up, down = self._steps(bk, np.maximum(beta, bk + 1e-300))
        return up @ self.up_cum[k], self.down_cum[k] @ down

    def monodromy(self, beta_lo: F, beta_hi: F, tau_lo: F, tau_hi: F) -> F:
        """Φ(T) for stacked shapes (m,), scaled dwell times; shape (m, 2, 2)."""
        b = np.concatenate([np.atleast_1d(beta_lo), np.atleast_1d(beta_hi)])
        psi, xi = self.psi_xi(b)
        m = len(b) // 2
        up = psi[m:] @ np.linalg.inv(psi[:m])
        down = np.linalg.inv(xi[:m]) @ xi[m:]
        e_lo = expm2(
            _a_scaled(self.p(b[:m]), self.kappa) * np.asarray(tau_lo, float)[..., None, None]
        )
        e_hi = expm2(
            _a_scaled(self.p(b[m:]), self.kappa) * np.asarray(tau_hi, float)[..., None, None]
        )
        return down @ e_hi @ up @ e_lo


def spectral_radius(phi: F) -> F:
    """max |λ| of stacked matrices, shape (..., 2, 2) → (...)."""
    return np.max(np.abs(np.linalg.eigvals(phi)), axis=-1)


def flow(
    loop: AzimuthLoop,
    traj: Trajectory,
    x0: F,
    *,
    periods: int = 1,
    method: str = "DOP853",
    rtol: float = 1e-12,
) -> F:
    """x(periods·T) of ẋ = A(f(β(t))) x from x(0) = x0 by ``solve_ivp``, split at every kink.

    x0 has shape (2,) or (2, k) (several initial states at once), in x = [e_aa, θ_azi].
    Independent of :class:`RampGrid`; integrated in scaled time (1/√a₁) for conditioning.
    """
    r, kappa = _scale(loop)
    d = np.diag([1.0, r])
    z = np.linalg.solve(d, np.asarray(x0, float))
    shape = z.shape
    knots = np.cumsum([0.0, traj.dwell_lo, traj.ramp, traj.dwell_hi, traj.ramp]) * r
    n_col = 1 if z.ndim == 1 else shape[1]

    def rhs(tau: float, y: F) -> F:
        p = float(
            lpv_parameter(traj.beta(np.array(tau / r)), loop.controller, loop.compensator_terms)
        )
        return (_a_scaled(np.array(p), kappa) @ y.reshape(2, n_col)).ravel()

    y = z.ravel()
    for k in range(periods):
        off = k * knots[-1]
        for t0, t1 in zip(knots[:-1], knots[1:], strict=True):
            if t1 <= t0:
                continue
            atol = rtol * 1e-2 * max(float(np.abs(y).max()), 1e-300)
            sol = solve_ivp(rhs, (off + t0, off + t1), y, method=method, rtol=rtol, atol=atol)
            if not sol.success:
                raise RuntimeError(f"solve_ivp {method} failed: {sol.message}")
            y = sol.y[:, -1]
    return d @ y.reshape(shape)


def monodromy(
    loop: AzimuthLoop, traj: Trajectory, *, method: str = "DOP853", rtol: float = 1e-12
) -> F:
    """Φ(T) in the loop's own coordinates x = [e_aa, θ_azi], shape (2, 2) (see :func:`flow`)."""
    return flow(loop, traj, np.eye(2), method=method, rtol=rtol)
