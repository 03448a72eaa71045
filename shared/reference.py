"""An independent, deliberately simple LFM reference: ``solve_ivp`` by the method of steps.

The closed loop of SPEC §5 is a delay differential equation with one constant delay τ per
sample. The method of steps integrates it segment by segment, ``[kτ, (k+1)τ]``, using the
dense output of the already solved segments as the history of the delayed measurement
(θ(t) = θ(0) for t < 0). Each segment starts exactly on a breakpoint of the solution, so a
tight-tolerance adaptive solver (DOP853, rtol 1e-10, atol 1e-12 by default) never steps across
a derivative discontinuity. With τ = 0 it is a plain ODE.

It shares nothing with :mod:`bpicert.shared.lfm` except the control law of
:mod:`bpicert.shared.controllers` (the single definition of the controller) and the plant
equations written out again below. It is slow (one Python right-hand side call per solver
stage) and exists to check the fast simulator (tests) and to be its baseline (benchmarks).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from bpicert.shared.controllers import (
    control_law,
    equilibrium_integrators,
    integrator_rates,
    toolface_duty,
)
from bpicert.shared.errors import SolverFailure
from bpicert.shared.simulation import Batch, SampleStatus, SimOptions, SimResult
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

__all__ = ["reference_lfm"]

F = NDArray[np.float64]


class _History:
    """θ(s) for s ≤ the current segment start, pieced together from dense outputs."""

    def __init__(self, theta0: F) -> None:
        self.theta0 = theta0
        self.starts: list[float] = []
        self.pieces: list[Callable[[float], F]] = []

    def add(self, t0: float, sol: Callable[[float], F]) -> None:
        self.starts.append(t0)
        self.pieces.append(sol)

    def __call__(self, s: float) -> F:
        if s <= 0.0 or not self.pieces:
            return self.theta0
        # the last piece that starts at or before s (pieces are in time order)
        k = int(np.searchsorted(self.starts, s, side="right")) - 1
        return self.pieces[max(k, 0)](s)[:2]


def _one_sample(batch: Batch, options: SimOptions, rtol: float, atol: float) -> tuple[F, F, F, F]:
    """(y, θ_meas) at the output times for a batch of one sample.

    Returns arrays of shape (4, n_t) (θ_inc, θ_azi, ∫e_inc, ∫e_azi) and (2, n_t).
    """
    b = batch
    t_out = options.t_out
    tau = float(b.delay[0])
    r = np.array([b.inc0[0] + b.step_inc[0], b.azi0[0] + b.step_azi[0]])
    theta0 = np.array([b.inc0[0], b.azi0[0]])
    i0 = equilibrium_integrators(b, options)
    y0 = np.array([theta0[0], theta0[1], i0[0][0], i0[1][0]])
    hist = _History(theta0)
    one = np.ones(1)

    def rhs(t: float, y: F) -> F:
        meas = y[:2] if tau == 0.0 else hist(t - tau)
        e = r - meas
        u_inc, u_azi, sat = control_law(
            e[0] * one, e[1] * one, y[2] * one, y[3] * one, meas[0] * one, b, options
        )
        di, da = integrator_rates(e[0] * one, e[1] * one, u_inc, u_azi, sat)
        rop, kdls = b.rop[0], b.kdls[0]
        return np.array(
            [
                rop * (kdls * u_inc[0] - b.drop[0] * math.sin(y[0])),
                rop * (kdls * u_azi[0] - b.turn[0]) / math.sin(y[0]),
                di[0],
                da[0],
            ]
        )

    horizon = float(t_out[-1])
    seg = tau if tau > 0.0 else horizon
    edges = [0.0]
    while edges[-1] < horizon - 1e-12:
        edges.append(min(edges[-1] + seg, horizon))
    ys = np.full((4, t_out.size), np.nan)
    y = y0
    for t0, t1 in zip(edges[:-1], edges[1:], strict=True):
        sol = solve_ivp(rhs, (t0, t1), y, method="DOP853", rtol=rtol, atol=atol, dense_output=True)
        if not sol.success:
            raise SolverFailure(f"reference solve_ivp failed on [{t0}, {t1}]: {sol.message}")
        sel = (t_out >= t0) & (t_out <= t1)
        if sel.any():
            ys[:, sel] = sol.sol(t_out[sel])
        hist.add(t0, sol.sol)
        y = sol.y[:, -1]
    meas = np.empty((2, t_out.size))
    for k, t in enumerate(t_out):
        meas[:, k] = ys[:2, k] if tau == 0.0 else hist(t - tau)
    return ys, meas


def reference_lfm(
    batch: Batch, options: SimOptions, *, rtol: float = 1e-10, atol: float = 1e-12
) -> SimResult:
    """Integrate every sample of ``batch`` one at a time with ``solve_ivp`` (method of steps).

    Parameters
    ----------
    batch : Batch
        Samples, each field of shape ``(n,)`` in internal units (m, rad, min).
    options : SimOptions
        Controller, compensator order, saturation, initial integrators, horizon, output step.
        ``divergence_bound`` is ignored: the reference is meant for well-behaved cases.
    rtol, atol : float
        Tolerances handed to DOP853.

    Returns
    -------
    SimResult
        Same layout as the LFM: ``inc``, ``azi``, ``u_inc``, ``u_azi``, ``duty``, ``toolface``
        of shape ``(n, n_t)`` at ``options.t_out``; status OK for every sample.

    Raises
    ------
    SolverFailure
        If ``solve_ivp`` reports failure on a segment.
    """
    t_out = options.t_out
    n, n_t = batch.n, t_out.size
    y = np.empty((n, 4, n_t))
    meas = np.empty((n, 2, n_t))
    for s in range(n):
        y[s], meas[s] = _one_sample(batch.take([s]), options, rtol, atol)
    r_inc = batch.inc0 + batch.step_inc
    r_azi = batch.azi0 + batch.step_azi
    # controls at the output times, through the one definition of the control law
    e_inc = (r_inc[:, None] - meas[:, 0]).T
    e_azi = (r_azi[:, None] - meas[:, 1]).T
    u_inc, u_azi, _ = control_law(e_inc, e_azi, y[:, 2].T, y[:, 3].T, meas[:, 0].T, batch, options)
    tf, duty = toolface_duty(u_inc.T, u_azi.T)
    return SimResult(
        t=t_out,
        inc=y[:, 0],
        azi=y[:, 1],
        ref_inc=r_inc,
        ref_azi=r_azi,
        u_inc=np.ascontiguousarray(u_inc.T),
        u_azi=np.ascontiguousarray(u_azi.T),
        duty=duty,
        toolface=tf,
        status=np.full(n, SampleStatus.OK, dtype=np.int8),
        extras={"int_inc": y[:, 2], "int_azi": y[:, 3]},
    )
