"""What every LMI notion returns, the one status vocabulary, and the notion registry.

Status (SPEC §7, STYLE 4): ``certified`` only after the a-posteriori check of the
returned matrices; ``not-certified`` when the LMI is infeasible (a result); ``inaccurate``
when the solver's answer could not be confirmed; ``solver-error`` when the solver failed.
Neither of the last two is ever a pass.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from bpicert.shared.series import lpv_parameter

__all__ = ["LmiStatus", "SolverStats", "LmiResult", "AzimuthLoop", "NOTIONS", "notion_names"]


class LmiStatus(str, Enum):
    CERTIFIED = "certified"
    NOT_CERTIFIED = "not-certified"
    INACCURATE = "inaccurate"
    SOLVER_ERROR = "solver-error"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True, slots=True)
class SolverStats:
    """Solver statistics accumulated over a notion's bisection."""

    solver: str = ""
    n_solves: int = 0
    solve_time_s: float = 0.0  # wall time of the whole notion (compile + all solves + checks)
    setup_time_s: float = 0.0  # compile time (cvxpy canonicalisation), paid once
    iterations: int = 0  # summed interior-point iterations
    raw_status: str = ""  # last raw solver status string


@dataclass(frozen=True, slots=True)
class AzimuthLoop:
    """The azimuth loop x = [e_aa, θ_azi], A(p) = [[0, −1], [a₁p, −a₂p]] (paper eq. 28).

    build_rate a = V_rop·K_dls in rad/min; a₁ = k_ia·a, a₂ = k_pa·a; p = f(β) with
    f = 1/(cos β Σ_{n<N_c} s_n β^{2n}) for the BPI and 1/cos β for the PI.
    """

    build_rate: float
    kpa: float = 0.13
    kia: float = 0.01
    controller: str = "bpi"
    compensator_terms: int = 3

    @property
    def a1(self) -> float:
        return self.kia * self.build_rate

    @property
    def a2(self) -> float:
        return self.kpa * self.build_rate

    def A(self, p: float) -> np.ndarray:  # noqa: N802 - the paper's name
        return np.array([[0.0, -1.0], [self.a1 * p, -self.a2 * p]])

    def p_of_beta(self, beta: float) -> float:
        return float(lpv_parameter(beta, self.controller, self.compensator_terms))


@dataclass(frozen=True, slots=True)
class LmiResult:
    """One notion's answer for one loop.

    beta_max_rad : the largest certified β̄ (NaN when nothing is certified);
    p_bar : p at β̄; margins : the a-posteriori check's smallest eigenvalue margins (name →
    value, positive means satisfied); matrices : the certificate (name → array);
    extra : notion-specific values (``delay_max_min``, ``beta_unstable_rad``, ``xi`` …).
    """

    notion: str
    loop: AzimuthLoop
    status: LmiStatus
    beta_max_rad: float = math.nan
    p_bar: float = math.nan
    margins: dict[str, float] = field(default_factory=dict)
    stats: SolverStats = field(default_factory=SolverStats)
    matrices: dict[str, np.ndarray] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    message: str = ""

    @property
    def inclination_min_deg(self) -> float:
        """The smallest certified inclination π/2 − β̄ in degrees."""
        return math.degrees(0.5 * math.pi - self.beta_max_rad)

    def to_row(self) -> dict[str, Any]:
        """A flat dict for ``lmi.parquet`` (matrices as nested lists)."""
        row: dict[str, Any] = {
            "notion": self.notion,
            **{f"loop_{k}": v for k, v in asdict(self.loop).items()},
            "status": self.status.value,
            "beta_max_rad": self.beta_max_rad,
            "p_bar": self.p_bar,
            "inclination_min_deg": self.inclination_min_deg,
            "message": self.message,
            **{f"stat_{k}": v for k, v in asdict(self.stats).items()},
            **{f"margin_{k}": v for k, v in self.margins.items()},
        }
        for k, v in self.extra.items():
            if isinstance(v, (int, float, str, bool)) or v is None:
                row[k] = v
        return row


#: notion name -> "module:function"; every function has the signature
#: ``fn(loop: AzimuthLoop, **options) -> LmiResult`` and is imported on first use.
NOTIONS: dict[str, str] = {
    "quadratic-grid": "bpicert.shared.lmi.quadratic:quadratic_grid",
    "quadratic-polytope": "bpicert.shared.lmi.quadratic:quadratic_polytope",
    "quadratic-affine": "bpicert.shared.lmi.quadratic:quadratic_affine",
    "pdl-affine": "bpicert.shared.lmi.pdl:pdl_affine",
    "rate-polytope-paper": "bpicert.shared.lmi.rate:rate_polytope_paper",
    "rate-polytope": "bpicert.shared.lmi.rate:rate_polytope",
    "delay-margin": "bpicert.shared.lmi.delay_margin:delay_margin",
    "delay-wirtinger": "bpicert.shared.lmi.wirtinger:delay_wirtinger",
    "delay-jensen": "bpicert.shared.lmi.wirtinger:delay_jensen",
    "falsify-rate": "bpicert.shared.lmi.falsify:falsify_rate",
}


def notion_names() -> list[str]:
    return list(NOTIONS)
