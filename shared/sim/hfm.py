"""The batched high-fidelity simulator (docs/simulation.md §2): drilling cycle, toolface actuator.

Model
-----
Per sample, every drilling cycle of length ``t_cycle`` (``options.actuator``):

1. At the cycle start the attitude controller (:mod:`bpicert.shared.sim.controllers`'s law)
   runs once on the measurement θ(t − τ_d) (the *continuous* attitude at that instant;
   θ(t) = θ(0) for t < 0): U_inc, U_azi, duty cycle D = min(1, √(U_inc² + U_azi²)) and
   toolface reference φ_ref = atan2(U_azi, U_inc), held for the cycle. The integrators are
   updated after use, I ← I + e·t_cycle.
2. Steer phase, the first D·t_cycle: ω_ref = clip(k_p·wrap(φ_ref − φ), ±ω̂_tf).
   Neutral phase, the rest: ω_ref = ω̂_tf.
3. Velocity PI and first-order actuator: u = k_vp(ω_ref − ω) + k_vi∫(ω_ref − ω),
   T_a ω̇ = u − ω, φ̇ = ω; at t = 0 the tool rotates: ω = ω̂_tf, ∫ = ω̂_tf/k_vi, φ = 0.
4. Borehole: θ̇_inc = V_rop(K_dls cos φ − α sin θ_inc),
   θ̇_azi = V_rop/sin θ_inc · (K_dls sin φ − V_tr), with the actual toolface φ(t).

``options.saturate``: the HFM always clips D to 1 (a duty cycle cannot exceed one; φ_ref
does not depend on the scaling). With ``saturate=True`` the virtual control itself is scaled
to |U| ≤ 1 (that is what ``u_inc``/``u_azi`` report) and the integrators use the
conditional-integration anti-windup of :func:`~bpicert.shared.sim.controllers.integrator_rates`;
with ``saturate=False`` U is reported unscaled and the integrators always integrate. This
is the "LFM with saturation on" that the HFM approaches — provided the actuator becomes ideal
on the cycle's time scale: besides T_a → 0, k_p → ∞, t_cycle → 0 (docs/simulation.md §2) that needs
ω̂_tf·t_cycle → ∞ and k_vi·t_cycle → ∞, otherwise turning to φ_ref (up to π/ω̂_tf plus the
velocity loop's slow mode (1 + k_vp)/k_vi) eats the shrinking steer phase and a neutral phase
shorter than a turn stops averaging out (``tests/test_hfm.py`` shows both).

Method (why it is fast, and exact where it matters)
---------------------------------------------------
The actuator does not depend on the attitude. Between switches of ω_ref (phase change,
entering or leaving the rate limit, the wrap of φ_ref − φ through ±π) it is a linear system
with constant input, solved exactly: precomputed transition matrices for the standard
steps, the eigen-decomposition for any other duration, safeguarded Newton on the exact
solution for the switching times (also inside a dip of φ_ref − φ between two evaluation
points, where a crossing could hide). The borehole is driven by cos φ(t), sin φ(t) and
moves < 1e-3 rad per cycle; it is integrated by 4-stage Gauss–Legendre collocation (order 8,
one fixed-point sweep for the weak θ_inc dependence) on the exact toolface values, in steps
of ``step`` (default 0.25 s, a quarter turn of the free rotation) graded ⅛, ¼, ½, 1 after
every switch (the actuator's fast mode, ≈25 s⁻¹ with Table 4), with step ends on every
switch, on the measurement instant t − τ_d and on the output times. The only discretisation
error is that quadrature's.

Measured (``tests/test_hfm_accuracy.py``): against the same model at a 10× smaller step,
≤ 1e-8 rad over 400 min on the paper scenario and ≤ 4e-6 rad on random envelope draws with
gains up to the degree reading; against the plain RK4 of all states
(:mod:`bpicert.shared.sim.reference.hfm`) ~1e-12 rad per cycle. Beyond that the closed loop
itself amplifies differences: D moves φ at the next steer start by ω̂_tf·t_cycle·ΔD (63 rad
per unit of D), so with gains far above the degree reading (≳ 10×) two runs that differ by
1e-12 part after tens of minutes; no integrator can do better there.

The kernel (:mod:`bpicert.shared.sim.hfm_kernels`) is compiled by numba (``cache=True``), one
sample after another on one core: 25–40 ms per 400-min trajectory on the shared machine
(``benchmarks/bench_hfm.py``).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm, matrix_balance

from bpicert.shared.errors import SpecError
from bpicert.shared.model.series import sec_coefficients
from bpicert.shared.sim.contract import Actuator, Batch, SimOptions, SimResult
from bpicert.shared.sim.controllers import equilibrium_integrators

__all__ = ["simulate_hfm", "default_step", "REACH_TOLERANCE_RAD", "CYCLE_EXTRAS"]

F = NDArray[np.float64]

#: |wrap(φ_ref − φ)| below which the toolface counts as having reached its reference (5°)
REACH_TOLERANCE_RAD = math.radians(5.0)
_STEP_MAX_MIN = 0.25 / 60.0  # 0.25 s
#: step sizes after a switch of ω_ref, as fractions of ``step``: the fast actuator mode
#: (≈ 25 s⁻¹ with Table 4) decays over the short steps before the full ones take over
_GRADING = np.array([0.125, 0.25, 0.5, 1.0])
_COND_MAX = 1e6  # eigenvector condition number beyond which the modal solution is refused

#: per-cycle extras, each (n, n_cycles), in the order the kernel fills them
CYCLE_EXTRAS = (
    "cycle_duty",
    "cycle_toolface_ref",
    "cycle_toolface_actual",
    "cycle_reach_fraction",
    "cycle_effective_duty",
    "cycle_lateral_duty",
)


def default_step(actuator: Actuator) -> float:
    """The quadrature step, min: 0.25 s, at most a quarter of the cycle and a quarter turn
    of the free rotation (π/2)/ω̂_tf (0.25 s with Table 4)."""
    return min(_STEP_MAX_MIN, actuator.t_cycle / 4.0, 0.5 * math.pi / actuator.w_tf)


def _check_actuator(act: Actuator) -> None:
    for name in ("t_a", "k_vi", "w_tf", "t_cycle", "k_p"):
        v = getattr(act, name)
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise SpecError(
                f"actuator.{name}", v, "a positive, finite number (internal units, min)"
            )
    if not (math.isfinite(act.k_vp) and act.k_vp >= 0):
        raise SpecError("actuator.k_vp", act.k_vp, "a finite number >= 0")


def _regimes(act: Actuator) -> list[tuple[F, F]]:
    """(A, b) of ẋ = A x + b, x = [e, ω, ζ = k_vi ∫(ω_ref − ω)], for the three regimes."""
    ta, kvp, kvi, kp, w = act.t_a, act.k_vp, act.k_vi, act.k_p, act.w_tf
    a_lin = np.array(
        [[0.0, -1.0, 0.0], [kvp * kp / ta, -(1.0 + kvp) / ta, 1.0 / ta], [kvi * kp, -kvi, 0.0]]
    )
    a_const = np.array([[0.0, -1.0, 0.0], [0.0, -(1.0 + kvp) / ta, 1.0 / ta], [0.0, -kvi, 0.0]])

    def b(c: float) -> F:
        return np.array([0.0, kvp * c / ta, kvi * c])

    return [(a_lin, np.zeros(3)), (a_const, b(w)), (a_const, b(-w))]


@lru_cache(maxsize=16)
def _actuator_tables(act: Actuator, step: float) -> tuple[NDArray, ...]:
    """Eigen-decompositions and step transition matrices of the three regimes.

    Returns ``lam`` (3, 3) complex, ``vec``/``vinv`` (3, 3, 3) complex, ``vb`` (3, 3) complex
    (V⁻¹b), ``pre`` (3, n_levels, 5, 3, 4): [Φ | γ] for the four Gauss nodes and the end of
    each graded step size.
    """
    c, _, _ = _gauss4()
    lam = np.empty((3, 3), complex)
    vec = np.empty((3, 3, 3), complex)
    vinv = np.empty((3, 3, 3), complex)
    vb = np.empty((3, 3), complex)
    hs = step * _GRADING
    pre = np.empty((3, hs.size, c.size + 1, 3, 4))
    for r, (a, b) in enumerate(_regimes(act)):
        bal, scale = matrix_balance(a, permute=False, separate=True)
        sc = scale[0]
        lr, vr = np.linalg.eig(bal)
        cond = np.linalg.cond(vr)
        if not cond < _COND_MAX:
            raise SpecError(
                "actuator",
                act,
                f"constants whose actuator modes are not (nearly) repeated (regime {r}: "
                f"eigenvector condition {cond:.3g})",
            )
        lam[r] = lr
        vec[r] = sc[:, None] * vr
        vinv[r] = np.linalg.inv(vr) / sc[None, :]
        vb[r] = vinv[r] @ b
        aug = np.zeros((4, 4))
        aug[:3, :3] = a
        aug[:3, 3] = b
        for lev, hl in enumerate(hs):
            for k, tau in enumerate([*(c * hl), hl]):
                pre[r, lev, k] = expm(aug * tau)[:3]
        # the two exact solutions must agree (guards the modal one used for partial steps)
        x0 = np.array([0.3, act.w_tf, act.w_tf])
        z = lr * step
        safe = np.where(z == 0, 1.0, z)
        phi1 = np.where(z == 0, 1.0, np.expm1(z) / safe)
        modal = (vec[r] @ (np.exp(z) * (vinv[r] @ x0) + step * phi1 * vb[r])).real
        ref = pre[r, -1, -1] @ np.append(x0, 1.0)
        if not np.allclose(modal, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max()):
            raise SpecError("actuator", act, "constants for which the modal solution is accurate")
    return lam, vec, vinv, vb, pre


@lru_cache(maxsize=1)
def _gauss4() -> tuple[F, F, F]:
    """Gauss–Legendre nodes c (4,), weights b (4,) on [0, 1] and collocation matrix a (4, 4)."""
    x, w = np.polynomial.legendre.leggauss(4)
    c = 0.5 * (x + 1.0)
    b = 0.5 * w
    a = np.empty((4, 4))
    P = np.polynomial.Polynomial
    for j in range(4):
        lj = P([1.0])
        for m in range(4):
            if m != j:
                lj = lj * P([-c[m], 1.0]) / (c[j] - c[m])
        ij = lj.integ()
        a[:, j] = ij(c) - ij(0.0)
    return c, b, a


def simulate_hfm(
    batch: Batch,
    options: SimOptions,
    *,
    step: float | None = None,
    reach_tolerance: float = REACH_TOLERANCE_RAD,
) -> SimResult:
    """Simulate the HFM for every sample of ``batch``.

    Parameters
    ----------
    batch : Batch
        Per-sample parameters, each (n,), internal units (m, rad, min). ``delay`` ≥ 0.
    options : SimOptions
        Controller, saturation (see the module docstring), init, horizon, output step and the
        actuator constants ``options.actuator`` (Table 4 defaults, minutes).
    step : float, optional
        Quadrature step of the borehole integration, min (default :func:`default_step`).
    reach_tolerance : float
        rad; |wrap(φ_ref − φ)| at which the toolface counts as having reached φ_ref.

    Returns
    -------
    SimResult
        ``t`` (n_t,) = ``options.t_out``; ``inc``, ``azi`` (n, n_t) rad, the true attitude;
        ``u_inc``, ``u_azi``, ``duty``, ``toolface`` (n, n_t): the controls of the cycle
        running at each output time (a cycle starting exactly then counts); ``status`` (n,):
        DIVERGED when |r − θ| > ``options.divergence_bound`` in either channel, SINGULAR when
        θ_inc left (min_inclination, π − min_inclination), NONFINITE; checked at every cycle
        start, and from that time on the sample's outputs are NaN. ``extras``:

        - ``toolface_actual`` (n, n_t) rad: the achieved toolface φ at the output times,
          wrapped into (−π, π];
        - ``cycle_t`` (n_cycles,) min: cycle start times;
        - ``cycle_duty``, ``cycle_toolface_ref`` (n, n_cycles): D and φ_ref of each cycle;
        - ``cycle_toolface_actual`` (n, n_cycles) rad: the direction of the curvature
          delivered during the steer phase, atan2(∫sin φ dt, ∫cos φ dt) over it (NaN when
          D = 0);
        - ``cycle_reach_fraction`` (n, n_cycles): the fraction of the steer phase spent before
          |wrap(φ_ref − φ)| first falls to ``reach_tolerance`` (1 when it never does, NaN
          when D = 0) — the time a low duty cycle loses;
        - ``cycle_effective_duty``, ``cycle_lateral_duty`` (n, n_cycles): (1/t_cycle)∫cos(φ −
          φ_ref) dt and (1/t_cycle)∫sin(φ − φ_ref) dt over the whole cycle: the curvature
          actually delivered along and across φ_ref, as a fraction of K_dls (the LFM's is D
          and 0).
    """
    from bpicert.shared.sim.hfm_kernels import P_COLUMNS, run_batch

    batch.check_domain(options.min_inclination)
    act = options.actuator
    _check_actuator(act)
    if np.any(batch.delay < 0):
        raise SpecError("delay", float(batch.delay[batch.delay < 0][0]), "a delay >= 0 min")
    h = default_step(act) if step is None else float(step)
    if not (0 < h <= act.t_cycle and math.isfinite(h)):
        raise SpecError("step", step, f"a positive step no longer than t_cycle = {act.t_cycle} min")
    if not (0 < reach_tolerance < math.pi):
        raise SpecError("reach_tolerance", reach_tolerance, "an angle in (0, π) rad")
    lam, vec, vinv, vb, pre = _actuator_tables(act, h)
    amat = np.array([a for a, _ in _regimes(act)])
    bvec = np.array([b for _, b in _regimes(act)])
    gl_c, gl_b, gl_a = _gauss4()

    n = batch.n
    i_inc0, i_azi0 = equilibrium_integrators(batch, options)
    cols = dict(
        rop=batch.rop, kdls=batch.kdls, drop=batch.drop, turn=batch.turn, delay=batch.delay,
        inc0=batch.inc0, azi0=batch.azi0, ref_inc=batch.inc0 + batch.step_inc,
        ref_azi=batch.azi0 + batch.step_azi, kpi=batch.kpi, kii=batch.kii, kpa=batch.kpa,
        kia=batch.kia, i_inc0=i_inc0, i_azi0=i_azi0,
    )  # fmt: skip
    prm = np.ascontiguousarray(np.column_stack([cols[k] for k in P_COLUMNS]), dtype=float)
    t_out = options.t_out
    t_cycle = act.t_cycle
    n_cyc = int(math.ceil(options.horizon / t_cycle - 1e-9))
    out = np.full((7, n, t_out.size), np.nan)
    cyc = np.full((len(CYCLE_EXTRAS), n, n_cyc), np.nan)
    status = np.zeros(n, dtype=np.int8)
    coef = np.array([float(s) for s in sec_coefficients(options.compensator_terms)])
    b_sw = act.w_tf / act.k_p  # |e| beyond which the position loop hits the rate limit
    run_batch(
        prm, coef, options.controller == "bpi", bool(options.saturate), t_cycle, n_cyc,
        h * _GRADING, (lam, vec, vinv, vb, amat, bvec), pre, act.w_tf, b_sw, b_sw < math.pi,
        gl_c, gl_b, gl_a, t_out,
        float(options.min_inclination), float(options.divergence_bound), float(reach_tolerance),
        out, cyc, status,
    )  # fmt: skip
    extras = {"toolface_actual": out[6], "cycle_t": np.arange(n_cyc) * t_cycle}
    extras.update({name: cyc[k] for k, name in enumerate(CYCLE_EXTRAS)})
    return SimResult(
        t=t_out,
        inc=out[0],
        azi=out[1],
        ref_inc=cols["ref_inc"].copy(),
        ref_azi=cols["ref_azi"].copy(),
        u_inc=out[2],
        u_azi=out[3],
        duty=out[4],
        toolface=out[5],
        status=status,
        extras=extras,
    )
