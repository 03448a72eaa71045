"""What every LMI notion returns, the one status vocabulary, and the notion registry.

Status (docs/lmi.md §3): ``certified`` only after the a-posteriori check of the
returned matrices; ``not-certified`` when the LMI is infeasible (a result); ``inaccurate``
when the solver's answer could not be confirmed; ``solver-error`` when the solver failed.
Neither of the last two is ever a pass.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from bpicert.shared import paper
from bpicert.shared.model.series import lpv_parameter, sec_coefficients

__all__ = ["LmiStatus", "SolverStats", "LmiResult", "AzimuthLoop", "NOTIONS", "notion_names"]


class LmiStatus(StrEnum):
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
    kpa: float = paper.GAINS["kpa"]
    kia: float = paper.GAINS["kia"]
    controller: str = "bpi"
    compensator_terms: int = paper.COMPENSATOR_TERMS

    @property
    def a1(self) -> float:
        return self.kia * self.build_rate

    @property
    def a2(self) -> float:
        return self.kpa * self.build_rate

    def A(self, p: float) -> np.ndarray:
        return np.array([[0.0, -1.0], [self.a1 * p, -self.a2 * p]])

    def p_of_beta(self, beta: float) -> float:
        return float(lpv_parameter(beta, self.controller, self.compensator_terms))

    def validate(self) -> AzimuthLoop:
        """Raise a SpecError naming the first field outside its domain; return self."""
        from bpicert.shared.errors import SpecError

        if not (math.isfinite(self.build_rate) and self.build_rate > 0):
            raise SpecError("build_rate", self.build_rate, "a finite build rate > 0 rad/min")
        for name in ("kpa", "kia"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise SpecError(name, value, "a finite gain >= 0")
        if self.controller not in ("bpi", "pi"):
            raise SpecError("controller", self.controller, "'bpi' or 'pi'")
        if not (isinstance(self.compensator_terms, int) and self.compensator_terms >= 1):
            raise SpecError("compensator_terms", self.compensator_terms, "an integer >= 1")
        return self

    def dp_dbeta(self, beta: np.ndarray | float) -> np.ndarray:
        """df/dβ, analytically (finite differences are far off near β = π/2).

        PI: sec β tan β.  BPI: f = 1/g, g = cos β · S(β), S = Σ_{n<N_c} s_n β^{2n}, so
        f' = (sin β · S − cos β · S') / g².
        """
        b = np.asarray(beta, dtype=float)
        if self.controller == "pi":
            return np.tan(b) / np.cos(b)
        coeffs = [float(c) for c in sec_coefficients(self.compensator_terms)]
        b2 = b * b
        s = np.zeros_like(b)
        ds = np.zeros_like(b)
        for n, c in enumerate(coeffs):
            s = s + c * b2**n
            if n:
                ds = ds + 2 * n * c * b ** (2 * n - 1)
        g = np.cos(b) * s
        return (np.sin(b) * s - np.cos(b) * ds) / (g * g)

    def parameter_range(self, beta_bar: float, n_grid: int = 2049) -> tuple[float, float, float]:
        """(p_min, p_max, ṗ_max) over β ∈ [0, β̄], ṗ_max = max|df/dβ| · a in 1/min.

        f is increasing for the PI and for the BPI orders checked (N_c = 1…8), but this does
        not assume it: a dense grid plus the endpoints is searched and, when the extreme is
        interior, refined by a bounded scalar search, so the polytope vertices are the true
        min/max of f over the interval.
        """
        if beta_bar <= 0:
            p0 = self.p_of_beta(0.0)
            return p0, p0, abs(float(self.dp_dbeta(0.0))) * self.build_rate
        grid = np.linspace(0.0, beta_bar, n_grid)
        p = np.asarray(lpv_parameter(grid, self.controller, self.compensator_terms))
        dp = np.abs(self.dp_dbeta(grid))
        p_min = float(p.min())
        p_max = float(p.max())
        dp_max = float(dp.max())
        if np.all(np.diff(p) >= 0):
            p_min, p_max = float(p[0]), float(p[-1])
        else:  # interior extremes: refine each around its grid argmin/argmax
            p_min = min(p_min, _refine(self.p_of_beta, grid, int(p.argmin())))
            p_max = max(p_max, -_refine(lambda b: -self.p_of_beta(b), grid, int(p.argmax())))
        j = int(dp.argmax())
        if 0 < j < n_grid - 1:
            dp_max = max(dp_max, -_refine(lambda b: -abs(float(self.dp_dbeta(b))), grid, j))
        return p_min, p_max, dp_max * self.build_rate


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


def _refine(fn: Any, grid: np.ndarray, j: int) -> float:
    """min of fn on [grid[j−1], grid[j+1]] (bounded Brent), never worse than fn(grid[j])."""
    from scipy.optimize import minimize_scalar

    lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, len(grid) - 1)]
    best = float(fn(float(grid[j])))
    if hi > lo:
        res = minimize_scalar(fn, bounds=(float(lo), float(hi)), method="bounded",
                              options={"xatol": 1e-12})
        best = min(best, float(res.fun))
    return best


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
