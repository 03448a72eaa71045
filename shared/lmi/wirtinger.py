"""``delay-wirtinger`` and ``delay-jensen``: delay-dependent Lyapunov–Krasovskii certificates.

System ẋ = A x + A_d x(t − h), constant delay h. For the azimuth loop with the delayed
measurement (see :mod:`bpicert.shared.lmi.delay_margin`): A = [[0, 0], [a₁p, 0]],
A_d = [[0, −1], [0, −a₂p]], both affine in p, so over p ∈ [1, p̄] the pair (A, A_d)(λ) is the
convex combination of its two vertex pairs.

Wirtinger (Seuret & Gouaisbaut 2013, Automatica 49(9), Thm 5): ζ = [x, x(t−h), (1/h)∫x],

    V = ηᵀPη + ∫_{t−h}^t xᵀSx + h ∫_{−h}^0 ∫_{t+θ}^t ẋᵀRẋ,   η = [x, ∫_{t−h}^t x] = G₁ζ,
    G₁ = [e₁; h e₃],  G₀ = [A e₁ + A_d e₂; e₁ − e₂],  G_x = A e₁ + A_d e₂ (so ẋ = G_xζ),
    Φ = He(G₁ᵀPG₀) + e₁ᵀSe₁ − e₂ᵀSe₂ − (e₁−e₂)ᵀR(e₁−e₂) − 3(e₁+e₂−2e₃)ᵀR(e₁+e₂−2e₃),
    V̇ ≤ ζᵀ(Φ + h²G_xᵀRG_x)ζ  ⇐  [[Φ, hG_xᵀR], [hRG_x, −R]] ≺ 0,  P, S, R ≻ 0.

Jensen (the classical bound, ζ = [x, x(t−h)], η = x): the same without the e₃ row and the
Wirtinger term 3ΩᵀRΩ. On the published benchmark they give 4.47 (Jensen) and 6.059
(Wirtinger) against the exact 6.1726.

Polytope (vertex-dependent matrices): P(λ) = Σλ_iP_i, and likewise S, R for a constant but
unknown p ("frozen", the default); every term is then a homogeneous quadratic form
Σ_{ij}λ_iλ_j M_ij in λ ∈ simplex, certified by M_ii ≺ 0 and M_ij + M_ji ≺ 0 (i < j).
``variation="rate"`` allows p(t) to vary with |β̇| ≤ build rate: S and R common, P(λ) vertex
dependent, and the term G₁ᵀṖG₁ with λ̇ at both vertices of its interval.

Numerics: one diagonal similarity and one time scale for all vertices (entries ~1e-5
otherwise); each LMI maximises a margin t with P, S, R ≼ I (so t is meaningful: the LMIs are
homogeneous) and h is a cvxpy Parameter, so a bisection compiles once. A point counts as
feasible only when the returned matrices pass the float64 eigenvalue check (every LMI block
≺ 0 and P, S, R ≻ 0); the certificate stores those margins. The bisection on h is bracketed
by the exact delay margin of the vertices, which no valid certificate can exceed.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray
from scipy.linalg import matrix_balance

from bpicert.shared.errors import SpecError
from bpicert.shared.lmi.bisect import bisect
from bpicert.shared.lmi.delay_margin import (
    delay_beta_bar,
    delay_matrices,
    frozen_delay_margin,
    matrix_delay_margin,
)
from bpicert.shared.lmi.result import AzimuthLoop, LmiResult, LmiStatus, SolverStats

__all__ = ["DelayBound", "delay_lmi_hmax", "delay_wirtinger", "delay_jensen"]

F = NDArray[np.float64]
METHODS = ("wirtinger", "jensen")
VARIATIONS = ("frozen", "rate")
_FEASIBLE_T = 1e-9  # smallest optimised margin t (relative to the ≼ I normalisation) we accept


@dataclass(frozen=True, slots=True)
class DelayBound:
    """Largest certified delay of one (method, vertex set) bisection.

    h_max is in the caller's time unit (0.0 when even a tiny delay is not certified);
    margins are the a-posteriori eigenvalue margins at h_max (positive = satisfied).
    """

    h_max: float
    status: LmiStatus
    h_exact: float
    margins: dict[str, float] = field(default_factory=dict)
    matrices: dict[str, F] = field(default_factory=dict)
    n_solves: int = 0
    iterations: int = 0
    setup_time_s: float = 0.0
    raw_status: str = ""


def _scaling(a_list: Sequence[F], ad_list: Sequence[F]) -> tuple[F, float]:
    """Diagonal similarity d (x = diag(d) z) and time unit c (t = c τ) for all vertices."""
    mag = sum(np.abs(a) + np.abs(ad) for a, ad in zip(a_list, ad_list, strict=True))
    _, (d, _) = matrix_balance(mag + np.eye(len(mag)) * 1e-300, permute=False, separate=True)
    dm, di = np.diag(d), np.diag(1.0 / d)
    c = 1.0 / max(
        np.linalg.norm(di @ (a + ad) @ dm, 2) for a, ad in zip(a_list, ad_list, strict=True)
    )
    return d, c


def _blocks(
    method: str,
    a_list: Sequence[F],
    ad_list: Sequence[F],
    P: Sequence[Any],
    S: Sequence[Any],
    R: Sequence[Any],
    h: Any,
    h2: Any,
    rate: float,
    bmat: Callable[[list[list[Any]]], Any],
) -> list[Any]:
    """The symmetric LMI blocks (each must be ≺ 0) for numpy or cvxpy operands."""
    n, nv = a_list[0].shape[0], len(a_list)
    m = 3 * n if method == "wirtinger" else 2 * n
    eye = np.eye(n)
    e = [
        np.hstack([eye if k == j else np.zeros((n, n)) for k in range(m // n)])
        for j in range(m // n)
    ]
    e1, e2 = e[0], e[1]
    gx = [a @ e1 + ad @ e2 for a, ad in zip(a_list, ad_list, strict=True)]
    if method == "wirtinger":
        z = np.zeros((n, m))
        E1, E3 = np.vstack([e1, z]), np.vstack([z, e[2]])
        g0 = [np.vstack([g, e1 - e2]) for g in gx]
        omega = e1 + e2 - 2.0 * e[2]
    else:
        E1, E3 = e1, None
        g0 = gx

    def he(x: Any) -> Any:
        return x + x.T

    def g1_quad(x: Any) -> Any:  # G₁ᵀ X G₁ with G₁ = E1 + h E3
        if E3 is None:
            return E1.T @ x @ E1
        return E1.T @ x @ E1 + h * (E1.T @ x @ E3 + E3.T @ x @ E1) + h2 * (E3.T @ x @ E3)

    def m_ij(i: int, j: int, pdot: Any) -> Any:
        s_bar = 0.5 * (S[i] + S[j])
        r_bar = 0.5 * (R[i] + R[j])
        pg = E1.T @ P[i] @ g0[j]
        if E3 is not None:
            pg = pg + h * (E3.T @ P[i] @ g0[j])
        phi = he(pg) + e1.T @ s_bar @ e1 - e2.T @ s_bar @ e2 - (e1 - e2).T @ r_bar @ (e1 - e2)
        if method == "wirtinger":
            phi = phi - 3.0 * (omega.T @ r_bar @ omega)
        if pdot is not None:
            phi = phi + g1_quad(pdot)
        off = h * (R[i] @ gx[j])
        return bmat([[phi, off.T], [off, -r_bar]])

    pdots: list[Any] = [None]
    if rate > 0.0 and nv == 2:
        pdots = [rate * (P[0] - P[1]), -rate * (P[0] - P[1])]
    out = []
    for pdot in pdots:
        for i in range(nv):
            out.append(m_ij(i, i, pdot))
            for j in range(i + 1, nv):
                out.append(0.5 * (m_ij(i, j, pdot) + m_ij(j, i, pdot)))
    return [0.5 * (b + b.T) for b in out]


class _Problem:
    """One compiled LMI family; ``solve(h)`` returns (t*, a-posteriori margins, matrices)."""

    def __init__(
        self,
        method: str,
        a_list: Sequence[F],
        ad_list: Sequence[F],
        common_sr: bool,
        rate: float,
        solver: str,
    ) -> None:
        n, nv = a_list[0].shape[0], len(a_list)
        self.method, self.a_list, self.ad_list, self.rate, self.solver = (
            method,
            a_list,
            ad_list,
            rate,
            solver,
        )
        np_ = 2 * n if method == "wirtinger" else n
        self.P = [cp.Variable((np_, np_), symmetric=True) for _ in range(nv)]
        k = 1 if common_sr else nv
        s = [cp.Variable((n, n), symmetric=True) for _ in range(k)]
        r = [cp.Variable((n, n), symmetric=True) for _ in range(k)]
        self.S, self.R = s * (nv // k), r * (nv // k)
        self.h = cp.Parameter(nonneg=True, value=1.0)
        self.h2 = cp.Parameter(nonneg=True, value=1.0)
        self.t = cp.Variable()
        cons = []
        for x in [*self.P, *s, *r]:
            dim = x.shape[0]
            cons += [x >> self.t * np.eye(dim), x << np.eye(dim)]
        for b in _blocks(
            method, a_list, ad_list, self.P, self.S, self.R, self.h, self.h2, rate, cp.bmat
        ):
            cons.append(b << -self.t * np.eye(b.shape[0]))
        self.problem = cp.Problem(cp.Maximize(self.t), cons)
        self.n_solves = 0
        self.iterations = 0
        self.setup_time_s = 0.0
        self.raw_status = ""

    def solve(self, h: float) -> tuple[float, dict[str, float], dict[str, F]]:
        self.h.value, self.h2.value = h, h * h
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                # "may be inaccurate" is a status here; the float64 check below decides
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=self.solver)
        except cp.error.SolverError as exc:
            self.raw_status = f"solver error: {exc}"
            return -math.inf, {}, {}
        finally:
            self.n_solves += 1
        st = self.problem.solver_stats
        if st is not None:
            self.iterations += int(st.num_iters or 0)
            if self.n_solves == 1:
                self.setup_time_s = time.perf_counter() - t0 - float(st.solve_time or 0.0)
        self.raw_status = str(self.problem.status)
        if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.t.value is None:
            return -math.inf, {}, {}
        P = [np.asarray(x.value) for x in self.P]
        S = [np.asarray(x.value) for x in self.S]
        R = [np.asarray(x.value) for x in self.R]
        P, S, R = ([0.5 * (x + x.T) for x in v] for v in (P, S, R))
        blocks = _blocks(
            self.method, self.a_list, self.ad_list, P, S, R, h, h * h, self.rate, np.block
        )
        margins = {
            "lmi": float(min(-np.linalg.eigvalsh(b).max() for b in blocks)),
            "P": float(min(np.linalg.eigvalsh(x).min() for x in P)),
            "S": float(min(np.linalg.eigvalsh(x).min() for x in S)),
            "R": float(min(np.linalg.eigvalsh(x).min() for x in R)),
        }
        mats = {
            **{f"P{i}": x for i, x in enumerate(P)},
            **{f"S{i}": x for i, x in enumerate(S)},
            **{f"R{i}": x for i, x in enumerate(R)},
        }
        return float(self.t.value), margins, mats


def _ok(t: float, margins: dict[str, float], min_margin: float = _FEASIBLE_T) -> bool:
    return t > min_margin and bool(margins) and min(margins.values()) > 0.0


def _check_arguments(method: str, variation: str, n_vertices: int) -> None:
    if method not in METHODS:
        raise SpecError("method", method, f"one of {', '.join(METHODS)}")
    if variation not in VARIATIONS:
        raise SpecError("variation", variation, f"one of {', '.join(VARIATIONS)}")
    if variation == "rate" and n_vertices != 2:
        raise SpecError("variation", variation, "'rate' needs exactly two vertices")


def _scaled(a_list: Sequence[F], ad_list: Sequence[F]) -> tuple[list[F], list[F], F, float]:
    """The vertices in balanced coordinates (z = diag(1/d) x, τ = t / c), with d and c."""
    d, c = _scaling(a_list, ad_list)
    dm, di = np.diag(d), np.diag(1.0 / d)
    return [c * (di @ a @ dm) for a in a_list], [c * (di @ a @ dm) for a in ad_list], d, c


@dataclass(slots=True)
class _Point:
    """One solve: the delay tried (scaled time), its a-posteriori margins and matrices."""

    h: float
    margins: dict[str, float]
    matrices: dict[str, F]


def _bound(prob: _Problem, h_max: float, status: LmiStatus, h_exact: float,
           point: _Point | None = None, raw_status: str | None = None) -> DelayBound:
    """A :class:`DelayBound` in the caller's time unit, with the problem's solve counters."""
    return DelayBound(
        h_max,
        status,
        h_exact,
        dict(point.margins) if point else {},
        dict(point.matrices) if point else {},
        prob.n_solves,
        prob.iterations,
        prob.setup_time_s,
        prob.raw_status if raw_status is None else raw_status,
    )


def delay_lmi_hmax(
    a_list: Sequence[F],
    ad_list: Sequence[F],
    *,
    method: str = "wirtinger",
    variation: str = "frozen",
    rate: float = 0.0,
    rel_tol: float = 1e-4,
    solver: str = "CLARABEL",
    min_margin: float = _FEASIBLE_T,
) -> DelayBound:
    """Largest delay certified by the Wirtinger or Jensen LKF over a vertex set.

    Parameters
    ----------
    a_list, ad_list : sequence of ndarray, shape (n, n) each
        Vertex matrices of ẋ = A x + A_d x(t − h) (1/time); one vertex = a frozen system.
    method : {"wirtinger", "jensen"}
    variation : {"frozen", "rate"}
        Constant unknown λ (all matrices vertex dependent) or time-varying λ with |λ̇₁| ≤ rate
        (two vertices only; S, R common).
    rate : float
        Bound on |λ̇₁| (1/time) for ``variation="rate"``.
    rel_tol : float
        Bisection stops when the bracket is below rel_tol × the exact margin.
    min_margin : float
        Smallest optimised strictness margin t accepted (relative to P, S, R ≼ I).

    Returns
    -------
    DelayBound
        h_max in the time unit of the inputs, checked a posteriori.

    Notes
    -----
    The search runs in balanced coordinates. It is bracketed by the exact delay margin of
    the vertices, h_exact, which no valid certificate can reach: a delay of h_exact/1000
    must certify (else nothing is certified), and a certificate *at* h_exact is reported as
    ``inaccurate`` rather than trusted. Between the two, :func:`bisect` narrows to
    ``rel_tol`` × h_exact, keeping the certificate of the largest delay that passed.
    """
    _check_arguments(method, variation, len(a_list))
    sa, sad, d, c = _scaled(a_list, ad_list)
    h_exact = min(matrix_delay_margin(a, ad)[0] for a, ad in zip(sa, sad, strict=True))
    if h_exact == 0.0:
        return DelayBound(0.0, LmiStatus.NOT_CERTIFIED, 0.0, raw_status="unstable at h = 0")
    prob = _Problem(
        method, sa, sad, variation == "rate", rate * c if variation == "rate" else 0.0, solver
    )

    def solve(h: float) -> tuple[bool, _Point]:
        t, margins, mats = prob.solve(h)
        return _ok(t, margins, min_margin), _Point(h, margins, mats)

    hi = h_exact if math.isfinite(h_exact) else 100.0
    lo = hi * 1e-3
    passed, best = solve(lo)
    if not passed:
        status = (LmiStatus.SOLVER_ERROR if prob.raw_status.startswith("solver")
                  else LmiStatus.NOT_CERTIFIED)
        return _bound(prob, 0.0, status, h_exact * c, best)
    passed, at_hi = solve(hi)
    if passed:
        if math.isfinite(h_exact):  # a valid LKF cannot reach the exact margin
            return _bound(prob, hi * c, LmiStatus.INACCURATE, h_exact * c, at_hi,
                          raw_status="certified at the exact margin: numerically unreliable")
        best, lo = at_hi, hi

    def ok(h: float) -> bool:
        nonlocal best
        passed, point = solve(h)
        if passed:
            best = point
        return passed

    bisect(ok, lo, hi, stop=lambda lo, hi: hi - lo <= rel_tol * min(hi, h_exact))
    # matrices are for the scaled system z = diag(1/d) x, τ = t / c
    best.matrices = {**best.matrices, "state_scaling": d, "time_unit": np.array([c])}
    return _bound(prob, float(best.h * c), LmiStatus.CERTIFIED, h_exact * c, best)


def _frozen_hmax(loop: AzimuthLoop, p: float, kw: dict[str, Any]) -> float:
    a, ad = delay_matrices(loop, p)
    return delay_lmi_hmax([a], [ad], **kw).h_max


def _delay_notion(
    notion: str,
    method: str,
    loop: AzimuthLoop,
    beta_max: float | None,
    tol: float,
    variation: str = "frozen",
    solver: str = "CLARABEL",
    n_frozen: int = 0,
    **opts: object,
) -> LmiResult:
    if opts:
        raise SpecError(
            "options", sorted(opts), f"{notion} takes beta_max, tol, variation, solver, n_frozen"
        )
    t0 = time.perf_counter()
    beta_bar, source = delay_beta_bar(loop, beta_max, tol)
    # the true extremes of f over [0, β̄] and max|df/dβ|·a (analytic derivative), shared with
    # the rate notions so both speak about the same polytope
    p_min, p_bar, pdot_max = loop.parameter_range(beta_bar)
    verts = [delay_matrices(loop, p_min), delay_matrices(loop, p_bar)]
    rate = pdot_max / (p_bar - p_min) if variation == "rate" and p_bar > p_min else 0.0
    kw = {"method": method, "rel_tol": tol, "solver": solver}
    frozen = [delay_lmi_hmax([a], [ad], **kw) for a, ad in verts]
    if p_bar > p_min:
        poly = delay_lmi_hmax(
            [v[0] for v in verts], [v[1] for v in verts], variation=variation, rate=rate, **kw
        )
    else:
        poly = frozen[0]
    curve: dict[str, np.ndarray] = {}
    if n_frozen > 0:  # the frozen-p certificate along β, beside the exact margin curve
        betas = np.linspace(0.0, beta_bar, int(n_frozen))
        ps = np.array([loop.p_of_beta(b) for b in betas])
        curve = {
            "frozen_beta_rad": betas,
            "frozen_h_max_curve_min": np.array([_frozen_hmax(loop, p, kw) for p in ps]),
            "frozen_h_exact_curve_min": frozen_delay_margin(loop, ps)[0],
        }
    h_exact = float(frozen_delay_margin(loop, [p_bar])[0][0])
    parts = [*frozen, poly]
    status = poly.status
    if status is LmiStatus.CERTIFIED and not poly.h_max > 0.0:
        status = LmiStatus.NOT_CERTIFIED
    stats = SolverStats(
        solver=solver,
        n_solves=sum(b.n_solves for b in parts),
        solve_time_s=time.perf_counter() - t0,
        setup_time_s=sum(b.setup_time_s for b in parts),
        iterations=sum(b.iterations for b in parts),
        raw_status=poly.raw_status,
    )
    h_poly = float(poly.h_max) if status is LmiStatus.CERTIFIED else math.nan
    return LmiResult(
        notion=notion,
        loop=loop,
        status=status,
        beta_max_rad=beta_bar,
        p_bar=p_bar,
        margins=dict(poly.margins),
        stats=stats,
        matrices={
            **poly.matrices,
            **curve,
            "p_vertices": np.array([p_min, p_bar]),
            "frozen_h_max_min": np.array([b.h_max for b in frozen]),
            "frozen_h_exact_min": np.array([b.h_exact for b in frozen]),
        },
        extra={
            "delay_max_min": h_poly,
            "delay_exact_min": h_exact,
            "ratio_to_exact": float(h_poly / h_exact),
            "h_max_p1_min": float(frozen[0].h_max),
            "h_max_pbar_min": float(frozen[1].h_max),
            "variation": variation,
            "beta_rate_rad_per_min": loop.build_rate if variation == "rate" else 0.0,
            "beta_max_source": source,
        },
        message=(
            f"{method} LKF certifies every delay ≤ {h_poly:.4g} min for β ∈ [0, {beta_bar:.4f}] rad"
            f" ({variation} p; exact frozen margin {h_exact:.4g} min)"
            if status is LmiStatus.CERTIFIED
            else f"{method} LKF: {status} ({poly.raw_status})"
        ),
    )


def delay_wirtinger(
    loop: AzimuthLoop, *, beta_max: float | None = None, tol: float = 1e-4, **opts: Any
) -> LmiResult:
    """Notion ``delay-wirtinger``: Wirtinger-based LKF over p ∈ [1, f(β̄)].

    ``extra["delay_max_min"]`` is the largest delay (min) certified for every p in the range
    (vertex-dependent matrices); ``h_max_p1_min``/``h_max_pbar_min`` are the frozen-vertex
    bounds and ``ratio_to_exact`` compares with the exact frozen margin at p̄. Options:
    ``variation`` ("frozen" or "rate"), ``solver``.
    """
    return _delay_notion("delay-wirtinger", "wirtinger", loop, beta_max, tol, **opts)


def delay_jensen(
    loop: AzimuthLoop, *, beta_max: float | None = None, tol: float = 1e-4, **opts: Any
) -> LmiResult:
    """Notion ``delay-jensen``: the Jensen-based LKF, for comparison with ``delay-wirtinger``."""
    return _delay_notion("delay-jensen", "jensen", loop, beta_max, tol, **opts)
