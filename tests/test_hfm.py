"""The HFM simulator: contract, control law, analytic cases, paper scenario, LFM consistency."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bpicert.shared.errors import ModelError, SpecError
from bpicert.shared.model.series import sec_coefficients
from bpicert.shared.sim import controllers
from bpicert.shared.sim.contract import Actuator, Batch, SampleStatus, SimOptions, simulate
from bpicert.shared.sim.hfm import CYCLE_EXTRAS, simulate_hfm
from bpicert.shared.units import DEG_PER_100FT

DEG_GAINS = 180.0 / math.pi  # the "degree reading" of the paper's gains (docs/model.md §4)
PAPER_HFM = dict(inc0=math.pi / 2, azi0=math.pi / 2)  # docs/simulation.md §2; the rest is Table 3


def _paper_batch(scale: float = 1.0, n: int = 1) -> Batch:
    return Batch.from_scalars(
        n=n, **PAPER_HFM, kpi=0.15 * scale, kii=0.01 * scale, kpa=0.13 * scale, kia=0.01 * scale
    )


# -- contract -------------------------------------------------------------------------------------


def test_result_shapes_extras_and_registry() -> None:
    b = Batch.from_scalars(n=3, delay=[0.0, 0.33, 4.5])
    o = SimOptions(saturate=False, horizon=5.0, dt_out=0.5)
    r = simulate("hfm", b, o)
    n_t, n_c = o.t_out.size, 30
    assert np.array_equal(r.t, o.t_out)
    for name in ("inc", "azi", "u_inc", "u_azi", "duty", "toolface"):
        assert getattr(r, name).shape == (3, n_t)
    assert r.extras["toolface_actual"].shape == (3, n_t)
    assert r.extras["cycle_t"].shape == (n_c,)
    assert np.allclose(r.extras["cycle_t"], np.arange(n_c) * 10.0 / 60.0)
    for name in CYCLE_EXTRAS:
        assert r.extras[name].shape == (3, n_c)
    assert np.all(r.status == SampleStatus.OK)
    assert np.all(np.isfinite(r.inc)) and np.all(np.isfinite(r.azi))
    assert np.all((r.duty >= 0) & (r.duty <= 1))
    assert np.all(np.abs(r.extras["toolface_actual"]) <= math.pi)
    # outputs hold the cycle's values: duty at t = 1 min is cycle 6's
    assert np.allclose(r.duty[:, 2], r.extras["cycle_duty"][:, 6])
    assert np.allclose(r.toolface[:, 2], r.extras["cycle_toolface_ref"][:, 6])
    df = r.to_pandas(1)
    assert "toolface_actual" in df.columns and len(df) == n_t


def test_bad_input_is_a_spec_or_model_error() -> None:
    b = Batch.from_scalars()
    with pytest.raises(SpecError, match="step"):
        simulate_hfm(b, SimOptions(saturate=False, horizon=1.0), step=0.0)
    with pytest.raises(SpecError, match="delay"):
        simulate_hfm(Batch.from_scalars(delay=-1.0), SimOptions(saturate=False, horizon=1.0))
    with pytest.raises(SpecError, match="actuator.t_a"):
        simulate_hfm(b, SimOptions(saturate=False, horizon=1.0, actuator=Actuator(t_a=0.0)))
    with pytest.raises(ModelError):
        simulate_hfm(Batch.from_scalars(inc0=0.05), SimOptions(saturate=False, horizon=1.0))


def test_diverged_and_singular_are_statuses_with_nan_afterwards() -> None:
    # negative gains push the attitude away; a strong drop with no control sinks θ_inc
    b = Batch.from_scalars(
        n=3,
        kpi=[0.15 * DEG_GAINS, -5.0, 0.0],
        kpa=[0.13 * DEG_GAINS, -5.0, 0.0],
        kii=[0.01 * DEG_GAINS, 0.0, 0.0],
        kia=[0.01 * DEG_GAINS, 0.0, 0.0],
        inc0=[math.pi / 6, math.pi / 6, math.radians(6.0)],
        step_inc=[0.015, 0.015, 0.0],
        drop=[DEG_PER_100FT, DEG_PER_100FT, 60.0 * DEG_PER_100FT],
        delay=[1.0, 1.0, 1.0],
    )
    r = simulate_hfm(
        b, SimOptions(saturate=False, horizon=400.0, dt_out=5.0, init="zero", divergence_bound=0.2)
    )
    assert list(r.status) == [SampleStatus.OK, SampleStatus.DIVERGED, SampleStatus.SINGULAR]
    for s in (1, 2):
        k = int(np.argmax(np.isnan(r.inc[s])))
        assert 0 < k and np.all(np.isnan(r.inc[s, k:])) and np.all(np.isfinite(r.inc[s, :k]))
        assert np.all(np.isnan(r.extras["cycle_duty"][s, -1]))
    assert np.nanmax(np.abs(r.inc[1] - r.ref_inc[1])) <= 0.2 + 1e-3
    assert np.nanmin(r.inc[2]) > math.radians(5.0)


def test_shards_equal_the_unsharded_run() -> None:
    rng = np.random.default_rng(np.random.SeedSequence(7))
    b = Batch.from_scalars(n=4, delay=rng.uniform(0.0, 2.0, 4), inc0=rng.uniform(0.5, 2.5, 4))
    o = SimOptions(saturate=False, horizon=10.0)
    whole = simulate_hfm(b, o)
    parts = [simulate_hfm(b.take(idx), o) for idx in (np.array([0, 1]), np.array([2, 3]))]
    assert np.array_equal(whole.azi, np.concatenate([p.azi for p in parts]))
    assert np.array_equal(
        whole.extras["cycle_reach_fraction"],
        np.concatenate([p.extras["cycle_reach_fraction"] for p in parts]),
        equal_nan=True,
    )


# -- the compiled control law equals controllers.py -----------------------------------------------


@pytest.mark.parametrize("controller", ["bpi", "pi"])
@pytest.mark.parametrize("saturate", [False, True])
def test_kernel_control_law_equals_controllers(controller: str, saturate: bool) -> None:
    from bpicert.shared.sim.hfm_kernels import control_step

    rng = np.random.default_rng(np.random.SeedSequence([3, saturate, controller == "bpi"]))
    n = 200
    b = Batch.from_scalars(
        n=n,
        kpi=rng.uniform(0, 10, n),
        kii=rng.uniform(0, 1, n),
        kpa=rng.uniform(0, 10, n),
        kia=rng.uniform(0, 1, n),
    )
    o = SimOptions(controller=controller, saturate=saturate, compensator_terms=3)
    e_inc, e_azi = rng.normal(0, 0.1, n), rng.normal(0, 0.1, n)
    i_inc, i_azi = rng.normal(0, 2, n), rng.normal(0, 2, n)
    inc_m = rng.uniform(0.2, 2.9, n)
    u_inc, u_azi, sat = controllers.control_law(e_inc, e_azi, i_inc, i_azi, inc_m, b, o)
    r_inc, r_azi = controllers.integrator_rates(e_inc, e_azi, u_inc, u_azi, sat)
    tf, d = controllers.toolface_duty(u_inc, u_azi)
    coef = np.array([float(s) for s in sec_coefficients(3)])
    t_c = 1.0 / 6.0
    for k in range(n):
        got = control_step(
            e_inc[k], e_azi[k], i_inc[k], i_azi[k], inc_m[k], b.kpi[k], b.kii[k], b.kpa[k],
            b.kia[k], coef, controller == "bpi", saturate, t_c,
        )  # fmt: skip
        assert got[0] == pytest.approx(u_inc[k], rel=1e-12, abs=1e-15)
        assert got[1] == pytest.approx(u_azi[k], rel=1e-12, abs=1e-15)
        assert got[2] == pytest.approx(min(d[k], 1.0), rel=1e-12)
        assert got[3] == pytest.approx(tf[k], rel=1e-12, abs=1e-15)
        assert got[4] == pytest.approx(i_inc[k] + r_inc[k] * t_c, rel=1e-12, abs=1e-15)
        assert got[5] == pytest.approx(i_azi[k] + r_azi[k] * t_c, rel=1e-12, abs=1e-15)
        assert got[6] == bool(sat[k])
    assert (not saturate) or sat.any()


# -- analytic cases -------------------------------------------------------------------------------


def test_free_rotation_is_exact() -> None:
    """D = 0 throughout: ω = ω̂_tf from the start and φ = ω̂_tf t. Then θ_inc = θ₀ + (a/ω̂_tf)
    sin ω̂_tf t (a = V_rop K_dls) returns to θ₀ at every whole turn, while the azimuth rectifies
    the oscillation of 1/sin θ_inc against sin φ: its mean rate is −a² cos θ₀ / (2 ω̂_tf sin² θ₀),
    up to a relative O(a/ω̂_tf) ≈ 1e-5."""
    b = Batch.from_scalars(n=2, kpi=0, kii=0, kpa=0, kia=0, drop=0, turn=0, inc0=[0.7, 2.0])
    o = SimOptions(saturate=False, horizon=30.0, dt_out=0.25, init="zero")
    r = simulate_hfm(b, o)
    w = o.actuator.w_tf
    phi = np.angle(np.exp(1j * w * o.t_out))
    assert np.all(r.duty == 0)
    err = np.angle(np.exp(1j * (r.extras["toolface_actual"] - phi)))
    assert np.max(np.abs(err)) < 1e-9
    # every output time is a whole number of turns (ω̂_tf·0.25 min = 30π)
    assert np.max(np.abs(r.inc - b.inc0[:, None])) < 1e-9
    a = b.rop * b.kdls
    rate = -(a**2) * np.cos(b.inc0) / (2 * w * np.sin(b.inc0) ** 2)
    drift = r.azi - b.azi0[:, None]
    assert np.allclose(drift, rate[:, None] * o.t_out, rtol=3e-4, atol=1e-12)
    assert np.all(np.abs(drift[:, -1]) > 1e-7)  # the effect is real, not rounding


def test_full_duty_holds_the_toolface_and_builds_at_the_analytic_rate() -> None:
    """D = 1 and a frozen measurement (τ_d beyond the horizon): φ → φ_ref and then

    θ_inc(t) = θ₁ + a cos φ_ref (t − t₁),  θ_azi(t) − θ_azi(t₁) = (sin φ_ref / cos φ_ref)
    · ln[tan(θ_inc(t)/2) / tan(θ₁/2)]  (from dθ_azi/dθ_inc = tan φ_ref / sin θ_inc).
    """
    b = Batch.from_scalars(
        n=1, kpi=100.0, kii=0, kpa=60.0, kia=0, drop=0, turn=0, delay=100.0, inc0=1.2, azi0=0.3
    )
    o = SimOptions(saturate=False, horizon=40.0, dt_out=1.0, init="zero", controller="pi")
    r = simulate_hfm(b, o)
    phi_ref = math.atan2(60.0 * 0.015, 100.0 * 0.015)
    assert np.all(r.duty == 1.0)
    assert np.allclose(r.toolface, phi_ref)
    tail = r.extras["toolface_actual"][0, 2:]
    assert np.max(np.abs(tail - phi_ref)) < 1e-12
    a = b.rop[0] * b.kdls[0]
    t1, inc1, azi1 = r.t[2], r.inc[0, 2], r.azi[0, 2]
    inc_exact = inc1 + a * math.cos(phi_ref) * (r.t[2:] - t1)
    azi_exact = azi1 + math.tan(phi_ref) * np.log(np.tan(inc_exact / 2) / math.tan(inc1 / 2))
    assert np.max(np.abs(r.inc[0, 2:] - inc_exact)) < 1e-10
    assert np.max(np.abs(r.azi[0, 2:] - azi_exact)) < 1e-10
    # one reach per run: the first steer phase starts from φ = 0, then it is held
    reach = r.extras["cycle_reach_fraction"][0]
    assert 0 < reach[0] < 1 and np.all(reach[1:] == 0)
    assert np.allclose(r.extras["cycle_effective_duty"][0, 1:], 1.0, atol=1e-9)


def test_low_duty_cycles_deliver_less_than_commanded() -> None:
    """docs/simulation.md §2: with k_p = 1 s⁻¹ and a free-rotation phase, a short steer phase is
    mostly spent
    turning towards φ_ref (a first-order position loop with a 0.77 s time constant cannot reach
    within 5° of a reference up to π away in 0.2 s), so the curvature delivered along φ_ref is a
    small fraction of D; a long one reaches it early and delivers nearly D."""
    b = Batch.from_scalars(
        n=2, kpi=[0.02 / 0.015, 0.9 / 0.015], kii=0, kpa=0, kia=0, drop=0, turn=0, delay=100.0
    )
    r = simulate_hfm(b, SimOptions(saturate=False, horizon=60.0, init="zero"))
    reach, eff = r.extras["cycle_reach_fraction"], r.extras["cycle_effective_duty"]
    d = r.extras["cycle_duty"]
    assert np.allclose(d[:, 0], [0.02, 0.9])
    assert np.mean(reach[0] == 1.0) > 0.7  # D = 0.02: mostly never reaches within the steer phase
    assert np.mean(eff[0]) / 0.02 < 0.6
    assert np.median(reach[1]) < 0.35
    assert 0.8 < np.mean(eff[1]) / 0.9 < 1.0


# -- the paper's HFM scenario (docs/simulation.md §2, docs/reproduction.md) ---------------------


@pytest.mark.slow
def test_paper_hfm_scenario_does_not_settle_with_either_gain_reading() -> None:
    """Recorded outcome (the paper claims both errors converge within 150 min):

    - printed gains (radians): the attitude is *not* held. D ≈ 0.14–0.29 gives 1.4–2.9 s steer
      phases, the toolface reaches φ_ref (5°) only after ~60 % of each of them and delivers
      ~75 % of the commanded curvature plus a sideways part, while the integrators
      (ω_n ≈ 6.8e-3 rad/min) take hours to make up for it: the inclination error grows to
      about 4.5 steps and both errors are still above one step late in the 400 min run.
    - degree reading (×180/π): the loop is fast enough to fight back but the per-cycle phase of
      the free rotation scrambles the delivered curvature: a bounded, irregular oscillation of
      up to about one step that never settles into the 10 % band.
    """
    o = SimOptions(saturate=False, horizon=400.0, dt_out=1.0)
    late = o.t_out >= 150.0
    printed = simulate_hfm(_paper_batch(1.0), o)
    deg = simulate_hfm(_paper_batch(DEG_GAINS), o)
    for r in (printed, deg):
        assert r.status[0] == SampleStatus.OK
    ei_p = (printed.inc[0] - printed.ref_inc[0]) / 0.015
    ea_p = (printed.azi[0] - printed.ref_azi[0]) / 0.015
    assert np.max(np.abs(ei_p)) > 3.0  # the step grows instead of shrinking
    assert np.max(np.abs(ei_p[late])) > 1.0 and np.max(np.abs(ea_p[late])) > 1.0
    ei_d = (deg.inc[0] - deg.ref_inc[0]) / 0.015
    ea_d = (deg.azi[0] - deg.ref_azi[0]) / 0.015
    assert np.max(np.abs(ei_d[late])) < 2.0 and np.max(np.abs(ea_d[late])) < 2.0  # bounded
    assert np.max(np.abs(ei_d[late])) > 0.1 and np.max(np.abs(ea_d[late])) > 0.1  # unsettled
    reach = np.nanmean(printed.extras["cycle_reach_fraction"])
    eff = np.nanmean(printed.extras["cycle_effective_duty"]) / np.nanmean(
        printed.extras["cycle_duty"]
    )
    assert 0.3 < reach < 0.9 and eff < 0.9


# -- consistency with the LFM (docs/simulation.md §2) -------------------------------------------


@pytest.mark.slow
def test_hfm_approaches_the_saturated_lfm() -> None:
    """Per level T_a ×0.1, k_p ×10, t_cycle ×½ — and ω̂_tf ×4, k_vi ×4: max |HFM − LFM(saturate)|
    over 150 min shrinks monotonically.

    docs/simulation.md §2 names only T_a, k_p and t_cycle, but with ω̂_tf and k_vi fixed the limit is
    not the
    LFM: turning to φ_ref takes up to π/ω̂_tf (0.5 s) plus the velocity loop's slow mode
    (1 + k_vp)/k_vi (0.25 s) whatever T_a and k_p are, and a neutral phase shorter than a turn
    no longer averages the curvature out, so as t_cycle → 0 the delivered curvature would fall
    short of D·K_dls. Letting ω̂_tf·t_cycle and k_vi·t_cycle grow makes the actuator ideal on
    the cycle's time scale, which is what "approaches the LFM" needs.
    """
    from bpicert.shared.sim.lfm import simulate_lfm

    b = Batch.from_scalars(
        n=2,
        inc0=[math.pi / 2, math.pi / 6],
        azi0=math.pi / 6,
        delay=[4.5, 1.0],
        kpi=0.15 * DEG_GAINS,
        kii=0.01 * DEG_GAINS,
        kpa=0.13 * DEG_GAINS,
        kia=0.01 * DEG_GAINS,
    )
    o = SimOptions(horizon=150.0, dt_out=1.0, saturate=True)
    lfm = simulate_lfm(b, o)
    base = Actuator()
    errs = []
    for level in range(4):
        act = replace(
            base,
            t_a=base.t_a * 0.1**level,
            k_p=base.k_p * 10.0**level,
            t_cycle=base.t_cycle * 0.5**level,
            w_tf=base.w_tf * 4.0**level,
            k_vi=base.k_vi * 4.0**level,
        )
        h = simulate_hfm(b, replace(o, actuator=act))
        assert np.all(h.status == SampleStatus.OK)
        errs.append(max(np.max(np.abs(h.inc - lfm.inc)), np.max(np.abs(h.azi - lfm.azi))))
    # measured: 4.5e-2, 3.2e-3, 1.1e-3, 3.9e-4 rad
    # (with ω̂_tf and k_vi held fixed instead: 4.5e-2, 3.1e-2, 4.2e-2, 7.1e-2 — no convergence)
    assert all(e1 < e0 for e0, e1 in zip(errs, errs[1:], strict=False)), errs
    assert errs[-1] < 0.2 * errs[0], errs


# -- invariants over random inputs -----------------------------------------------------------------


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    k_p=st.sampled_from([1.0, 3.0, 20.0]),
    saturate=st.booleans(),
)
def test_invariants_on_random_draws(seed: int, k_p: float, saturate: bool) -> None:
    """Whatever the draw: D ∈ [0, 1]; the reach fraction is in [0, 1], NaN exactly when D = 0;
    the delivered curvature |(eff, lat)| never exceeds K_dls (it is a mean of unit vectors);
    angles are wrapped; the initial attitude is reported at t = 0."""
    rng = np.random.default_rng(seed)
    n = 3
    b = Batch.from_scalars(
        n=n,
        delay=rng.uniform(0.0, 1.0, n),
        inc0=rng.uniform(0.3, 2.8, n),
        kpi=rng.uniform(0.0, 20.0, n),
        kpa=rng.uniform(0.0, 20.0, n),
        kii=rng.uniform(0.0, 1.0, n),
        kia=rng.uniform(0.0, 1.0, n),
    )
    o = SimOptions(horizon=3.0, saturate=saturate, actuator=Actuator(k_p=k_p * 60.0))
    r = simulate_hfm(b, o)
    assert np.all(r.status == SampleStatus.OK)
    d = r.extras["cycle_duty"]
    assert np.all((d >= 0) & (d <= 1))
    reach = r.extras["cycle_reach_fraction"]
    assert np.array_equal(np.isnan(reach), d == 0)
    assert np.all((reach[d > 0] >= 0) & (reach[d > 0] <= 1))
    eff, lat = r.extras["cycle_effective_duty"], r.extras["cycle_lateral_duty"]
    assert np.all(np.hypot(eff, lat) <= 1 + 1e-12)
    for key in ("toolface_actual", "cycle_toolface_ref"):
        assert np.all(np.abs(r.extras[key]) <= math.pi)
    assert np.array_equal(r.inc[:, 0], b.inc0) and np.array_equal(r.azi[:, 0], b.azi0)
