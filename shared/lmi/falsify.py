"""``falsify-rate``: an upper bound on the rate-limited robust margin, by counterexample.

The LMI notions give lower bounds on the largest β̄ for which the LPV azimuth loop
ẋ = A(f(β(t))) x (paper eq. 28) is stable for every admissible parameter trajectory

    β(t) ∈ [0, β̄],   |β̇(t)| ≤ a = V_rop·K_dls   (the build rate, rad/min).

This module searches for an admissible *periodic* β(t) whose monodromy matrix Φ(T) has
spectral radius ρ > 1: then x(kT) = Φ(T)^k x₀ grows without bound, which proves the loop is not
stable for that β̄. The smallest such β̄ found is an upper bound on the true margin; with
``rate-polytope`` (a lower bound) it brackets it, and tells whether the paper's 1.5707 holds.

Trajectory family: the trapezoid waves of :mod:`.periodic` (dwell at β_lo, ramp at exactly
the maximal rate a to β_hi, dwell, ramp back), so |β̇| ≤ a holds. Because
det Φ(T) = exp(−a₂∫p dt) < 1, a complex pair always has modulus < 1: ρ > 1 means a real
eigenvalue, whose eigenvector grows by exactly ρ per period.

Search: on the precomputed ramp propagators of :class:`~.periodic.RampGrid` a candidate's Φ(T)
costs a few closed-form 2×2 exponentials. The objective is the growth rate μ = log ρ / T
(positive iff ρ > 1; unlike ρ it has no degenerate maximum ρ → 1 at zero period): a seeded
random search over the shape, refined by Nelder–Mead. Verification (a posteriori, not
trusting the grid): Φ(T) is recomputed by ``solve_ivp`` DOP853 (rtol 1e-12) and Radau
(rtol 1e-10) segment by segment; a trajectory is reported only when both give
ρ > 1 + ``rho_margin`` and the margin exceeds 10× their disagreement.

β̄ search: the interval starts at [quadratic bound, top] (top = 1.5707 rad by default, the
paper's claim; a CQLF below the quadratic bound proves no destabilising trajectory exists
there, so the search never looks below it). Each step searches at one β̄, warm-started from
the best destabilising shape so far (continuation): a verified find moves the top down to its
own β_hi, a failed search moves the bottom up. Steps are placed by a safeguarded Illinois
secant on μ(β̄), just either side of its predicted zero, until the bracket is below ``tol``.
The result is an upper bound on the true margin for this trajectory family; a failed search
proves nothing.

Status (docs/lmi.md §3; falsification never certifies): ``not-certified`` with
``extra["falsified"] = True`` when a destabilising admissible trajectory was found and verified;
``inaccurate`` with ``falsified = False`` when none was found (absence of a counterexample
proves nothing). ``beta_max_rad`` stays NaN; ``extra["beta_unstable_rad"]`` is the smallest
destabilising β̄ (NaN if none).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from bpicert.shared.errors import SpecError
from bpicert.shared.lmi.bisect import bisect
from bpicert.shared.lmi.delay_margin import check_beta_max, quadratic_bound
from bpicert.shared.lmi.periodic import RampGrid, Trajectory, flow, monodromy, spectral_radius
from bpicert.shared.lmi.result import AzimuthLoop, LmiResult, LmiStatus, SolverStats

__all__ = ["PAPER_BETA_MAX", "search_destabilising", "falsify_rate"]

F = NDArray[np.float64]
PAPER_BETA_MAX = 1.5707  # the paper's rate-polytope claim (docs/lmi.md)
RESIM_PERIODS = 20


def _unpack(x: F, grid: RampGrid, beta_bar: float) -> tuple[F, F, F, F]:
    """Unconstrained variables (…, 4) → (β_lo, β_hi, τ_lo, τ_hi), admissible by construction."""
    u = 0.5 * (1.0 + np.tanh(x))
    beta_hi = beta_bar * u[..., 1]
    beta_lo = beta_hi * u[..., 0]
    w_lo = np.sqrt(grid.p(beta_lo))
    w_hi = np.sqrt(grid.p(beta_hi))
    return beta_lo, beta_hi, 2.0 * math.pi * u[..., 2] / w_lo, 2.0 * math.pi * u[..., 3] / w_hi


def _pack(traj: Trajectory, grid: RampGrid, beta_bar: float) -> F:
    """Inverse of :func:`_unpack` for a trajectory clipped to [0, β̄]."""
    b_hi = min(traj.beta_hi, beta_bar)
    b_lo = min(traj.beta_lo, b_hi)
    r = grid.sqrt_a1
    w_lo = math.sqrt(float(grid.p(np.array(b_lo))))
    w_hi = math.sqrt(float(grid.p(np.array(b_hi))))
    u = np.array(
        [
            b_lo / b_hi if b_hi > 0 else 0.5,
            b_hi / beta_bar,
            traj.dwell_lo * r * w_lo / (2.0 * math.pi),
            traj.dwell_hi * r * w_hi / (2.0 * math.pi),
        ]
    )
    u = np.clip(u, 1e-7, 1.0 - 1e-7)
    return np.arctanh(2.0 * u - 1.0)


def search_destabilising(
    loop: AzimuthLoop,
    beta_bar: float,
    *,
    rng: np.random.Generator,
    n_random: int = 4000,
    n_refine: int = 6,
    grid: RampGrid | None = None,
    warm: Trajectory | None = None,
) -> tuple[Trajectory, float]:
    """The shape in the trapezoid family with the fastest growth log ρ(Φ(T))/T found, β ≤ β̄.

    ``warm``: a trajectory found for a larger β̄, clipped to this β̄ and added as a start, so
    a bisection on β̄ follows the destabilising shape continuously. Returns the trajectory
    (min, rad) and its grid spectral radius (not yet verified).
    """
    traj, rho, _, _ = _search(loop, beta_bar, rng, n_random, n_refine, grid, warm)
    return traj, rho


def _search(
    loop: AzimuthLoop,
    beta_bar: float,
    rng: np.random.Generator,
    n_random: int,
    n_refine: int,
    grid: RampGrid | None,
    warm: Trajectory | None,
) -> tuple[Trajectory, float, float, float]:
    """As :func:`search_destabilising`; returns (trajectory, ρ, μ, μ of the refinement started
    from ``warm`` (NaN without one)) with μ = log ρ / T the growth rate per unit (scaled) time.

    The objective is μ, not ρ: ρ → 1 as the period shrinks to zero (Φ → I), so maximising ρ
    below the boundary drifts into that degenerate shape, while μ tends to the (negative)
    largest real part of A(p) there. μ > 0 iff ρ > 1, and μ crosses 0 smoothly at the
    boundary, which the secant on β̄ uses.
    """
    grid = grid or RampGrid(loop, beta_bar)
    x = rng.normal(0.0, 1.2, size=(n_random, 4))
    x[: n_random // 2, 1] = 8.0  # half the candidates reach β̄ itself
    if warm is not None:
        x[0] = _pack(warm, grid, beta_bar)

    def rate(v: F) -> tuple[F, F]:
        b_lo, b_hi, t_lo, t_hi = _unpack(v, grid, beta_bar)
        rho = spectral_radius(grid.monodromy(b_lo, b_hi, t_lo, t_hi))
        period = t_lo + t_hi + 2.0 * (b_hi - b_lo) / grid.rate
        return np.log(np.maximum(rho, 1e-300)) / np.maximum(period, 1e-6), rho

    mu, _ = rate(x)
    best_x, best_mu = x[int(np.argmax(mu))], float(mu.max())
    warm_mu = math.nan

    def cost(v: F) -> float:
        return -float(rate(v[None, :])[0][0])

    starts = [int(k) for k in np.argsort(mu)[::-1][:n_refine]]
    if warm is not None:
        starts = [0] + [k for k in starts if k != 0]
    for k in starts:
        res = minimize(
            cost,
            x[k],
            method="Nelder-Mead",
            options={"xatol": 1e-7, "fatol": 1e-12, "maxiter": 600},
        )
        if warm is not None and k == 0:
            warm_mu = -float(res.fun)
        if -res.fun > best_mu:
            best_x, best_mu = res.x, -float(res.fun)
    best_rho = float(rate(best_x[None, :])[1][0])
    b_lo, b_hi, t_lo, t_hi = (float(v) for v in _unpack(best_x, grid, beta_bar))
    r = grid.sqrt_a1
    traj = Trajectory(b_lo, b_hi, t_lo / r, t_hi / r, loop.build_rate)
    return traj, best_rho, best_mu, warm_mu


@dataclass(frozen=True, slots=True)
class _Verified:
    traj: Trajectory
    rho_grid: float
    rho: float
    rho_check: float
    phi: F

    @property
    def error(self) -> float:
        return abs(self.rho - self.rho_check)


def _verify(loop: AzimuthLoop, traj: Trajectory, rho_grid: float) -> _Verified:
    phi = monodromy(loop, traj, method="DOP853", rtol=1e-12)
    phi_r = monodromy(loop, traj, method="Radau", rtol=1e-10)
    return _Verified(traj, rho_grid, float(spectral_radius(phi)), float(spectral_radius(phi_r)),
                     phi)


def _destabilising(v: _Verified, rho_margin: float) -> bool:
    return v.rho > 1.0 + rho_margin and v.rho - 1.0 > 10.0 * v.error


@dataclass(slots=True)
class _Searcher:
    """One verified shape search per call, at one β̄, each seeded ``SeedSequence([seed, n])``
    with n the number of searches so far (so a run is deterministic)."""

    loop: AzimuthLoop
    seed: int
    n_random: int
    n_refine: int
    rho_margin: float
    n_searches: int = 0

    def __call__(self, beta_bar: float, warm: Trajectory | None) -> tuple[_Verified | None, float]:
        """(the verified destabilising trajectory or None, the growth rate μ of the best shape)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.n_searches]))
        self.n_searches += 1
        # once a destabilising shape is known, continuation from it does most of the work
        n_rand = self.n_random if warm is None else max(self.n_random // 4, 1)
        n_ref = self.n_refine if warm is None else max(self.n_refine // 2, 1)
        traj, rho_grid, mu, _ = _search(self.loop, beta_bar, rng, n_rand, n_ref, None, warm)
        admissible = (
            0.0 <= traj.beta_lo <= traj.beta_hi <= beta_bar
            and min(traj.dwell_lo, traj.dwell_hi) >= 0.0
            and traj.rate <= self.loop.build_rate
        )
        if rho_grid <= 1.0 + self.rho_margin or not admissible:
            return None, mu
        v = _verify(self.loop, traj, rho_grid)
        return (v if _destabilising(v, self.rho_margin) else None), mu


@dataclass(slots=True)
class _Secant:
    """Where to search next on β̄: a safeguarded Illinois secant on the growth rate μ(β̄).

    ``g_lo`` is μ at the bracket's lower end (nothing found there, μ < 0 expected), ``g_hi``
    at its upper end (a verified find, μ > 0). Until both are known the split is the
    midpoint; then the predicted zero of μ, nudged ±0.45·tol towards the side that moved
    last and kept 5 % inside the bracket. When the same end moves twice in a row, the other
    end's stale μ is halved (Illinois), which keeps regula falsi from creeping in from one
    side.
    """

    tol: float
    g_lo: float = math.nan
    g_hi: float = math.nan
    side: float = 1.0  # +1: lo moved last, −1: hi moved last

    def split(self, lo: float, hi: float) -> float:
        w = hi - lo
        if math.isfinite(self.g_lo) and math.isfinite(self.g_hi) and self.g_hi > 0.0 > self.g_lo:
            x = lo - self.g_lo * w / (self.g_hi - self.g_lo) + self.side * 0.45 * self.tol
            return min(max(x, lo + 0.05 * w), hi - 0.05 * w)
        return lo + 0.5 * w

    def lo_moved(self, mu: float) -> None:
        if self.side > 0:
            self.g_hi *= 0.5
        self.side, self.g_lo = 1.0, mu

    def hi_moved(self, mu: float) -> None:
        if self.side < 0:
            self.g_lo *= 0.5
        self.side, self.g_hi = -1.0, mu


def _narrow(search: _Searcher, stable: float, first: _Verified,
            tol: float) -> tuple[_Verified, float]:
    """The smallest destabilising β̄ in (stable, first's β_hi], to ``tol``.

    Each probe searches at one β̄, continued from the best find so far: a verified find
    moves the top down to its *own* β_hi (it may peak below the β̄ searched), a failed
    search moves the bottom up. Returns (the best find, the largest β̄ where the search
    found nothing).
    """
    secant = _Secant(tol)
    best = first

    def nothing_found(beta_bar: float) -> bool:
        nonlocal best
        v, mu = search(beta_bar, best.traj)
        if v is None:
            secant.lo_moved(mu)
            return True
        secant.hi_moved(mu)
        best = v
        return False

    lo, _ = bisect(nothing_found, stable, first.traj.beta_hi, split=secant.split,
                   stop=lambda lo, hi: hi - lo <= tol, hi_at=lambda _: best.traj.beta_hi)
    return best, lo


def _describe(loop: AzimuthLoop, tag: str, v: _Verified) -> tuple[dict[str, Any], dict[str, F]]:
    """A verified trajectory as result columns (``{tag}traj_*``, spectral radii, the
    re-simulated growth) and matrices (samples of β(t), the monodromy)."""
    extra: dict[str, Any] = {f"{tag}traj_{k}": float(val) for k, val in asdict(v.traj).items()}
    extra[f"{tag}traj_period_min"] = v.traj.period
    extra[f"{tag}spectral_radius"] = v.rho
    extra[f"{tag}spectral_radius_check"] = v.rho_check
    extra[f"{tag}spectral_radius_grid"] = v.rho_grid
    t, b = v.traj.samples()
    matrices = {f"{tag}trajectory_t_min": t, f"{tag}trajectory_beta_rad": b,
                f"{tag}monodromy": v.phi}
    # re-simulation with a third integrator from the growing eigenvector: x(kT) = ρᵏ x₀
    lam, vec = np.linalg.eig(v.phi)
    x0 = np.real(vec[:, int(np.argmax(np.abs(lam)))])
    xk = flow(loop, v.traj, x0, periods=RESIM_PERIODS, method="LSODA", rtol=1e-11)
    extra[f"{tag}resim_growth"] = float(np.linalg.norm(xk) / np.linalg.norm(x0))
    extra[f"{tag}resim_periods"] = RESIM_PERIODS
    return extra, matrices


def _message(best: _Verified | None, top: float, stable: float, source: str) -> str:
    if best is not None:
        return (f"destabilising admissible β(t) with max β = {best.traj.beta_hi:.4f} rad "
                f"(period {best.traj.period:.4g} min, ρ − 1 = {best.rho - 1.0:.3g})")
    if top <= stable:
        return (f"β̄ = {top:.4f} rad is within the quadratic bound {stable:.4f} rad ({source}): "
                "a common quadratic Lyapunov function rules out any destabilising β(t)")
    return f"no destabilising trajectory found for β̄ ≤ {top:.4f} rad (proves nothing)"


def falsify_rate(
    loop: AzimuthLoop,
    *,
    beta_max: float | None = None,
    tol: float = 1e-4,
    seed: int = 0,
    n_random: int = 4000,
    n_refine: int = 6,
    rho_margin: float = 1e-6,
    **opts: Any,
) -> LmiResult:
    """Notion ``falsify-rate``: the smallest β̄ with a verified destabilising admissible β(t).

    Parameters
    ----------
    loop : AzimuthLoop
    beta_max : float, optional
        Top of the β̄ search (rad); default 1.5707, the paper's rate-polytope claim.
    tol : float
        Bisection tolerance on β̄ (rad).
    seed : int
        Seeds the shape search (``SeedSequence([seed, step])``), so results are deterministic.
    n_random, n_refine : int
        Random candidates per β̄ and Nelder–Mead refinements of the best of them.
    rho_margin : float
        ρ must exceed 1 + rho_margin (and 10× the integrators' disagreement).

    Returns
    -------
    LmiResult
        See the module docstring for the status. ``extra``: ``beta_unstable_rad``,
        ``falsified``, ``beta_stable_rad`` (the CQLF bound below which none can exist),
        the trajectory (``traj_*``), ``spectral_radius`` (DOP853), ``spectral_radius_check``
        (Radau), the same at the top (``top_*``), ``paper_claim_refuted``; ``matrices``:
        ``trajectory_t_min``, ``trajectory_beta_rad``, ``monodromy``.
    """
    if opts:
        raise SpecError(
            "options",
            sorted(opts),
            "falsify-rate takes beta_max, tol, seed, n_random, n_refine, rho_margin",
        )
    t0 = time.perf_counter()
    top = check_beta_max(beta_max)
    top = PAPER_BETA_MAX if top is None else top
    stable, source = quadratic_bound(loop, tol=tol)
    search = _Searcher(loop, seed, n_random, n_refine, rho_margin)
    found_top = search(top, None)[0] if top > stable else None
    best, lo = (found_top, stable) if found_top is None else _narrow(search, stable, found_top, tol)
    extra: dict[str, Any] = {
        "falsified": best is not None,
        "beta_unstable_rad": best.traj.beta_hi if best else math.nan,
        "beta_stable_rad": stable,  # proven: a CQLF exists, no trajectory can destabilise
        "beta_stable_source": source,
        "beta_search_failed_rad": lo,  # the largest β̄ where the search found nothing
        "beta_search_top_rad": top,
        "paper_claim_refuted": bool(found_top is not None and top <= PAPER_BETA_MAX),
        "n_searches": search.n_searches,
    }
    matrices: dict[str, F] = {}
    for tag, v in (("", best), ("top_", found_top)):
        if v is not None:
            more, mats = _describe(loop, tag, v)
            extra.update(more)
            matrices.update(mats)
    return LmiResult(
        notion="falsify-rate",
        loop=loop,
        status=LmiStatus.NOT_CERTIFIED if best else LmiStatus.INACCURATE,
        p_bar=loop.p_of_beta(best.traj.beta_hi) if best else math.nan,
        margins={"spectral_radius_excess": best.rho - 1.0 - rho_margin} if best else {},
        stats=SolverStats(
            solver="monodromy", n_solves=search.n_searches, solve_time_s=time.perf_counter() - t0
        ),
        matrices=matrices,
        extra=extra,
        message=_message(best, top, stable, source),
    )
