"""The batched high-fidelity simulator (docs/simulation.md §2): drilling cycle, toolface actuator.

Model
-----
Per sample, every drilling cycle of length ``t_cycle`` (``options.actuator``, or per sample
``batch.t_cycle``):

1. At the cycle start the attitude controller (:mod:`bpicert.shared.sim.controllers`'s law)
   runs once on the measurement θ(t − τ_d) (the *continuous* attitude at that instant;
   θ(t) = θ(0) for t < 0): U_inc, U_azi, duty cycle D = min(1, √(U_inc² + U_azi²)) and
   toolface reference φ_ref = atan2(U_azi, U_inc), held for the cycle. The integrators are
   updated after use, I ← I + e·t_cycle.
2. Steer phase, the first D·t_cycle: the position loop ω_ref = clip(k_p·wrap(φ_ref − φ), ±ω̂_tf)
   and the steering force acts (curvature K_dls along the actual toolface φ).
   Neutral phase, the rest, in one of two schemes (``actuator.neutral``):

   - ``"release"`` (default): the steering force is released — no steering curvature —
     while the position loop keeps tracking φ_ref; the tool starts at rest, φ = ω = ∫ = 0.
   - ``"rotate"``: ω_ref = ω̂_tf, the tool rotates and the curvature acts along the rotating
     toolface; the tool starts rotating, ω = ω̂_tf, ∫ = ω̂_tf/k_vi, φ = 0.
3. Velocity PI and first-order actuator: u = k_vp(ω_ref − ω) + k_vi∫(ω_ref − ω),
   T_a ω̇ = u − ω, φ̇ = ω.
4. Borehole: θ̇_inc = V_rop(s K_dls cos φ − α sin θ_inc),
   θ̇_azi = V_rop/sin θ_inc · (s K_dls sin φ − V_tr); s = 1 while the force acts.

``options.saturate``: the HFM always clips D to 1 (a duty cycle cannot exceed one; φ_ref
does not depend on the scaling). With ``saturate=True`` the virtual control itself is scaled
to |U| ≤ 1 (that is what ``u_inc``/``u_azi`` report) and the integrators use the
conditional-integration anti-windup of :func:`~bpicert.shared.sim.controllers.integrator_rates`;
with ``saturate=False`` U is reported unscaled and the integrators always integrate. This
is the "LFM with saturation on" that the HFM approaches, in both schemes — provided the
actuator becomes ideal on the cycle's time scale: besides T_a → 0, k_p → ∞, t_cycle → 0
that needs ω̂_tf·t_cycle → ∞ and k_vi·t_cycle → ∞, otherwise turning to φ_ref (up to π/ω̂_tf
plus the velocity loop's slow mode (1 + k_vp)/k_vi) eats the shrinking steer phase, and under
``rotate`` a neutral phase shorter than a turn stops averaging out (docs/simulation.md §2.5,
``tests/test_hfm.py``).

Method (why it is fast, and exact where it matters)
---------------------------------------------------
The actuator does not depend on the attitude. Between switches of ω_ref (phase change under
``rotate``, entering or leaving the rate limit, the wrap of φ_ref − φ through ±π) it is a
linear system with constant input, solved exactly: transition matrices for the standard
steps, the eigen-decomposition for any other duration, safeguarded Newton on the exact
solution for the switching times (also inside a dip of φ_ref − φ between two evaluation
points, where a crossing could hide). While the force acts, the borehole is driven by cos φ(t),
sin φ(t) and moves < 1e-3 rad per cycle; it is integrated by 4-stage Gauss–Legendre
collocation (order 8, one fixed-point sweep for the weak θ_inc dependence) on the exact
toolface values, in steps of ``step`` (default 0.25 s, a quarter turn of the free rotation)
graded ⅛, ¼, ½, 1 after every switch (the actuator's fast mode, ≈25 s⁻¹ with Table 4), with
step ends on every switch, on the measurement instant t − τ_d and on the output times.

Under ``release`` two more facts are used. (a) While the force is released the borehole's
right-hand side does not contain φ: θ_inc and θ_azi have a closed form over the whole neutral
phase, and the actuator needs no stepping once the position loop's linear regime is entered
with the bound Σ|V_0k m_k| on |φ_ref − φ| below the regime's limit (its modes only decay, so no
switch can follow): one exact evaluation carries it to the cycle end. (b) In the steer phase,
once no switch can follow and the actuator's modes have decayed so far that a longer
Gauss–Legendre step is as accurate as the standard one (Σ|V_0k m_k|(|λ_k|·2h)⁸ ≤ ``_Q_MAX``),
the steps double, up to 16·``step``.

Measured (``tests/test_hfm_accuracy.py``, ``tests/test_hfm_schemes.py``): against the same
model at a 10× smaller step over 400 min, ``release`` ≈ 1e-13 rad, ``rotate`` ≤ 1.4e-7 rad on
the paper scenario and up to a few 1e-6 rad on random draws with gains up to the degree
reading; against fixed-step RK4 of all five states (:mod:`bpicert.shared.sim.reference.hfm`
and the compiled one of ``tests/test_hfm_schemes.py``) ~1e-12 rad per cycle. Beyond that the
closed loop itself amplifies differences: under ``rotate`` D moves φ at the next steer start
by ω̂_tf·t_cycle·ΔD (63 rad per unit of D), so with gains far above the degree reading (≳ 10×)
two runs that differ by 1e-12 part after tens of minutes; no integrator can do better there.

The kernel (:mod:`bpicert.shared.sim.hfm_kernels`) is compiled by numba (``cache=True``), one
sample after another on one core (``benchmarks/bench_hfm.py`` measures it per scheme).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.errors import SpecError
from bpicert.shared.model.series import sec_coefficients
from bpicert.shared.sim.contract import Actuator, Batch, SimOptions, SimResult
from bpicert.shared.sim.controllers import equilibrium_integrators

__all__ = ["simulate_hfm", "default_step", "REACH_TOLERANCE_RAD", "CYCLE_EXTRAS"]

F = NDArray[np.float64]

#: |wrap(φ_ref − φ)| below which the toolface counts as having reached its reference (5°)
REACH_TOLERANCE_RAD = math.radians(5.0)
_STEP_MAX_MIN = 0.25 / 60.0  # 0.25 s
#: step sizes as fractions of ``step``: after a switch of ω_ref the fast actuator mode (≈ 25 s⁻¹
#: with Table 4) decays over the first four; the longer ones only under ``release`` (module doc)
_GRADING = np.array([0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0])
_N_STD = 4  # the levels every scheme uses (up to ``step`` itself)
#: a longer step is taken when Σ|V_0k m_k|(|λ_k| h)⁸ ≤ this: the Gauss–Legendre error of such a
#: step is then ≲ 6e-12·h·V_rop·K_dls rad, far below the standard step's (docs/simulation.md §2.4)
_Q_MAX = 1e-2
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


def default_step(actuator: Actuator, t_cycle: float | None = None) -> float:
    """The quadrature step, min: 0.25 s, at most a quarter of the cycle (``t_cycle``, default
    the actuator's) and a quarter turn of the free rotation (π/2)/ω̂_tf (0.25 s with Table 4)."""
    tc = actuator.t_cycle if t_cycle is None else t_cycle
    return min(_STEP_MAX_MIN, tc / 4.0, 0.5 * math.pi / actuator.w_tf)


def _regimes(act: Actuator, k_p: F) -> tuple[F, F]:
    """(A, b) of ẋ = A x + b, x = [e, ω, ζ = k_vi ∫(ω_ref − ω)], for the three regimes and
    each position-loop gain: A (m, 3, 3, 3), b (m, 3, 3) for k_p (m,)."""
    ta, kvp, kvi, w = act.t_a, act.k_vp, act.k_vi, act.w_tf
    m = k_p.shape[0]
    a = np.zeros((m, 3, 3, 3))
    a[:, :, 0, 1] = -1.0
    a[:, :, 1, 1] = -(1.0 + kvp) / ta
    a[:, :, 1, 2] = 1.0 / ta
    a[:, :, 2, 1] = -kvi
    a[:, 0, 1, 0] = kvp * k_p / ta  # regime 0: ω_ref = k_p e
    a[:, 0, 2, 0] = kvi * k_p
    b = np.zeros((m, 3, 3))
    for r, c in ((1, w), (2, -w)):  # regimes 1, 2: ω_ref = ±ω̂_tf
        b[:, r, 1] = kvp * c / ta
        b[:, r, 2] = kvi * c
    return a, b


def _balance(a: F) -> F:
    """Diagonal similarity scales d (..., 3) with d⁻¹ A d balanced (row and column norms of
    the off-diagonal part within a factor of 2: Parlett–Reinsch, powers of two, vectorised)."""
    a = a.copy()
    d = np.ones(a.shape[:-1])
    off = 1.0 - np.eye(3)
    for _ in range(20):
        done = True
        for i in range(3):
            c = np.abs(a[..., :, i] * off[:, i]).sum(axis=-1)
            r = np.abs(a[..., i, :] * off[i, :]).sum(axis=-1)
            ok = (c > 0) & (r > 0)
            # f = the power of two nearest √(r/c), exactly (frexp, not a rounded log)
            mant, ex = np.frexp(np.sqrt(np.where(ok, r / np.where(ok, c, 1.0), 1.0)))
            f = np.ldexp(1.0, ex - (mant < math.sqrt(0.5)))
            if np.any(f != 1.0):
                done = False
            a[..., :, i] *= f[..., None]
            a[..., i, :] /= f[..., None]
            d[..., i] *= f
        if done:
            break
    return d


def _expm(m: F) -> F:
    """e^M for a stack of small matrices (..., k, k): scaling and squaring of a degree-16
    Taylor polynomial (‖M/2^s‖₁ ≤ ½, remainder < 1e-20). Independent of the modal solution it
    checks."""
    norm = np.abs(m).sum(axis=-2).max(axis=-1)
    s = np.maximum(0, np.ceil(np.log2(np.maximum(norm, 1e-300) / 0.5))).astype(int)
    a = m / (2.0 ** s)[..., None, None]
    eye = np.broadcast_to(np.eye(m.shape[-1]), m.shape)
    term, out = eye, eye.copy()
    for k in range(1, 17):
        term = term @ a / k
        out = out + term
    for i in range(int(s.max(initial=0))):
        out = np.where((i < s)[..., None, None], out @ out, out)
    return out


def _tables(act: Actuator, k_p: F, step: F) -> tuple[NDArray, ...]:
    """The exact actuator solution for each (k_p, step) pair, all three regimes.

    Returns ``lam`` (m, 3, 3) complex, ``vec``/``vinv`` (m, 3, 3, 3) complex, ``vb`` (m, 3, 3)
    complex (V⁻¹b), ``amat`` (m, 3, 3, 3), ``bvec`` (m, 3, 3), ``pre`` (m, 3, n_levels, 5, 3, 4):
    [Φ | γ] of x(τ) = Φ x₀ + γ at the four Gauss nodes and the end of each graded step size,
    and ``stable0`` (m,): regime 0's modes all decay. Built from the eigen-decomposition of the
    balanced matrices (LAPACK, matrix by matrix) and :func:`~.hfm_kernels.modal_tables` (plain
    loops): each table comes out the same, to the last bit, whatever else is in the batch.
    Checked against the matrix exponential at the standard step; a SpecError when the modes
    are (nearly) repeated or the two disagree.
    """
    a, b = _regimes(act, k_p)
    d = _balance(a)
    bal = a / d[..., :, None] * d[..., None, :]
    lam, vr = np.linalg.eig(bal)
    cond = np.linalg.cond(vr)
    bad = ~(cond < _COND_MAX)
    if bad.any():
        m, r = np.argwhere(bad)[0]
        raise SpecError(
            "actuator",
            f"k_p = {k_p[m]:g} 1/min (regime {r})",
            f"constants whose actuator modes are not (nearly) repeated (eigenvector condition "
            f"{cond[m, r]:.3g})",
        )
    vec = d[..., :, None] * vr
    vinv = np.linalg.inv(vr) / d[..., None, :]
    vb = np.einsum("...ij,...j->...i", vinv, b)
    from bpicert.shared.sim.hfm_kernels import modal_tables

    gl_c = _gauss4()[0]
    taus = step[:, None, None] * (_GRADING[:, None] * np.append(gl_c, 1.0)[None, :])  # (m, L, 5)
    pre = np.empty((*lam.shape[:2], *taus.shape[1:], 3, 4))
    modal_tables(lam, vec, vinv, vb, taus, pre)
    # the modal solution must agree with the matrix exponential (it is used for every step)
    aug = np.zeros((*a.shape[:2], 4, 4))
    aug[..., :3, :3] = a
    aug[..., :3, 3] = b
    ref = _expm(aug * step[:, None, None, None])[..., :3, :]
    got = pre[:, :, _N_STD - 1, -1]
    scale = np.abs(ref).max(axis=(-2, -1), keepdims=True)
    off = np.abs(got - ref) > 1e-9 * (np.abs(ref) + scale)
    if off.any():
        m, r = np.argwhere(off.any(axis=(-2, -1)))[0]
        raise SpecError(
            "actuator", f"k_p = {k_p[m]:g} 1/min (regime {r})",
            "constants for which the modal solution is accurate",
        )  # fmt: skip
    stable0 = np.all(lam[:, 0].real < 0.0, axis=-1)
    return lam, vec, vinv, vb, a, b, pre, stable0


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


def _per_sample(batch: Batch, act: Actuator, name: str, unit: str) -> F:
    """``batch.<name>`` when given, else the actuator's value; (n,), each > 0 and finite."""
    given = getattr(batch, name)
    v = np.full(batch.n, getattr(act, name)) if given is None else np.asarray(given, float)
    bad = ~(np.isfinite(v) & (v > 0))
    if bad.any():
        raise SpecError(name, float(v[bad][0]), f"a positive, finite value ({unit})")
    return v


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
        ``t_cycle`` and ``k_p`` (min, 1/min), when given, override the actuator's per sample.
    options : SimOptions
        Controller, saturation (see the module docstring), init, horizon, output step and the
        actuator constants ``options.actuator`` (Table 4 defaults, minutes; the neutral-phase
        scheme ``neutral``).
    step : float, optional
        Quadrature step of the borehole integration, min, the same for every sample (default
        :func:`default_step` per sample).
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
        - ``cycle_t`` min: cycle start times, (n_cycles,) when every sample has the same
          cycle length, else (n, n_cycles) with NaN after a sample's last cycle (as every
          ``cycle_*`` array);
        - ``cycle_duty``, ``cycle_toolface_ref`` (n, n_cycles): D and φ_ref of each cycle;
        - ``cycle_toolface_actual`` (n, n_cycles) rad: the direction of the curvature
          delivered during the steer phase, atan2(∫sin φ dt, ∫cos φ dt) over it (NaN when
          D = 0);
        - ``cycle_reach_fraction`` (n, n_cycles): the fraction of the steer phase spent before
          |wrap(φ_ref − φ)| first falls to ``reach_tolerance`` (1 when it never does, NaN
          when D = 0) — the time a low duty cycle loses;
        - ``cycle_effective_duty``, ``cycle_lateral_duty`` (n, n_cycles): (1/t_cycle)∫s·cos(φ −
          φ_ref) dt and (1/t_cycle)∫s·sin(φ − φ_ref) dt over the cycle (s = 1 while the
          steering force acts): the curvature actually delivered along and across φ_ref, as
          a fraction of K_dls (the LFM's is D and 0).
    """
    from bpicert.shared.sim.hfm_kernels import P_COLUMNS, run_batch

    batch.check_domain(options.min_inclination)
    act = options.actuator
    if np.any(batch.delay < 0):
        raise SpecError("delay", float(batch.delay[batch.delay < 0][0]), "a delay >= 0 min")
    t_cyc = _per_sample(batch, act, "t_cycle", "min")
    k_p = _per_sample(batch, act, "k_p", "1/min")
    if step is None:
        h = np.minimum(np.minimum(_STEP_MAX_MIN, t_cyc / 4.0), 0.5 * math.pi / act.w_tf)
    else:
        h = np.full(batch.n, float(step))
        if not (math.isfinite(step) and 0 < step <= t_cyc.min()):
            raise SpecError(
                "step", step, f"a positive step no longer than t_cycle = {t_cyc.min():g} min"
            )
    if not (0 < reach_tolerance < math.pi):
        raise SpecError("reach_tolerance", reach_tolerance, "an angle in (0, π) rad")
    # one set of actuator tables per distinct (k_p, step) of the batch
    pairs, tidx = np.unique(np.column_stack([k_p, h]), axis=0, return_inverse=True)
    lam, vec, vinv, vb, amat, bvec, pre, stable0 = _tables(act, pairs[:, 0], pairs[:, 1])
    b_sw = act.w_tf / pairs[:, 0]  # |e| beyond which the position loop hits the rate limit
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
    n_cyc = np.ceil(options.horizon / t_cyc - 1e-9).astype(np.int64)
    out = np.full((7, n, t_out.size), np.nan)
    cyc = np.full((len(CYCLE_EXTRAS), n, int(n_cyc.max())), np.nan)
    status = np.zeros(n, dtype=np.int8)
    coef = np.array([float(s) for s in sec_coefficients(options.compensator_terms)])
    run_batch(
        prm, coef, options.controller == "bpi", bool(options.saturate), act.neutral == "release",
        t_cyc, n_cyc, np.ascontiguousarray(h[:, None] * _GRADING), _N_STD,
        np.ascontiguousarray(tidx.ravel().astype(np.int64)), lam, vec, vinv, vb, amat, bvec,
        pre, stable0, act.w_tf, b_sw, _Q_MAX, gl_c, gl_b, gl_a, t_out,
        float(options.min_inclination), float(options.divergence_bound), float(reach_tolerance),
        out, cyc, status,
    )  # fmt: skip
    k = np.arange(cyc.shape[2])
    if np.all(t_cyc == t_cyc[0]):
        cycle_t = k * t_cyc[0]
    else:
        cycle_t = np.where(k[None, :] < n_cyc[:, None], k[None, :] * t_cyc[:, None], np.nan)
    extras = {"toolface_actual": out[6], "cycle_t": cycle_t}
    extras.update({name: cyc[i] for i, name in enumerate(CYCLE_EXTRAS)})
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
