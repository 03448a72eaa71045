"""The README's "Reproducing the paper" results outside the LMI section, from independent sources.

- E1's errors from the closed-form trajectories of the three models (not the simulated ones)
  and a norm computed here;
- the two gain readings' ω_n and ζ from python-control (a test-only oracle) on the loop at
  the tuning point, and the printed reading's step response from it;
- the transient and invariance numbers from the independent ``solve_ivp`` method-of-steps
  reference (``sim.reference.lfm``, which shares only the control law with the fast LFM),
  with settling time, IAE and spread computed here from its trajectories;
- the loop gain at θ_inc = 30° from the secant series written out by hand;
- the samples per cell the README and docs/statistics.md quote, from the zero-failure bound
  (1 − ε)^N ≤ δ_cell with δ spread over every map by hand.

docs/reproduction.md lists where every claim is pinned.
"""

from __future__ import annotations

import math
from pathlib import Path

import control
import numpy as np
import pytest

from bpicert.shared import paper
from bpicert.shared.mc.spec import load_spec
from bpicert.shared.model.series import lpv_parameter
from bpicert.shared.sim.contract import Batch, SimOptions
from bpicert.shared.sim.reference.lfm import reference_lfm

JOBS = Path(__file__).resolve().parent.parent / "jobs"

# -- E1 --------------------------------------------------------------------------------------

#: README, "E1 (model accuracy) reproduces": √∫(θ_NL − θ)² dt in rad·√min per model
E1_README = {"linear": 0.68, 2: 0.28, 3: 0.11, 4: 0.044, 6: 7.3e-3, 8: 1.2e-3, 10: 2.1e-4,
             18: 2.4e-7}


def _sec_coefficients(n: int) -> list[float]:
    """s_k = |E_2k|/(2k)! from the Euler numbers' recurrence, written out here."""
    e = [1]
    for m in range(1, n):
        e.append(-sum(math.comb(2 * m, 2 * k) * e[k] for k in range(m)))
    return [abs(e[k]) / math.factorial(2 * k) for k in range(n)]


def test_e1_errors_from_the_closed_forms() -> None:
    # constant U_inc = U_azi = 0.5: θ_inc = θ₀ + a U_inc t exactly; the nonlinear azimuth is
    # (U_azi/U_inc)(ln tan(θ/2) − ln tan(θ₀/2)), the bilinear one with N terms
    # (U_azi/U_inc) Σ_k s_k (β₀^{2k+1} − β^{2k+1})/(2k+1), the linear one a U_azi t
    a, u, inc0 = paper.E1_ROP * paper.E1_KDLS, paper.E1_U, paper.E1_INC0
    t = np.linspace(0.0, paper.E1_HORIZON, 100_001)
    inc = inc0 + a * u * t
    b0, b = math.pi / 2 - inc0, math.pi / 2 - inc
    nonlinear = np.log(np.tan(inc / 2)) - math.log(math.tan(inc0 / 2))

    def norm(x: np.ndarray) -> float:
        return math.sqrt(np.trapezoid((nonlinear - x) ** 2, t))

    errors = {"linear": norm(a * u * t)}
    for n in (2, 3, 4, 6, 8, 10, 18):
        s = _sec_coefficients(n)
        errors[n] = norm(sum(c * (b0 ** (2 * k + 1) - b ** (2 * k + 1)) / (2 * k + 1)
                             for k, c in enumerate(s)))
    for key, readme in E1_README.items():
        assert float(f"{errors[key]:.2g}") == readme, (key, errors[key])
    by_n = [errors[n] for n in (2, 3, 4, 6, 8, 10, 18)]
    assert all(x > y for x, y in zip(by_n, by_n[1:], strict=False))  # monotone in N
    assert max(by_n) < errors["linear"]  # every N ≥ 2 beats the linear model


# -- the two gain readings -------------------------------------------------------------------


def _azimuth_loop_at_tuning_point(scale: float) -> control.TransferFunction:
    """Closed azimuth loop at θ_inc = π/2 (PI = BPI there), gains × ``scale``:
    a(k_pa s + k_ia)/(s² + a k_pa s + a k_ia)."""
    a = paper.TABLE2_BUILD_RATE
    kpa, kia = paper.GAINS["kpa"] * scale, paper.GAINS["kia"] * scale
    return control.feedback(control.tf([a * kpa, a * kia], [1.0, 0.0, 0.0]), 1)


def test_printed_gains_are_too_slow_for_the_papers_time_scale() -> None:
    wn, zeta, _ = control.damp(_azimuth_loop_at_tuning_point(1.0), doprint=False)
    assert float(f"{wn[0]:.2g}") == 6.8e-3 and float(f"{zeta[0]:.2g}") == 0.044  # README
    t, y = control.step_response(_azimuth_loop_at_tuning_point(1.0), np.linspace(0, 400, 4001))
    assert y[t <= 62.0].max() < 0.2  # "almost nothing moves in the paper's 62 min"
    assert np.abs(y[t >= 300.0] - 1.0).max() > 0.1  # nor settles in 400 min
    # read as acting on errors in degrees, ω_n and ζ both grow by √(180/π)
    wn_deg, zeta_deg, _ = control.damp(_azimuth_loop_at_tuning_point(180 / math.pi),
                                       doprint=False)
    assert wn_deg[0] == pytest.approx(wn[0] * math.sqrt(180 / math.pi), rel=1e-9)
    assert zeta_deg[0] == pytest.approx(zeta[0] * math.sqrt(180 / math.pi), rel=1e-9)


def test_loop_gain_at_30_degrees() -> None:
    # README: at θ_inc = 30° the PI's loop gain is 1/sin 30° = 2× the tuning point's, the
    # BPI compensates it back to ≈ 1.1× (β = 60°, K_b = 1/(1 + β²/2 + 5β⁴/24))
    beta = math.pi / 3
    by_hand = 1.0 / (math.cos(beta) * (1 + beta**2 / 2 + 5 * beta**4 / 24))
    assert round(by_hand, 1) == 1.1
    assert float(lpv_parameter(beta, "bpi", 3)) == pytest.approx(by_hand, rel=1e-14)
    assert float(lpv_parameter(beta, "pi")) == pytest.approx(2.0, rel=1e-14)


# -- transients on the paper's LFM scenario (independent reference integrator) ---------------


def _settle_min(t: np.ndarray, err: np.ndarray, band: float) -> float:
    """First output time after which |e| stays within the band (inf if outside at the end)."""
    outside = np.flatnonzero(np.abs(err) > band)
    if outside.size == 0:
        return 0.0
    return math.inf if outside[-1] == t.size - 1 else float(t[outside[-1] + 1])


def _paper_scenario(controller: str, disturbed: bool) -> dict[str, float]:
    overrides = dict(paper.GAINS_DEG)
    if not disturbed:
        overrides.update(delay=0.0, drop=0.0, turn=0.0)
    res = reference_lfm(Batch.from_scalars(1, **overrides),
                        SimOptions(controller=controller, saturate=False))
    e_inc, e_azi = res.ref_inc[0] - res.inc[0], res.ref_azi[0] - res.azi[0]
    band = 0.1 * paper.STEP_INC  # both steps are 0.015 rad
    return {
        "settle": max(_settle_min(res.t, e_inc, band), _settle_min(res.t, e_azi, band)),
        "iae": float(np.trapezoid(np.abs(e_inc), res.t) + np.trapezoid(np.abs(e_azi), res.t)),
        "final": float(max(abs(e_inc[-1]), abs(e_azi[-1]))),
    }


def test_transients_with_the_degree_reading() -> None:
    """README: on Table 3's scenario the degree-reading BPI settles (10 % band) in 167 min,
    123 without delay and disturbances; the PI converges too (final error 3e-5 rad) and
    settles sooner, 124 min, IAE 1.05 vs 1.39 rad·min; both lose ≈ 40 % to the delay and
    disturbances."""
    bpi, pi = _paper_scenario("bpi", True), _paper_scenario("pi", True)
    bpi_clean, pi_clean = _paper_scenario("bpi", False), _paper_scenario("pi", False)
    assert bpi["settle"] == 167.0 and bpi_clean["settle"] == 123.0
    assert pi["settle"] == 124.0 < bpi["settle"]
    assert round(pi["iae"], 2) == 1.05 and round(bpi["iae"], 2) == 1.39
    assert float(f"{pi['final']:.1g}") == 3e-5
    for dist, clean in ((bpi, bpi_clean), (pi, pi_clean)):
        assert 1.3 < dist["iae"] / clean["iae"] < 1.5


def _spread(controller: str, gains: dict[str, float], delay: float) -> float:
    """max_t (max − min over θ_inc0) of the azimuth response normalised by its step."""
    batch = Batch.from_scalars(len(paper.INVARIANCE_INC0), inc0=np.array(paper.INVARIANCE_INC0),
                               delay=delay, **gains)
    res = reference_lfm(batch, SimOptions(controller=controller, saturate=False))
    y = (res.azi - res.azi[:, :1]) / (res.ref_azi - res.azi[:, 0])[:, None]
    return float(np.max(y.max(axis=0) - y.min(axis=0)))


@pytest.mark.slow
def test_bpi_azimuth_is_more_invariant_across_inclination() -> None:
    """README: over θ_inc0 ∈ {π/18, π/9, π/6, π/3, π/2} the BPI's azimuth responses spread
    0.33–0.69 of the step against 0.66–1.53 for the PI, for both gain readings, with and
    without the delay (reference integrator, 8 batches of 5)."""
    bpi, pi = [], []
    for gains in (paper.GAINS, paper.GAINS_DEG):
        for delay in (0.0, paper.DELAY):
            b, p = _spread("bpi", dict(gains), delay), _spread("pi", dict(gains), delay)
            assert b < p
            bpi.append(b)
            pi.append(p)
    assert (round(min(bpi), 2), round(max(bpi), 2)) == (0.33, 0.69)
    assert (round(min(pi), 2), round(max(pi), 2)) == (0.66, 1.53)


# -- sample counts (the zero-failure bound, by hand) --------------------------------------


def _n_by_hand(epsilon: float, delta_cell: float) -> int:
    """The smallest N with (1 − ε)^N ≤ δ_cell, counted up one sample at a time."""
    n, miss = 0, 1.0
    while miss > delta_cell:
        n, miss = n + 1, miss * (1.0 - epsilon)
    return n


def test_samples_per_cell_from_the_zero_failure_bound() -> None:
    """README / docs/statistics.md §3–§4: one map and one cell need 90 samples at ε = 0.05,
    δ = 1e-2 and 1375 at ε = 0.01, δ = 1e-6; with δ spread over every map and level, the
    refined quickstart (2 maps × 8 cells, 2 levels along one axis) takes 166 / 179 / 193 per
    cell at levels 0 / 1 / 2 and nightly (4 maps) 179 / 193 / 206; each refinement level adds
    d·ln 2/ln(1/(1 − ε)) ≈ 27 samples for d = 2 at ε = 0.05 (docs/jobs.md §9)."""
    assert _n_by_hand(0.05, 1e-2) == 90 and _n_by_hand(0.01, 1e-6) == 1375
    quickstart, nightly = load_spec(JOBS / "quickstart.toml"), load_spec(JOBS / "nightly.toml")
    assert (quickstart.n_maps, quickstart.n_cells, nightly.n_maps, nightly.n_cells) == (2, 8, 4, 8)
    for job, maps, want in ((quickstart, 2, (166, 179, 193)), (nightly, 4, (179, 193, 206))):
        assert (job.refine.levels, len(job.refine.axes)) == (2, 1)
        by_hand = [_n_by_hand(0.05, 1e-2 / (maps * 3 * 8 * 2**level)) for level in range(3)]
        assert by_hand == [job.n_required_at(level) for level in range(3)] == list(want)
    assert round(2 * math.log(2) / -math.log(1 - 0.05)) == 27
    # the refined job: level l at δ / (maps · (levels + 1) · cells · 2^(2l)), by hand
    edge = load_spec(JOBS / "paper-edge.toml")
    assert (edge.n_maps, edge.refine.levels, edge.n_cells, len(edge.refine.axes)) == (2, 4, 6, 2)
    for level in range(5):
        by_hand = _n_by_hand(0.05, 1e-2 / (2 * 5 * 6 * 4**level))
        assert edge.n_required_at(level) == by_hand
