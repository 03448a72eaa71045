"""The paper's experiments that are not certification jobs: E1 and the invariance study.

- **E1** (paper Table 1, Figs. 3–4): the open-loop azimuth of the linear and bilinear
  (Carleman) models against the nonlinear kinematic model under a constant input;
  :func:`compare_models` runs it and :func:`l2_error` defines its norm.
- **Invariance study** (paper §5): the same set-point step started at several initial
  inclinations, one LFM sample each (:func:`invariance_study`); :func:`azimuth_spread`
  measures how far the normalised azimuth responses fan out.

Both are small, deterministic and run in one process; ``bpicert models compare`` prints E1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import simpson, solve_ivp

from bpicert.shared import paper
from bpicert.shared.errors import SolverFailure
from bpicert.shared.model.plant import carleman, linearised, nonlinear_rates
from bpicert.shared.sim.contract import Batch, SimOptions, SimResult

__all__ = [
    "E1",
    "E1_TERMS",
    "ModelComparison",
    "l2_error",
    "compare_models",
    "e1_trajectories",
    "INVARIANCE_INC0_RAD",
    "invariance_study",
    "azimuth_spread",
]

F = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class _E1:
    """Paper Table 1: V_rop = 100 ft/h, K_dls = 10°/100 ft, θ_inc(0) = 2.5 rad, U = (0.5, 0.5)."""

    rop: float = paper.E1_ROP
    kdls: float = paper.E1_KDLS
    inc0: float = paper.E1_INC0
    azi0: float = 0.0
    u_inc: float = paper.E1_U
    u_azi: float = paper.E1_U
    horizon: float = paper.E1_HORIZON
    dt: float = 0.1

    @property
    def a(self) -> float:
        return self.rop * self.kdls


E1 = _E1()
#: the N of paper Fig. 4 plus N = 3 of Fig. 3
E1_TERMS: tuple[int, ...] = (1, 2, 3, 4, 6, 8, 10, 18)


@dataclass(frozen=True, slots=True)
class ModelComparison:
    """One model's E1 azimuth against the nonlinear model.

    model : "linear" or "bilinear-N<k>";  azi : (n_t,) rad;  l2_error_rad : see :func:`l2_error`;
    max_error_rad : max_t |θ_NL − θ_model|.
    """

    model: str
    azi: F
    l2_error_rad: float
    max_error_rad: float


def l2_error(t: F, x: F, y: F) -> float:
    """‖x − y‖ = √(∫₀ᵀ (x(t) − y(t))² dt) by Simpson's rule on the grid ``t`` (min).

    With angles in rad the value is in rad·√min (the E1 JSON calls it ``l2_error_rad``).
    """
    return float(math.sqrt(simpson((np.asarray(x) - np.asarray(y)) ** 2, x=t)))


def _integrate(rhs, y0: F, t: F) -> F:
    sol = solve_ivp(rhs, (t[0], t[-1]), y0, method="DOP853", t_eval=t, rtol=1e-12, atol=1e-14)
    if not sol.success:
        raise SolverFailure(f"E1 integration failed: {sol.message}")
    return sol.y


def e1_trajectories(terms: Sequence[int] = E1_TERMS, setup: _E1 = E1) -> tuple[F, dict[str, F]]:
    """Azimuth (n_t,) of the nonlinear, linear and bilinear models under E1's constant input.

    Returns the time grid (min) and a dict ``{"nonlinear": …, "linear": …, "bilinear-N<k>": …}``.
    The nonlinear model is integrated in toolface/curvature form (eqs. 2–3), the bilinear ones
    from their (A, B, M) matrices, each with DOP853 at rtol 1e-12.
    """
    t = np.linspace(0.0, setup.horizon, int(round(setup.horizon / setup.dt)) + 1)
    u_tf = math.atan2(setup.u_azi, setup.u_inc)
    u_dls = setup.kdls * math.hypot(setup.u_inc, setup.u_azi)

    def nl(_t: float, y: F) -> F:
        return np.array(nonlinear_rates(y[0], u_tf, u_dls, setup.rop), dtype=float)

    out = {"nonlinear": _integrate(nl, np.array([setup.inc0, setup.azi0]), t)[1]}
    lin = linearised(setup.a)
    A, B = lin.matrices
    u = np.array([setup.u_inc, setup.u_azi])
    out["linear"] = _integrate(lambda _t, x: A @ x + B @ u, np.array([0.0, setup.azi0]), t)[1]
    for n in terms:
        model = carleman(setup.a, n)
        x0 = model.state(setup.inc0, setup.azi0)
        out[f"bilinear-N{n}"] = _integrate(lambda _t, x, m=model: m.rates(x, u), x0, t)[-1]
    return t, out


def compare_models(terms: Sequence[int] = E1_TERMS, setup: _E1 = E1) -> list[ModelComparison]:
    """Experiment E1: each approximate model's azimuth error against the nonlinear model.

    Returns one :class:`ModelComparison` for ``linear`` and each ``bilinear-N<k>``, in that order.
    """
    t, traj = e1_trajectories(terms, setup)
    ref = traj.pop("nonlinear")
    return [
        ModelComparison(
            model=name,
            azi=azi,
            l2_error_rad=l2_error(t, ref, azi),
            max_error_rad=float(np.max(np.abs(ref - azi))),
        )
        for name, azi in traj.items()
    ]


#: the invariance study's initial inclinations (docs/simulation.md §1): π/18, π/9, π/6, π/3, π/2
INVARIANCE_INC0_RAD = paper.INVARIANCE_INC0


def invariance_study(
    options: SimOptions, *, inc0: tuple[float, ...] = INVARIANCE_INC0_RAD, **overrides: float
) -> SimResult:
    """The same set-point step started at each ``inc0`` (rad); other fields from Table 3
    unless overridden (any :class:`Batch` field, scalar). One sample per inclination."""
    batch = Batch.from_scalars(len(inc0), inc0=np.asarray(inc0, float), **overrides)
    from bpicert.shared.sim.lfm import simulate_lfm

    return simulate_lfm(batch, options)


def azimuth_spread(result: SimResult) -> float:
    """max_t (max − min over samples) of the azimuth response normalised by its step.

    0 means the azimuth responses of all samples coincide (perfect invariance); a sample
    that did not finish makes it +inf.
    """
    if not np.all(result.success):
        return math.inf
    step = result.ref_azi - result.azi[:, 0]
    y = (result.azi - result.azi[:, :1]) / np.where(step != 0, step, 1.0)[:, None]
    return float(np.max(y.max(axis=0) - y.min(axis=0)))
