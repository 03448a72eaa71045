"""Exponential stability of the inclination loop (paper §4, docs/lmi.md).

The inclination loop with the PI law is LTI: x = [e_ai, θ_inc], A = [[0, −1], [k_ii a,
−k_pi a]], characteristic polynomial s² + k_pi a s + k_ii a, so it is exponentially stable
iff k_pi > 0 and k_ii > 0 (Routh–Hurwitz for degree 2). This module reports the eigenvalues
and a Lyapunov certificate P (AᵀP + PA = −I solved in balanced coordinates), checked
exactly in rational arithmetic like every other certificate; ``gain_reading="deg"`` applies
the gains to errors in degrees (gains × 180/π per radian, docs/model.md §4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bpicert.shared import paper
from bpicert.shared.errors import SpecError
from bpicert.shared.lmi.numerics import (
    balance_for,
    check_blocks,
    loop_matrix,
    num,
)

__all__ = ["InclinationCheck", "inclination_loop_check"]


@dataclass(frozen=True, slots=True)
class InclinationCheck:
    """eigenvalues : (2,) complex, 1/min; P : (2, 2) in original coordinates;
    margins : smallest float eigenvalues of P and −(AᵀP + PA) (balanced coordinates);
    certified : the exact check of both blocks passed."""

    build_rate: float
    kpi: float
    kii: float
    gain_reading: str
    exponentially_stable: bool
    certified: bool
    eigenvalues: np.ndarray
    decay_rate_per_min: float
    P: np.ndarray = field(repr=False)
    margins: dict[str, float] = field(default_factory=dict)

    def to_row(self) -> dict[str, object]:
        return {
            "build_rate": self.build_rate, "kpi": self.kpi, "kii": self.kii,
            "gain_reading": self.gain_reading,
            "exponentially_stable": self.exponentially_stable, "certified": self.certified,
            "decay_rate_per_min": self.decay_rate_per_min,
            **{f"margin_{k}": v for k, v in self.margins.items()},
        }


def inclination_loop_check(build_rate: float, kpi: float = paper.GAINS["kpi"],
                           kii: float = paper.GAINS["kii"],
                           gain_reading: str = "rad") -> InclinationCheck:
    """Check exponential stability of the inclination loop and certify it.

    Parameters
    ----------
    build_rate : a = V_rop·K_dls in rad/min (> 0).
    kpi, kii : PI gains acting on errors in radians (``gain_reading="rad"``) or degrees.
    gain_reading : ``"rad"`` or ``"deg"``.
    """
    if not (math.isfinite(build_rate) and build_rate > 0):
        raise SpecError("build_rate", build_rate, "a finite build rate > 0 rad/min")
    if gain_reading not in ("rad", "deg"):
        raise SpecError("gain_reading", gain_reading, "'rad' or 'deg'")
    scale = 180.0 / math.pi if gain_reading == "deg" else 1.0
    c1, c2 = kii * scale * build_rate, kpi * scale * build_rate  # A = [[0, −1], [c1, −c2]]
    A = loop_matrix(c1, c2, 1.0)
    eig = np.linalg.eigvals(A)
    stable = bool(c1 > 0 and c2 > 0)  # Routh–Hurwitz, exact for degree 2
    decay = float(-np.max(eig.real))
    P = np.full((2, 2), math.nan)
    margins: dict[str, float] = {}
    certified = False
    if stable:
        from scipy.linalg import solve_continuous_lyapunov

        bal = balance_for(c1, c2, 1.0, 1.0)
        a_bal = bal.matrix(A)
        p_bal = solve_continuous_lyapunov(a_bal.T, -np.eye(2))
        p_bal = 0.5 * (p_bal + p_bal.T)

        def build(exact: bool) -> dict[str, np.ndarray]:
            a = bal.matrix(loop_matrix(num(c1, exact), num(c2, exact), num(1.0, exact)))
            p = num(p_bal, exact)
            return {"P": p, "lyapunov": -(a.T @ p + p @ a)}

        certified, margins = check_blocks(build)
        P = bal.lyapunov_to_original(p_bal)
    return InclinationCheck(build_rate=build_rate, kpi=kpi, kii=kii, gain_reading=gain_reading,
                            exponentially_stable=stable, certified=certified, eigenvalues=eig,
                            decay_rate_per_min=decay, P=P, margins=margins)
