"""The contract every simulator fulfils: batched inputs, one result type, a registry.

A *batch* holds one value per sample for every sampled parameter (arrays of shape
``(n,)``, internal units m, rad, min). Options that are the same for the whole batch
(controller, compensator order, saturation, horizon, output step) live in
:class:`SimOptions`. Both the LFM (:mod:`bpicert.shared.sim.lfm`) and the HFM
(:mod:`bpicert.shared.sim.hfm`) return a :class:`SimResult`.

>>> b = Batch.from_scalars(n=3)          # the paper's Table 3 values, 3 copies
>>> b.n, b.rop.shape
(3, (3,))
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from enum import IntEnum
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bpicert.shared import paper
from bpicert.shared.errors import ModelError, SpecError
from bpicert.shared.units import DEG

__all__ = [
    "Batch",
    "SimOptions",
    "Actuator",
    "SampleStatus",
    "SimResult",
    "register",
    "simulate",
    "MIN_INCLINATION_RAD",
    "NEUTRAL_SCHEMES",
]

MIN_INCLINATION_RAD = 5.0 * DEG  # the kinematic model is singular at θ_inc → 0

Controller = Literal["bpi", "pi"]
Init = Literal["equilibrium", "zero"]
Neutral = Literal["release", "rotate"]
#: the HFM's neutral-phase schemes (docs/simulation.md §2.2), the default first
NEUTRAL_SCHEMES: tuple[str, ...] = ("release", "rotate")


@dataclass(frozen=True, slots=True)
class Batch:
    """Per-sample parameters, each an array of shape ``(n,)`` in internal units.

    Attributes
    ----------
    rop : m/min            V_rop, rate of penetration
    kdls : rad/m           K_dls, open-loop curvature capability
    drop : rad/m           α, drop-rate magnitude (V_dr = α sin θ_inc)
    turn : rad/m           V_tr, turn-rate bias
    delay : min            τ_d, measurement delay on both attitudes
    inc0, azi0 : rad       initial attitude
    step_inc, step_azi : rad   reference steps applied at t = 0
    kpi, kii, kpa, kia : 1     controller gains (acting on errors in rad)
    t_cycle : min, k_p : 1/min  optional (``None``): per-sample drilling-cycle length and
        toolface position-loop gain, overriding :class:`Actuator`'s in the HFM (the LFM has
        no drilling cycle and ignores them)
    """

    rop: NDArray[np.float64]
    kdls: NDArray[np.float64]
    drop: NDArray[np.float64]
    turn: NDArray[np.float64]
    delay: NDArray[np.float64]
    inc0: NDArray[np.float64]
    azi0: NDArray[np.float64]
    step_inc: NDArray[np.float64]
    step_azi: NDArray[np.float64]
    kpi: NDArray[np.float64]
    kii: NDArray[np.float64]
    kpa: NDArray[np.float64]
    kia: NDArray[np.float64]
    t_cycle: NDArray[np.float64] | None = None
    k_p: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        arrays = {
            f.name: np.atleast_1d(np.asarray(getattr(self, f.name), float))
            for f in fields(self)
            if getattr(self, f.name) is not None
        }
        n = max(a.shape[0] for a in arrays.values())
        for name, a in arrays.items():
            if a.ndim != 1 or a.shape[0] not in (1, n):
                raise SpecError(name, a.shape, f"expected shape ({n},) or a scalar")
            if not np.all(np.isfinite(a)):
                raise SpecError(name, a[~np.isfinite(a)][0], "expected finite numbers")
            object.__setattr__(self, name, np.ascontiguousarray(np.broadcast_to(a, (n,))))

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.rop.shape[0])

    @classmethod
    def from_scalars(cls, n: int = 1, **overrides: ArrayLike) -> Batch:
        """A batch at the paper's Table 3 values, with any field overridden."""
        values: dict[str, ArrayLike] = dict(
            rop=paper.ROP,
            kdls=paper.KDLS,
            drop=paper.DROP,
            turn=paper.TURN,
            delay=paper.DELAY,
            inc0=paper.INC0,
            azi0=paper.AZI0,
            step_inc=paper.STEP_INC,
            step_azi=paper.STEP_AZI,
            **paper.GAINS,
        )
        unknown = set(overrides) - set(values) - {"t_cycle", "k_p"}
        if unknown:
            raise SpecError(
                sorted(unknown)[0], overrides[sorted(unknown)[0]], f"allowed: {sorted(values)}"
            )
        values.update(overrides)
        return cls(
            **{
                k: None if v is None else np.broadcast_to(np.asarray(v, float), (n,))
                for k, v in values.items()
            }
        )

    def take(self, index: ArrayLike) -> Batch:
        """The sub-batch at ``index`` (an integer array or a boolean mask)."""
        return replace(
            self,
            **{
                f.name: getattr(self, f.name)[index]
                for f in fields(self)
                if getattr(self, f.name) is not None
            },
        )

    def check_domain(self, min_inclination: float = MIN_INCLINATION_RAD) -> None:
        """Refuse inclinations that reach below ``min_inclination`` (model singular at 0)."""
        lo = np.minimum(self.inc0, self.inc0 + self.step_inc)
        hi = np.maximum(self.inc0, self.inc0 + self.step_inc)
        if np.any(lo < min_inclination):
            bad = float(lo[lo < min_inclination][0])
            raise ModelError(
                f"inclination {math.degrees(bad):.3g} deg is below the model's limit of "
                f"{math.degrees(min_inclination):.3g} deg (the kinematic model is singular at 0)"
            )
        if np.any(hi > math.pi - min_inclination):
            bad = float(hi[hi > math.pi - min_inclination][0])
            raise ModelError(
                f"inclination {math.degrees(bad):.3g} deg is above the model's limit of "
                f"{180 - math.degrees(min_inclination):.3g} deg (singular at 180 deg)"
            )


@dataclass(frozen=True, slots=True)
class Actuator:
    """HFM drilling-cycle and toolface-actuator constants (paper Table 4), internal units.

    t_a : min (0.05 s)  actuator lag;  k_vi : 1/min (6 s⁻¹);  w_tf : rad/min (2π rad/s)
    t_cycle : min (10 s);  k_p : 1/min (1 s⁻¹);  k_vp : 1 (0.5)
    neutral : the neutral-phase scheme (docs/simulation.md §2.2): ``"release"`` (steering force
    released, the position loop keeps tracking φ_ref; the default) or ``"rotate"`` (the tool
    rotates at ω̂_tf, the force keeps acting).

    A :class:`Batch` may give ``t_cycle`` and ``k_p`` per sample; these are then the defaults.
    """

    t_a: float = paper.T_A
    k_vi: float = paper.K_VI
    w_tf: float = paper.W_TF
    t_cycle: float = paper.T_CYCLE
    k_p: float = paper.K_P
    k_vp: float = paper.K_VP
    neutral: Neutral = "release"

    def __post_init__(self) -> None:
        for name in ("t_a", "k_vi", "w_tf", "t_cycle", "k_p"):
            v = getattr(self, name)
            ok = isinstance(v, int | float) and not isinstance(v, bool)
            if not (ok and math.isfinite(v) and v > 0):
                raise SpecError(f"actuator.{name}", v, "a positive, finite number (internal units)")
        if isinstance(self.k_vp, bool) or not (
            isinstance(self.k_vp, int | float) and math.isfinite(self.k_vp) and self.k_vp >= 0
        ):
            raise SpecError("actuator.k_vp", self.k_vp, "a finite number >= 0")
        if self.neutral not in NEUTRAL_SCHEMES:
            allowed = ", ".join(map(repr, NEUTRAL_SCHEMES))
            raise SpecError("actuator.neutral", self.neutral, f"allowed: {allowed}")


@dataclass(frozen=True, slots=True)
class SimOptions:
    """Options shared by the whole batch.

    horizon and dt_out in minutes; outputs at t = 0, dt_out, …, horizon. A sample whose
    θ_inc leaves (min_inclination, π − min_inclination) during the run is SINGULAR.
    """

    controller: Controller = "bpi"
    compensator_terms: int = paper.COMPENSATOR_TERMS
    #: D clipped to 1 with conditional-integration anti-windup: what a tool does, and the
    #: default of job specs and ``bpicert simulate`` too; the paper's LFM figures need False
    saturate: bool = True
    init: Init = "equilibrium"
    horizon: float = paper.HORIZON
    dt_out: float = 1.0
    actuator: Actuator = field(default_factory=Actuator)
    min_inclination: float = MIN_INCLINATION_RAD
    #: |error| (rad) beyond which a sample is DIVERGED: it stops being integrated and its
    #: remaining outputs are NaN
    divergence_bound: float = 1.0

    def __post_init__(self) -> None:
        if self.controller not in ("bpi", "pi"):
            raise SpecError("controller", self.controller, "allowed: 'bpi', 'pi'")
        if self.init not in ("equilibrium", "zero"):
            raise SpecError("init", self.init, "allowed: 'equilibrium', 'zero'")
        if not (isinstance(self.compensator_terms, int) and 1 <= self.compensator_terms <= 30):
            raise SpecError("compensator_terms", self.compensator_terms, "an integer in 1..30")
        if not (self.horizon > 0 and math.isfinite(self.horizon)):
            raise SpecError("horizon", self.horizon, "a positive, finite time")
        if not (0 < self.dt_out <= self.horizon):
            raise SpecError(
                "dt_out", self.dt_out, "a positive output step no longer than the horizon"
            )

    @property
    def t_out(self) -> NDArray[np.float64]:
        """Output times 0, dt_out, … up to the horizon (never past it), shape ``(n_t,)``, min."""
        n = int(math.floor(self.horizon / self.dt_out * (1.0 + 1e-12)))
        return np.linspace(0.0, n * self.dt_out, n + 1)


class SampleStatus(IntEnum):
    """Per-sample outcome of a simulation; anything but OK is data, not an exception."""

    OK = 0
    DIVERGED = 1  # |error| beyond the divergence bound
    SINGULAR = 2  # θ_inc left (min_inclination, π − min_inclination)
    NONFINITE = 3  # NaN/inf appeared


@dataclass(frozen=True, slots=True)
class SimResult:
    """Trajectories of a batch.

    Attributes
    ----------
    t : (n_t,) min              output times
    inc, azi : (n, n_t) rad     true attitude (not the delayed measurement)
    ref_inc, ref_azi : (n,) rad references after the step
    u_inc, u_azi : (n, n_t)     virtual controls (after the BPI compensator)
    duty : (n, n_t)             duty cycle D (after saturation where enabled)
    toolface : (n, n_t) rad     commanded toolface atan2(U_azi, U_inc)
    status : (n,) int8          :class:`SampleStatus` per sample
    extras : dict               simulator-specific arrays, each documented by its simulator
        (the HFM adds e.g. ``toolface_actual`` and ``cycle_reach_fraction``)
    """

    t: NDArray[np.float64]
    inc: NDArray[np.float64]
    azi: NDArray[np.float64]
    ref_inc: NDArray[np.float64]
    ref_azi: NDArray[np.float64]
    u_inc: NDArray[np.float64]
    u_azi: NDArray[np.float64]
    duty: NDArray[np.float64]
    toolface: NDArray[np.float64]
    status: NDArray[np.int8]
    extras: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.inc.shape[0])

    @property
    def success(self) -> NDArray[np.bool_]:
        """(n,) True where the sample's status is OK."""
        return self.status == SampleStatus.OK

    def to_pandas(self, sample: int = 0):
        """One sample's trajectory as a DataFrame (``t_min``, ``inc_rad``, ``azi_rad``, …)."""
        import pandas as pd

        cols = {
            "t_min": self.t,
            "inc_rad": self.inc[sample],
            "azi_rad": self.azi[sample],
            "u_inc": self.u_inc[sample],
            "u_azi": self.u_azi[sample],
            "duty": self.duty[sample],
            "toolface_rad": self.toolface[sample],
        }
        for k, v in self.extras.items():
            if v.ndim == 2 and v.shape == self.inc.shape:
                cols[k] = v[sample]
        return pd.DataFrame(cols)


Simulator = Callable[[Batch, SimOptions], SimResult]
_REGISTRY: dict[str, str] = {
    # fidelity -> "module:function", imported on first use
    "lfm": "bpicert.shared.sim.lfm:simulate_lfm",
    "hfm": "bpicert.shared.sim.hfm:simulate_hfm",
}


def register(fidelity: str, target: str) -> None:
    """Register a simulator under ``fidelity`` as ``"module:function"``."""
    _REGISTRY[fidelity] = target


def simulate(fidelity: str, batch: Batch, options: SimOptions) -> SimResult:
    """Run the simulator registered for ``fidelity`` (``"lfm"`` or ``"hfm"``)."""
    if fidelity not in _REGISTRY:
        raise SpecError("fidelity", fidelity, f"allowed: {sorted(_REGISTRY)}")
    import importlib

    module, func = _REGISTRY[fidelity].split(":")
    fn: Simulator = getattr(importlib.import_module(module), func)
    return fn(batch, options)
