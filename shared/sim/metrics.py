"""Trajectory metrics of a batched simulation: settling, overshoot, IAE, errors, saturation.

Everything is computed on the simulator's output grid ``result.t`` (min) from the tracking
error e = r − θ of the *true* attitude, per channel, vectorised over samples.

Rules
-----
- **Scale of a channel** (what the band and the overshoot are fractions of): its step |Δ|;
  for a channel whose step is 0, the other channel's |Δ|; when both are 0,
  :data:`ZERO_STEP_SCALE_RAD` (1 mrad). So a zero-step channel settles in an *absolute* band
  of ``settle_band`` times the move the run makes elsewhere, and its overshoot is its largest
  excursion (either sign) relative to that move.
- **Settling time**: the first output time after which |e| stays within
  ``settle_band · scale`` until the horizon; 0 if it never leaves the band, +inf if it is
  outside at the horizon. The resolution is the output step.
- **Overshoot**: max(0, max_t sign(Δ)(θ − r)) / scale — the peak excursion past the
  reference in the direction of the step.
- **IAE**: ∫|e| dt by the trapezoidal rule, rad·min.
- **Saturation time**: trapezoidal integral of the indicator D ≥ 1 − 1e-12, min.
- **Samples that did not finish** (status not OK: diverged, singular, non-finite; their outputs
  end in NaN): ``diverged`` True, and settle, overshoot, IAE, max and final error are +inf, so
  any criterion on them fails. ``saturated_min`` counts the finite part.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.sim.contract import SampleStatus, SimResult

__all__ = ["Metrics", "compute_metrics", "ZERO_STEP_SCALE_RAD", "SATURATION_LEVEL"]

F = NDArray[np.float64]

#: the scale of a channel when neither channel steps (rad)
ZERO_STEP_SCALE_RAD = 1e-3
#: D at or above this counts as saturated
SATURATION_LEVEL = 1.0 - 1e-12


@dataclass(frozen=True, slots=True)
class Metrics:
    """Per-sample metrics, every field an array of shape ``(n,)``.

    Attributes
    ----------
    settle_inc_min, settle_azi_min, settle_min : min
        Settling time per channel and the later of the two (+inf: not settled).
    overshoot_inc, overshoot_azi, overshoot : 1
        Peak excursion past the reference as a fraction of the channel's scale, and the max.
    iae_inc, iae_azi, iae : rad·min
        Integral of |e| per channel, and their sum.
    max_abs_err_rad : rad       max |e| over both channels and all times
    final_err_rad : rad         max of the two |e| at the horizon
    saturated_min : min         time spent with D ≥ 1 − 1e-12
    diverged : bool             the sample did not finish (status not OK)
    status : int8               :class:`~bpicert.shared.sim.contract.SampleStatus`, copied
    """

    settle_inc_min: F
    settle_azi_min: F
    settle_min: F
    overshoot_inc: F
    overshoot_azi: F
    overshoot: F
    iae_inc: F
    iae_azi: F
    iae: F
    max_abs_err_rad: F
    final_err_rad: F
    saturated_min: F
    diverged: NDArray[np.bool_]
    status: NDArray[np.int8]

    def as_columns(self) -> dict[str, np.ndarray]:
        """The metrics as a dict of named ``(n,)`` columns (for a DataFrame or Arrow table)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _settle_time(t: F, inside: NDArray[np.bool_]) -> F:
    """First time after which ``inside`` (n, n_t) holds to the end.

    0 if it always holds, +inf if it does not hold at the last time.
    """
    n_t = t.size
    outside = ~inside
    # index of the last sample outside the band (−1 when never outside)
    last_out = np.where(outside.any(axis=1), n_t - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
    settle = np.where(last_out < 0, t[0], t[np.minimum(last_out + 1, n_t - 1)])
    return np.where(last_out == n_t - 1, np.inf, settle)


def _trapz(y: F, t: F) -> F:
    return np.trapezoid(y, t, axis=-1) if t.size > 1 else np.zeros(y.shape[0])


def compute_metrics(result: SimResult, *, settle_band: float = 0.1) -> Metrics:
    """Metrics of every sample of ``result`` (see the module docstring for the rules).

    Parameters
    ----------
    result : SimResult
        Trajectories ``inc``, ``azi``, ``duty`` of shape ``(n, n_t)`` on ``t`` (min),
        references ``ref_inc``, ``ref_azi`` (n,), per-sample ``status``.
    settle_band : float
        Half-width of the settling band as a fraction of the channel's scale.

    Returns
    -------
    Metrics
    """
    t = np.asarray(result.t, float)
    ok = result.status == SampleStatus.OK
    step_inc = result.ref_inc - result.inc[:, 0]
    step_azi = result.ref_azi - result.azi[:, 0]
    biggest = np.maximum(np.abs(step_inc), np.abs(step_azi))
    fallback = np.where(biggest > 0, biggest, ZERO_STEP_SCALE_RAD)
    chans = {}
    # Rows of samples that stopped hold NaN after the stop; every per-trajectory metric of
    # those rows is replaced by +inf below (``finished``), so the passes over the (n, n_t)
    # arrays need not mask NaN first (each pass costs per sample; NaN rows come out NaN
    # and are overwritten). Only the saturation time counts a stopped row's finite part.
    for name, theta, ref, step in (
        ("inc", result.inc, result.ref_inc, step_inc),
        ("azi", result.azi, result.ref_azi, step_azi),
    ):
        scale = np.where(step != 0, np.abs(step), fallback)
        err = ref[:, None] - theta  # NaN after a sample stopped
        abs_err = np.abs(err)
        with np.errstate(invalid="ignore"):
            inside = abs_err <= settle_band * scale[:, None]  # NaN compares False: outside
        settle = _settle_time(t, inside)
        # past the reference in the step's direction; a zero step counts either sign
        direction = np.where(step != 0, np.sign(step), 0.0)
        past = np.where(direction[:, None] != 0, err * -direction[:, None], abs_err)
        overshoot = np.maximum(np.max(past, axis=1), 0.0) / scale
        iae = _trapz(abs_err, t)
        chans[name] = (settle, overshoot, iae, abs_err)
    inf = np.full(result.n, np.inf)

    def finished(x: F) -> F:
        return np.where(ok, x, inf)

    e_i, e_a = chans["inc"][3], chans["azi"][3]
    with np.errstate(invalid="ignore"):
        sat = result.duty >= SATURATION_LEVEL  # NaN compares False
    settle_inc, settle_azi = finished(chans["inc"][0]), finished(chans["azi"][0])
    over_inc, over_azi = finished(chans["inc"][1]), finished(chans["azi"][1])
    iae_inc, iae_azi = finished(chans["inc"][2]), finished(chans["azi"][2])
    return Metrics(
        settle_inc_min=settle_inc,
        settle_azi_min=settle_azi,
        settle_min=np.maximum(settle_inc, settle_azi),
        overshoot_inc=over_inc,
        overshoot_azi=over_azi,
        overshoot=np.maximum(over_inc, over_azi),
        iae_inc=iae_inc,
        iae_azi=iae_azi,
        iae=iae_inc + iae_azi,
        max_abs_err_rad=finished(np.max(np.maximum(e_i, e_a), axis=1)),
        final_err_rad=finished(np.maximum(e_i[:, -1], e_a[:, -1])),
        saturated_min=_trapz(sat.astype(float), t),
        diverged=~ok,
        status=np.asarray(result.status, dtype=np.int8).copy(),
    )
