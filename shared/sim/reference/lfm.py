"""An independent, deliberately simple LFM reference: ``solve_ivp`` by the method of steps.

The closed loop of docs/simulation.md §1 is a delay differential equation with one constant delay
τ per
sample. The method of steps integrates it segment by segment, ``[kτ, (k+1)τ]``, using the
dense output of the already solved segments as the history of the delayed measurement
(θ(t) = θ(0) for t < 0). Each segment starts exactly on a breakpoint of the solution, so a
tight-tolerance adaptive solver (DOP853, rtol 1e-10, atol 1e-12 by default) never steps across
a derivative discontinuity. With τ = 0 it is a plain ODE.

With saturation the right-hand side is only piecewise smooth: it is integrated as its
Filippov solution (:mod:`bpicert.shared.sim.controllers`, "Saturation and the sliding surface")
in three regimes — below D = 1 (unclipped, both integrators run), above it (clipped, the
freeze flags fixed) and sliding on it (clipped, the freezing integrators at σ·e from
:func:`~bpicert.shared.sim.controllers.sliding_integrator_scale`). Each regime's right-hand side
is smooth; its switching functions (D − 1 ∓ 1e-12, e_c U_c, σ, σ − 1) are terminal ``solve_ivp``
events with a direction, and the integration restarts in the new regime at each event.
A switch at t is a breakpoint of the delayed measurement again at t + τ, t + 2τ, t + 3τ,
so those times are segment edges as well. The σ of the sliding regime needs the rate of
the delayed measurement, θ̇(t − τ): it is computed from the plant equations on the solved
history (not by differencing the dense output).

It shares nothing with :mod:`bpicert.shared.sim.lfm` except the control law of
:mod:`bpicert.shared.sim.controllers` (the single definition of the controller) and the plant
equations written out again below. It is slow (one Python right-hand side call per solver
stage) and exists to check the fast simulator (tests) and to be its baseline (benchmarks).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from bpicert.shared.errors import SolverFailure
from bpicert.shared.sim.contract import Batch, SampleStatus, SimOptions, SimResult
from bpicert.shared.sim.controllers import (
    control_law,
    equilibrium_integrators,
    sliding_integrator_scale,
    toolface_duty,
)

__all__ = ["reference_lfm", "SATURATED_MAX_STEP_MIN"]

F = NDArray[np.float64]


class _History:
    """The full state y(s) = (θ_inc, θ_azi, ∫e_inc, ∫e_azi) for s ≤ the current segment start,
    pieced together from dense outputs; θ(s) = θ(0) for s < 0."""

    def __init__(self, theta0: F) -> None:
        self.theta0 = theta0
        self.starts: list[float] = []
        self.pieces: list[Callable[[float], F]] = []

    def add(self, t0: float, sol: Callable[[float], F]) -> None:
        self.starts.append(t0)
        self.pieces.append(sol)

    def state(self, s: float) -> F:
        # the last piece that starts at or before s (pieces are in time order)
        k = int(np.searchsorted(self.starts, s, side="right")) - 1
        return self.pieces[max(k, 0)](s)

    def __call__(self, s: float) -> F:
        if s <= 0.0 or not self.pieces:
            return self.theta0
        return self.state(s)[:2]


# switching regimes of the saturated loop (controllers module docstring)
_BELOW, _ABOVE, _SLIDING = 0, 1, 2
#: hysteresis of the D = 1 switch (D is held exactly at 1 while every channel is frozen and
#: the measurement is still constant, t < τ; rounding would flip below/above forever)
_D_BAND = 1e-12


def _one_sample(
    batch: Batch, options: SimOptions, rtol: float, atol: float, max_step: float
) -> tuple[F, F, F]:
    """(y, θ_meas, regime) at the output times for a batch of one sample.

    Returns arrays of shape (4, n_t) (θ_inc, θ_azi, ∫e_inc, ∫e_azi), (2, n_t) and (n_t,)
    (0 below D = 1, 1 above, 2 sliding on it).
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
    free = replace(options, saturate=False)  # the unclipped law; each regime clips itself
    rop, kdls = b.rop[0], b.kdls[0]

    def unclipped(meas: F, y: F) -> tuple[F, float, float]:
        e = r - meas
        u_inc, u_azi, _ = control_law(
            e[0] * one, e[1] * one, y[2] * one, y[3] * one, meas[0] * one, b, free
        )
        return e, float(u_inc[0]), float(u_azi[0])

    def plant(y: F, u_inc: float, u_azi: float) -> F:
        return np.array(
            [
                rop * (kdls * u_inc - b.drop[0] * math.sin(y[0])),
                rop * (kdls * u_azi - b.turn[0]) / math.sin(y[0]),
            ]
        )

    def theta_rate(s: float) -> F:
        """θ̇(s) on the solved history, from the plant and the (clipped) law at s."""
        if s < 0.0:
            return np.zeros(2)
        y = hist.state(s)
        _, u_inc, u_azi = unclipped(hist(s - tau), y)
        d = math.hypot(u_inc, u_azi)
        if options.saturate and d > 1.0:
            u_inc, u_azi = u_inc / d, u_azi / d
        return plant(y, u_inc, u_azi)

    def quantities(t: float, y: F, mode: int, fi: bool, fa: bool) -> dict:
        meas = y[:2] if tau == 0.0 else hist(t - tau)
        e, u_inc, u_azi = unclipped(meas, y)
        d = math.hypot(u_inc, u_azi)
        q = {"e": e, "d": d, "p_inc": e[0] * u_inc, "p_azi": e[1] * u_azi, "sigma": 1.0}
        if mode != _BELOW:
            # above D = 1 and on it: clipped (u/D also below 1: the smooth extension)
            u_inc, u_azi = u_inc / d, u_azi / d
        q["theta_dot"] = plant(y, u_inc, u_azi)
        rates = e.copy()
        if mode == _ABOVE:
            rates[0] = 0.0 if fi else e[0]
            rates[1] = 0.0 if fa else e[1]
        elif mode == _SLIDING:
            dmeas = q["theta_dot"] if tau == 0.0 else theta_rate(t - tau)
            sigma, _, _ = sliding_integrator_scale(
                e[0] * one, e[1] * one, y[2] * one, y[3] * one, meas[0] * one,
                dmeas[0] * one, dmeas[1] * one, np.array([fi]), np.array([fa]), b, options,
            )  # fmt: skip
            q["sigma"] = float(sigma[0]) if math.isfinite(sigma[0]) else 0.0
            rates[0] = q["sigma"] * e[0] if fi else e[0]
            rates[1] = q["sigma"] * e[1] if fa else e[1]
        q["rates"] = rates
        return q

    def classify(
        t: float, y: F, kind: str, mode: int, fi: bool, fa: bool
    ) -> tuple[int, bool, bool]:
        """The regime after the switch ``kind`` at (t, y) (controllers module docstring)."""
        if kind == "sigma>1":
            return _BELOW, False, False
        if kind == "sigma<0":
            return _ABOVE, fi, fa
        q = quantities(t, y, _BELOW, False, False)
        nfi = (not fi) if kind == "p_inc" else bool(q["p_inc"] > 0.0)
        nfa = (not fa) if kind == "p_azi" else bool(q["p_azi"] > 0.0)
        if mode == _ABOVE and kind != "d":
            return _ABOVE, nfi, nfa
        meas = y[:2] if tau == 0.0 else hist(t - tau)
        e = q["e"]
        if tau == 0.0:
            _, ui, ua = unclipped(meas, y)
            dd = math.hypot(ui, ua)
            dmeas = plant(y, ui / max(dd, 1.0), ua / max(dd, 1.0))
        else:
            dmeas = theta_rate(t - tau)
        _, r0, r1 = sliding_integrator_scale(
            e[0] * one, e[1] * one, y[2] * one, y[3] * one, meas[0] * one,
            dmeas[0] * one, dmeas[1] * one, np.array([nfi]), np.array([nfa]), b, options,
        )  # fmt: skip
        r0, r1 = float(r0[0]), float(r1[0])
        if (nfi or nfa) and r0 < 0.0 < r1:
            return _SLIDING, nfi, nfa
        if kind == "d":
            return (_ABOVE, nfi, nfa) if mode == _BELOW else (_BELOW, False, False)
        return (_ABOVE, nfi, nfa) if r1 > 0.0 else (_BELOW, False, False)

    def make_events(mode: int, fi: bool, fa: bool) -> tuple[list, list[str]]:
        def ev(key: str, offset: float, direction: float) -> Callable[[float, F], float]:
            def g(t: float, y: F) -> float:
                q = quantities(t, y, mode, fi, fa)
                return q[key] - offset

            g.terminal = True  # type: ignore[attr-defined]
            g.direction = direction  # type: ignore[attr-defined]
            return g

        if not options.saturate:
            return [], []
        if mode == _BELOW:
            return [ev("d", 1.0 + _D_BAND, 1.0)], ["d"]
        flags = [ev("p_inc", 0.0, -1.0 if fi else 1.0), ev("p_azi", 0.0, -1.0 if fa else 1.0)]
        if mode == _ABOVE:
            return [ev("d", 1.0 - _D_BAND, -1.0), *flags], ["d", "p_inc", "p_azi"]
        return (
            [ev("sigma", 0.0, -1.0), ev("sigma", 1.0, 1.0), *flags],
            ["sigma<0", "sigma>1", "p_inc", "p_azi"],
        )

    mode, fi, fa = _BELOW, False, False
    if options.saturate:
        q0 = quantities(0.0, y0, _BELOW, False, False)
        if q0["d"] > 1.0:
            mode, fi, fa = _ABOVE, bool(q0["p_inc"] > 0), bool(q0["p_azi"] > 0)

    horizon = float(t_out[-1])
    # breakpoints of the solution: multiples of τ (the step at t = 0 seen through the delay)
    # and every switch seen one, two and three delays later
    breaks: list[float] = []
    if tau > 0.0:
        breaks = [k * tau for k in range(1, int(horizon / tau) + 1)]
    ys = np.full((4, t_out.size), np.nan)
    regime = np.zeros(t_out.size)
    y, t, tiny_in_a_row = y0, 0.0, 0
    while t < horizon - 1e-12:
        later = [x for x in breaks if x > t + 1e-12]
        t1 = min([horizon, *later])
        events, kinds = make_events(mode, fi, fa)
        rhs = _rhs_of(quantities, mode, fi, fa)
        sol = solve_ivp(
            rhs, (t, t1), y, method="DOP853", rtol=rtol, atol=atol, dense_output=True,
            events=events or None, max_step=max_step,
        )  # fmt: skip
        if not sol.success:
            raise SolverFailure(f"reference solve_ivp failed on [{t}, {t1}]: {sol.message}")
        t_end = float(sol.t[-1])
        sel = (t_out >= t) & (t_out <= t_end)
        if sel.any():
            ys[:, sel] = sol.sol(t_out[sel])
            regime[sel] = mode
        hist.add(t, sol.sol)
        y = sol.y[:, -1]
        if sol.status == 1:  # a switch: restart in the new regime
            k = min(
                (i for i in range(len(kinds)) if sol.t_events[i].size),
                key=lambda i: sol.t_events[i][0],
            )
            tiny_in_a_row = tiny_in_a_row + 1 if t_end - t < 1e-9 else 0
            if tiny_in_a_row > 50:
                raise SolverFailure(f"reference: switches accumulate at t = {t_end} min")
            mode, fi, fa = classify(t_end, y, kinds[k], mode, fi, fa)
            if tau > 0.0:
                breaks.extend(t_end + j * tau for j in (1, 2, 3) if t_end + j * tau < horizon)
        t = t_end
    meas = np.empty((2, t_out.size))
    for k, tk in enumerate(t_out):
        meas[:, k] = ys[:2, k] if tau == 0.0 else hist(tk - tau)
    return ys, meas, regime


def _rhs_of(quantities: Callable, mode: int, fi: bool, fa: bool) -> Callable[[float, F], F]:
    def rhs(t: float, y: F) -> F:
        q = quantities(t, y, mode, fi, fa)
        return np.concatenate([q["theta_dot"], q["rates"]])

    return rhs


#: the reference's largest step when saturated, min: events are only seen as sign changes
#: between solver steps, so two switches within one step (a freeze flag flipping and back)
#: would be missed; measured: unbounded steps at rtol 1e-10 missed such a pair 2 min apart
SATURATED_MAX_STEP_MIN = 0.25


def reference_lfm(
    batch: Batch,
    options: SimOptions,
    *,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_step: float | None = None,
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
    max_step : float, optional
        DOP853's largest step, min; default :data:`SATURATED_MAX_STEP_MIN` with saturation
        (switches closer together than a step would go unseen), unbounded without.

    Returns
    -------
    SimResult
        Same layout as the LFM: ``inc``, ``azi``, ``u_inc``, ``u_azi``, ``duty``, ``toolface``
        of shape ``(n, n_t)`` at ``options.t_out``; status OK for every sample.
        ``extras``: ``int_inc``, ``int_azi`` (rad·min) and ``regime`` (0 below D = 1, 1 above,
        2 sliding on it; the regime each output time was integrated in), all ``(n, n_t)``.

    Raises
    ------
    SolverFailure
        If ``solve_ivp`` reports failure on a segment, or switches accumulate (more than 50
        in a row within 1e-9 min of each other).
    """
    t_out = options.t_out
    n, n_t = batch.n, t_out.size
    y = np.empty((n, 4, n_t))
    meas = np.empty((n, 2, n_t))
    regime = np.empty((n, n_t))
    if max_step is None:
        max_step = SATURATED_MAX_STEP_MIN if options.saturate else math.inf
    for s in range(n):
        y[s], meas[s], regime[s] = _one_sample(batch.take([s]), options, rtol, atol, max_step)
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
        extras={"int_inc": y[:, 2], "int_azi": y[:, 3], "regime": regime},
    )
