"""Plant models of the directional-drilling tool (docs/model.md §2).

Four descriptions of the same kinematics, from exact to approximate:

- :func:`nonlinear_rates` — Panchal's kinematic model in toolface/curvature form (eqs. 2–3);
- :func:`virtual_rates` — the same after the virtual-control change of variables (eqs. 4–5);
- :class:`LinearModel` — linearised about (θ̂_inc, Û_azi) (eqs. 6–7);
- :class:`BilinearModel` — the Carleman bilinearisation in the generic form of eq. 1,
  ẋ = A x + (B + Σ_i x_i M_i) u, built by :func:`carleman` for any number of series terms N.

The Carleman states are powers of β = π/2 − θ_inc (the series is in β):
z = [β, β², …, β^{2N−2}, θ_azi], with d(β^k)/dt = −k a U_inc β^{k−1} and
θ̇_azi = a U_azi Σ_{n<N} s_n β^{2n}. N = 1 keeps sec β ≈ 1 and is the linear model at π/2.

Experiment E1, which compares them, lives in :mod:`bpicert.shared.experiments`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bpicert.shared.errors import SpecError
from bpicert.shared.model.series import sec_coefficients

__all__ = [
    "nonlinear_rates",
    "virtual_rates",
    "LinearModel",
    "linearised",
    "BilinearModel",
    "carleman",
]

F = NDArray[np.float64]


def nonlinear_rates(
    inc: ArrayLike,
    u_tf: ArrayLike,
    u_dls: ArrayLike,
    rop: ArrayLike,
    drop: ArrayLike = 0.0,
    turn: ArrayLike = 0.0,
) -> tuple[F, F]:
    """(θ̇_inc, θ̇_azi) of the nonlinear kinematic model (eqs. 2–3), rad/min.

    Parameters
    ----------
    inc : rad           θ_inc (the rates do not depend on θ_azi)
    u_tf : rad          toolface angle U_tf
    u_dls : rad/m       commanded curvature U_dls = D K_dls
    rop : m/min         V_rop
    drop : rad/m        α; the drop-rate disturbance is V_dr = α sin θ_inc
    turn : rad/m        V_tr, turn-rate bias

    All arguments broadcast against each other.
    """
    inc = np.asarray(inc, float)
    d_inc = np.asarray(rop) * (np.asarray(u_dls) * np.cos(u_tf) - np.asarray(drop) * np.sin(inc))
    d_azi = np.asarray(rop) / np.sin(inc) * (np.asarray(u_dls) * np.sin(u_tf) - np.asarray(turn))
    return d_inc, d_azi


def virtual_rates(
    inc: ArrayLike,
    u_inc: ArrayLike,
    u_azi: ArrayLike,
    rop: ArrayLike,
    kdls: ArrayLike,
    drop: ArrayLike = 0.0,
    turn: ArrayLike = 0.0,
) -> tuple[F, F]:
    """(θ̇_inc, θ̇_azi) in virtual controls (eqs. 4–5).

    θ̇_inc = a U_inc − V_rop V_dr,  θ̇_azi = (a U_azi − V_rop V_tr) / sin θ_inc, a = V_rop K_dls.

    Identical to :func:`nonlinear_rates` with U_tf = atan2(U_azi, U_inc) and
    U_dls = K_dls √(U_inc² + U_azi²). Units as there; U_inc, U_azi dimensionless.
    """
    inc = np.asarray(inc, float)
    rop = np.asarray(rop, float)
    a = rop * np.asarray(kdls)
    d_inc = a * np.asarray(u_inc) - rop * np.asarray(drop) * np.sin(inc)
    d_azi = (a * np.asarray(u_azi) - rop * np.asarray(turn)) / np.sin(inc)
    return d_inc, d_azi


@dataclass(frozen=True, slots=True)
class LinearModel:
    """ẋ_inc = a u_inc, ẋ_azi = c x_inc + b u_azi (eqs. 6–7); a, b, c in rad/min."""

    a: float
    b: float
    c: float

    @property
    def matrices(self) -> tuple[F, F]:
        """(A, B) of ẋ = A x + B u with x = [x_inc, x_azi], u = [u_inc, u_azi]."""
        return np.array([[0.0, 0.0], [self.c, 0.0]]), np.array([[self.a, 0.0], [0.0, self.b]])


def linearised(a: float, inc_hat: float = math.pi / 2, u_azi_hat: float = 0.0) -> LinearModel:
    """Panchal's linearisation about (θ̂_inc, Û_azi): b = a csc θ̂_inc, c = −b cot θ̂_inc Û_azi."""
    b = a / math.sin(inc_hat)
    # cot(π/2) evaluates to 6e-17, not 0: c is then ~1e-19 a, negligible but not exactly 0
    c = -b * (math.cos(inc_hat) / math.sin(inc_hat)) * u_azi_hat
    return LinearModel(a=a, b=b, c=c)


@dataclass(frozen=True, slots=True)
class BilinearModel:
    """ẋ = A x + (B + Σ_i x_i M_i) u (eq. 1), x of length n_x = 2N − 1, u = [U_inc, U_azi].

    Attributes
    ----------
    n_terms : int        N, the number of secant-series terms kept
    a : float            V_rop K_dls, rad/min
    A : (n_x, n_x)       drift (zero for this plant)
    B : (n_x, 2)         input matrix
    M : (n_x, n_x, 2)    M[i] multiplies x_i u
    """

    n_terms: int
    a: float
    A: F
    B: F
    M: F

    @property
    def n_x(self) -> int:
        return int(self.A.shape[0])

    def rates(self, x: F, u: F) -> F:
        """ẋ for a state ``x`` (n_x,) and input ``u`` (2,), straight from (A, B, M)."""
        return self.A @ x + (self.B + np.tensordot(x, self.M, axes=1)) @ u

    def state(self, inc: float, azi: float) -> F:
        """The Carleman state z = [β, …, β^{2N−2}, θ_azi] of an attitude (rad)."""
        beta = 0.5 * math.pi - inc
        return np.array([beta**k for k in range(1, 2 * self.n_terms - 1)] + [azi])

    @staticmethod
    def inclination(x: F) -> F:
        """θ_inc = π/2 − x_0 (x: (n_x,) or (n_x, n_t)); only defined for N ≥ 2."""
        return 0.5 * math.pi - np.asarray(x)[0]


def carleman(a: float, n_terms: int) -> BilinearModel:
    """The Carleman bilinear model with ``n_terms`` series terms (exact s_n, eq. 13).

    Rows 0 … 2N−3 hold β^k (k = 1 … 2N−2), the last row θ_azi:

    - B[0, 0] = −a (dβ/dt = −a U_inc), B[azi, 1] = a s_0;
    - M[k−1][k, 0] = −(k+1) a for β^{k+1} (k + 1 ≤ 2N − 2);
    - M[2n−1][azi, 1] = a s_n for the even powers β^{2n}, 1 ≤ n < N.
    """
    if not (isinstance(n_terms, int) and n_terms >= 1):
        raise SpecError("n_terms", n_terms, "an integer >= 1")
    s = [float(c) for c in sec_coefficients(n_terms)]
    n_pow = 2 * n_terms - 2
    n_x = n_pow + 1
    azi = n_x - 1
    A = np.zeros((n_x, n_x))
    B = np.zeros((n_x, 2))
    M = np.zeros((n_x, n_x, 2))
    B[azi, 1] = a * s[0]
    if n_pow >= 1:
        B[0, 0] = -a
    for k in range(1, n_pow + 1):
        if k + 1 <= n_pow:
            M[k - 1, k, 0] = -(k + 1) * a
        if k % 2 == 0:
            M[k - 1, azi, 1] = a * s[k // 2]
    return BilinearModel(n_terms=n_terms, a=a, A=A, B=B, M=M)
