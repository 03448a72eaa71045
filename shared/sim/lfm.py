"""The batched low-fidelity simulator (docs/simulation.md §1): kinematic model + controller + delay.

Per sample the closed loop is a delay differential equation with one constant delay τ_d:

    θ̇_inc = V_rop (K_dls U_inc − α sin θ_inc)
    θ̇_azi = V_rop (K_dls U_azi − V_tr) / sin θ_inc
    d/dt ∫e = e (conditional integration when saturated),   e = r − θ(t − τ_d)

with θ(t) = θ(0) for t < 0 and the controls of :mod:`bpicert.shared.sim.controllers`.

Method
------
Classical RK4 on a per-sample uniform grid whose step divides the delay, h = τ_d / m.
Then every breakpoint of the solution (t = 0, τ_d, 2τ_d, …: the delayed measurement sees the
step's derivative jump one delay later, smoothed by one order each time) lies on the grid,
the delayed value at the stage times t_n and t_n + h is a stored grid value, and at t_n + h/2
it is the cubic Hermite midpoint of a finished step, exact to O(h⁴) like RK4 itself. A ring
buffer of m + 2 grid points holds the history. Outputs are cubic Hermite interpolants of
the steps that contain them.

The step is chosen per sample from its loop bandwidth (see :func:`step_size`) so that every
output is within 1e-6 rad of a tight-tolerance method-of-steps reference
(:mod:`bpicert.shared.sim.reference.lfm`) across the envelope; ``tests/test_lfm.py`` checks this
on the paper scenario and on random draws.

Saturation
----------
With ``saturate`` the right-hand side is piecewise smooth: D reaching 1 is a kink, and the
conditional integration of :mod:`bpicert.shared.sim.controllers` freezes/releases integrators
there. Typically D = 1 becomes a sliding surface — below it the integrators push D up,
above it they freeze and D falls — and a plain fixed-step RK4 chatters across it and drops to
first order (it was measured at ~1e-3 rad, halving with the step). The kernel integrates the
loop's Filippov solution instead (controllers module docstring, "Saturation and the sliding
surface"), in three regimes, each with a smooth right-hand side: *below* D = 1 (unclipped,
both integrators run), *above* it (clipped, the freeze flags fixed) and *sliding* on it
(clipped, the freezing integrators at σ·e, σ the equivalent control that keeps
d(D²)/dt = 0; the delayed measurement's rate comes from the history's Hermite derivative,
which at the RK4 stages — grid points and midpoints — is as accurate as RK4 itself).

Each RK4 (sub)step runs in one regime. At its end (and at its midpoint stage, to catch a
switch that comes and goes within the step) the switching quantities — D − 1 (with a 1e-12
hysteresis), e_c U_c, σ and σ − 1 — are checked; if one shows a switch, it is located by
bisection on the step's cubic Hermite interpolant, the step is redone up to it, the new
regime is chosen (:func:`_classify`: sliding when a channel freezes and σ ∈ (0, 1), else the
side D is heading to) and the rest of the grid step is integrated from there. A switch at
t is again a (one order smoother) breakpoint at t + τ, t + 2τ, …: it is stored as a node of
the history (the delayed values are then Hermite pieces between nodes) and the grid step one
delay later is split at the same fraction, for ``_GEN_MAX`` = 3 generations — the grid
alignment of the delay is kept. ``extras["switches"]`` counts the located switches.

Measured against the event-located solve_ivp reference (``tests/test_lfm_saturation.py``,
large steps 0.1–0.3 rad of both signs, gains ×5–×170, delays 0–15 min, ~5–95 % of the time
on or above D = 1, up to ~60 switches per trajectory): max 3e-8 rad at the default step, the
same accuracy class as without saturation.

Kernel structure (speed)
------------------------
One kernel, :func:`~bpicert.shared.sim.lfm_kernels.kernel`, integrates both cases; without
saturation the regime is fixed (−1: the unclipped law) and no switch is ever checked. A grid
step whose delayed history (grid step j = n − m) holds no switch node and that shows no
switch is *the rule*: one RK4 step in the kernel's body, the delayed measurement being the
grid values of step j and their Hermite midpoint (with their rates when sliding). Every
other step — a switch inside it, a node in its history, the sliding start at t = τ — is
integrated in pieces by ``_general_step``, a separate function. So a saturated run costs
what an unsaturated one does until something switches (``python -m benchmarks lfm`` prints
both on the same draws).

The two used to be separate kernels, the switching one ~1.7× slower even when nothing
switched. The cause was numba's reference counting: every array (the parameter row, the
compensator's coefficients, the history buffers) passed to a helper inlined with
``inline="always"`` is bound to a new variable and gets an NRT_incref/NRT_decref call
pair — an atomic read-modify-write each — that the refcount pruning pass cannot remove
across the helper's loops and branches; the switching kernel's hot loop did dozens per
step (perf: 23 % of its time in NRT_incref/NRT_decref, none in the plain kernel). The
helpers now take only scalars and tuples: the parameters are a tuple, the secant
coefficients a global constant array, and the history is read in the kernel's body. The
result is bitwise the former switching kernel's and within 3e-14 rad of the former plain
kernel (different rounding of K_b, one reciprocal instead of divisions).

The control law is compiled into the kernel (:func:`_meas` for the measurement's part of it,
:func:`_eval` per regime, :func:`_controls` for the recorded outputs, :func:`_slide_rates` for
σ); it must stay the law of :mod:`bpicert.shared.sim.controllers`, which ``tests/test_lfm.py``
checks on the outputs and ``tests/test_lfm_saturation.py`` through the independent reference
(which uses the controllers module's functions, ``sliding_integrator_scale`` included).

The kernel is compiled by numba (``cache=True``: the first call of a fresh install compiles
for some tens of seconds, later processes load it from the cache in about a second). It loops
over samples serially; run several processes for more cores.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.errors import SpecError
from bpicert.shared.sim.contract import Batch, SimOptions, SimResult
from bpicert.shared.sim.controllers import equilibrium_integrators
from bpicert.shared.sim.lfm_kernels import MAX_COMPENSATOR_TERMS, kernel

__all__ = ["simulate_lfm", "step_size", "TINY_DELAY_MIN"]

F = NDArray[np.float64]

#: delays below this (min, 6 ms) are integrated as zero delay: a grid step would have to be
#: that short, and the difference is far below the accuracy contract (measured 9e-8 rad at
#: τ = 1e-4 min, ROP 400 ft/h, degree gains)
TINY_DELAY_MIN = 1e-4
#: λ·h of the RK4 step at the reference amplitude (chosen against the reference, see step_size)
_OMEGA_H = 0.15
_H_MAX = 1.0  # min; bounds the step where the loop is very slow


def step_size(batch: Batch, options: SimOptions) -> F:
    """The RK4 target step per sample, shape ``(n,)``, min (before it is fitted to τ_d).

    The fastest closed-loop rate of either channel, λ = a k_p p + √(a k_i p) with
    a = V_rop K_dls and p the largest loop-gain multiplier on the way (1/sin θ_inc for the
    azimuth — the BPI's K_b ≤ 1 only lowers it, so it is left out —, 1 for the inclination),
    bounds how fast the trajectory turns; RK4's error scales as (λh)⁴ times the size of the
    transient, so h = ω_h/λ · (0.015 rad / size)^¼, at most ``_H_MAX``. ω_h = 0.15 keeps
    random draws over the envelope ~10× inside the 1e-6 rad contract (tests/test_lfm.py).
    """
    a = batch.rop * batch.kdls
    inc_lo = np.minimum(batch.inc0, batch.inc0 + batch.step_inc)
    s = np.sin(np.maximum(inc_lo, options.min_inclination))
    p_azi = 1.0 / s
    lam_inc = a * np.abs(batch.kpi) + np.sqrt(a * np.abs(batch.kii))
    lam_azi = a * np.abs(batch.kpa) * p_azi + np.sqrt(a * np.abs(batch.kia) * p_azi)
    lam = np.maximum(np.maximum(lam_inc, lam_azi), 1e-12)
    size = np.maximum(np.maximum(np.abs(batch.step_inc), np.abs(batch.step_azi)), 0.015)
    if options.init == "zero":
        # the integrators then start away from equilibrium: the transient is the disturbance's
        size = size + (batch.drop + np.abs(batch.turn)) / batch.kdls
    return np.minimum(_OMEGA_H / lam * (0.015 / size) ** 0.25, _H_MAX)


def _grid(batch: Batch, options: SimOptions) -> tuple[F, NDArray[np.int64]]:
    """Per-sample step h and delay in steps m (τ_d = m h; m = 0 for no delay)."""
    h_target = step_size(batch, options)
    tau = batch.delay
    m = np.where(tau < TINY_DELAY_MIN, 0, np.maximum(np.ceil(tau / h_target - 1e-9), 1)).astype(
        np.int64
    )
    h = np.where(m == 0, h_target, tau / np.maximum(m, 1))
    return h, m


def simulate_lfm(batch: Batch, options: SimOptions) -> SimResult:
    """Simulate every sample of ``batch`` with the LFM.

    Parameters
    ----------
    batch : Batch
        Per-sample parameters, each of shape ``(n,)``, internal units (m, rad, min).
    options : SimOptions
        Controller, compensator order, saturation, initial integrators, horizon, output step,
        divergence bound and inclination limit.

    Returns
    -------
    SimResult
        ``inc``, ``azi``, ``u_inc``, ``u_azi``, ``duty``, ``toolface``: shape ``(n, n_t)`` at
        ``options.t_out``. ``status`` per sample: DIVERGED when |r − θ| exceeded
        ``options.divergence_bound`` (rad) in either channel, SINGULAR when θ_inc left
        (min_inclination, π − min_inclination), NONFINITE on NaN/inf; outputs after that
        moment are NaN. ``extras``: ``int_inc``, ``int_azi`` (integrator states, rad·min) and
        ``inc_meas``, ``azi_meas`` (the delayed measurements, rad), all ``(n, n_t)``, and
        ``step_min`` ``(n,)``, the RK4 step used, and ``switches`` ``(n,)``, the regime switches
        located with saturation (below/above/sliding on D = 1; negative if the per-step limit
        of 16 was reached and later switches in that step were integrated through).

    Raises
    ------
    ModelError
        If the batch's initial or reference inclination lies outside the model's domain.
    """
    batch.check_domain(options.min_inclination)
    if np.any(batch.delay < 0):
        raise SpecError("delay", float(batch.delay[batch.delay < 0][0]), "a delay >= 0 min")
    t_out = options.t_out
    n, n_t = batch.n, t_out.size
    i_inc0, i_azi0 = equilibrium_integrators(batch, options)
    prm = np.column_stack(
        [
            batch.rop,
            batch.kdls,
            batch.drop,
            batch.turn,
            batch.inc0,
            batch.azi0,
            batch.inc0 + batch.step_inc,
            batch.azi0 + batch.step_azi,
            batch.kpi,
            batch.kii,
            batch.kpa,
            batch.kia,
            i_inc0,
            i_azi0,
        ]
    )
    # the PI law is the BPI's series cut after its first term, s_0 = 1
    n_terms = options.compensator_terms if options.controller == "bpi" else 1
    if not 1 <= n_terms <= MAX_COMPENSATOR_TERMS:
        raise SpecError("compensator_terms", n_terms, f"an integer in 1..{MAX_COMPENSATOR_TERMS}")
    h, m = _grid(batch, options)
    out = np.empty((10, n, n_t))  # the kernel writes every entry (NaN after a stop)
    status = np.zeros(n, dtype=np.int8)
    switches = np.zeros(n)
    kernel(
        prm,
        h,
        m,
        n_terms,
        bool(options.saturate),
        t_out,
        float(options.divergence_bound),
        float(options.min_inclination),
        float(math.pi - options.min_inclination),
        out,
        status,
        switches,
    )
    return SimResult(
        t=t_out,
        inc=out[0],
        azi=out[1],
        ref_inc=prm[:, 6].copy(),
        ref_azi=prm[:, 7].copy(),
        u_inc=out[6],
        u_azi=out[7],
        duty=out[8],
        toolface=out[9],
        status=status,
        extras={
            "int_inc": out[2],
            "int_azi": out[3],
            "inc_meas": out[4],
            "azi_meas": out[5],
            "step_min": h,
            "switches": switches,
        },
    )
