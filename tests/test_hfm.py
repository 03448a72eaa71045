"""The HFM simulator: contract, control law, analytic cases of both drilling-cycle schemes,
per-sample cycle and gain, LFM consistency. (The paper scenario against an independent
integration: ``test_hfm_schemes.py``; the accuracy contract: ``test_hfm_accuracy.py``.)"""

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
SCHEMES = ("release", "rotate")
ROTATE = Actuator(neutral="rotate")


# -- contract -------------------------------------------------------------------------------------


@pytest.mark.parametrize("neutral", SCHEMES)
def test_result_shapes_extras_and_registry(neutral: str) -> None:
    b = Batch.from_scalars(n=3, delay=[0.0, 0.33, 4.5])
    o = SimOptions(saturate=False, horizon=5.0, dt_out=0.5, actuator=Actuator(neutral=neutral))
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
    o = SimOptions(saturate=False, horizon=1.0)
    with pytest.raises(SpecError, match="step"):
        simulate_hfm(b, o, step=0.0)
    with pytest.raises(SpecError, match="delay"):
        simulate_hfm(Batch.from_scalars(delay=-1.0), o)
    for bad in (dict(t_a=0.0), dict(t_cycle=-1.0), dict(k_p=math.inf), dict(k_vp=-0.1)):
        with pytest.raises(SpecError, match=f"actuator.{next(iter(bad))}"):
            Actuator(**bad)  # type: ignore[arg-type]
    with pytest.raises(SpecError, match="actuator.neutral"):
        Actuator(neutral="spin")  # type: ignore[arg-type]
    with pytest.raises(SpecError, match="t_cycle"):
        simulate_hfm(Batch.from_scalars(n=2, t_cycle=[1 / 6, 0.0]), o)
    with pytest.raises(SpecError, match="k_p"):
        simulate_hfm(Batch.from_scalars(n=2, k_p=[60.0, -1.0]), o)
    with pytest.raises(ModelError):
        simulate_hfm(Batch.from_scalars(inc0=0.05), o)


@pytest.mark.parametrize("neutral", SCHEMES)
def test_diverged_and_singular_are_statuses_with_nan_afterwards(neutral: str) -> None:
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
    o = SimOptions(saturate=False, horizon=400.0, dt_out=5.0, init="zero", divergence_bound=0.2)
    r = simulate_hfm(b, replace(o, actuator=Actuator(neutral=neutral)))
    assert list(r.status) == [SampleStatus.OK, SampleStatus.DIVERGED, SampleStatus.SINGULAR]
    for s in (1, 2):
        k = int(np.argmax(np.isnan(r.inc[s])))
        assert 0 < k and np.all(np.isnan(r.inc[s, k:])) and np.all(np.isfinite(r.inc[s, :k]))
        assert np.all(np.isnan(r.extras["cycle_duty"][s, -1]))
    assert np.nanmax(np.abs(r.inc[1] - r.ref_inc[1])) <= 0.2 + 1e-3
    assert np.nanmin(r.inc[2]) > math.radians(5.0)


@pytest.mark.parametrize("neutral", SCHEMES)
def test_shards_equal_the_unsharded_run(neutral: str) -> None:
    rng = np.random.default_rng(np.random.SeedSequence(7))
    b = Batch.from_scalars(
        n=4,
        delay=rng.uniform(0.0, 2.0, 4),
        inc0=rng.uniform(0.5, 2.5, 4),
        k_p=rng.uniform(30.0, 600.0, 4),
        t_cycle=rng.uniform(0.05, 0.3, 4),
    )
    o = SimOptions(saturate=False, horizon=10.0, actuator=Actuator(neutral=neutral))
    whole = simulate_hfm(b, o)
    parts = [simulate_hfm(b.take(idx), o) for idx in (np.array([0, 1]), np.array([2, 3]))]
    assert np.array_equal(whole.azi, np.concatenate([p.azi for p in parts]))
    # per-sample cycle lengths: each shard pads its cycle arrays to its own longest run
    reach = whole.extras["cycle_reach_fraction"]
    for rows, p in zip(([0, 1], [2, 3]), parts, strict=True):
        w = p.extras["cycle_reach_fraction"].shape[1]
        assert np.array_equal(reach[rows, :w], p.extras["cycle_reach_fraction"], equal_nan=True)
        assert np.all(np.isnan(reach[rows, w:]))


@pytest.mark.parametrize("neutral", SCHEMES)
def test_per_sample_cycle_and_gain_equal_runs_with_those_constants(neutral: str) -> None:
    """``batch.t_cycle``/``batch.k_p`` (how a job samples them) give, sample by sample, what a
    run with those actuator constants gives — bit for bit; the cycle extras are padded."""
    t_cycle = np.array([10.0, 4.0, 25.0]) / 60.0
    k_p = np.array([1.0, 3.0, 0.5]) * 60.0
    b = Batch.from_scalars(
        n=3, delay=[0.4, 1.3, 2.2], inc0=[1.0, 1.5, 2.0], t_cycle=t_cycle, k_p=k_p
    )
    o = SimOptions(horizon=20.0, dt_out=0.5, actuator=Actuator(neutral=neutral))
    r = simulate_hfm(b, o)
    n_c = np.ceil(20.0 / t_cycle - 1e-9).astype(int)
    assert r.extras["cycle_t"].shape == (3, n_c.max())
    for s in range(3):
        one = b.take([s])
        one = replace(one, t_cycle=None, k_p=None)
        act = replace(o.actuator, t_cycle=float(t_cycle[s]), k_p=float(k_p[s]))
        alone = simulate_hfm(one, replace(o, actuator=act))
        assert np.array_equal(r.inc[s], alone.inc[0]) and np.array_equal(r.azi[s], alone.azi[0])
        got = r.extras["cycle_effective_duty"][s]
        assert np.array_equal(got[: n_c[s]], alone.extras["cycle_effective_duty"][0])
        assert np.all(np.isnan(got[n_c[s] :]))
        assert np.allclose(r.extras["cycle_t"][s, : n_c[s]], alone.extras["cycle_t"])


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
    """``rotate`` with D = 0 throughout: ω = ω̂_tf from the start and φ = ω̂_tf t. Then θ_inc =
    θ₀ + (a/ω̂_tf) sin ω̂_tf t (a = V_rop K_dls) returns to θ₀ at every whole turn, while the
    azimuth rectifies the oscillation of 1/sin θ_inc against sin φ: its mean rate is
    −a² cos θ₀ / (2 ω̂_tf sin² θ₀), up to a relative O(a/ω̂_tf) ≈ 1e-5."""
    b = Batch.from_scalars(n=2, kpi=0, kii=0, kpa=0, kia=0, drop=0, turn=0, inc0=[0.7, 2.0])
    o = SimOptions(saturate=False, horizon=30.0, dt_out=0.25, init="zero", actuator=ROTATE)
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


def test_released_force_leaves_only_the_disturbances() -> None:
    """``release`` with D = 0 throughout: no steering curvature ever, the tool stays at rest
    (φ_ref = atan2(0, 0) = 0 = φ), and the attitude follows θ̇_inc = −V_rop α sin θ_inc,
    θ̇_azi = −V_rop V_tr / sin θ_inc — integrated here by solve_ivp (rtol 1e-13), not by the
    closed form the simulator uses."""
    from scipy.integrate import solve_ivp

    drop, turn = 10.0 * DEG_PER_100FT, -4.0 * DEG_PER_100FT  # strong, to move visibly
    b = Batch.from_scalars(n=2, kpi=0, kii=0, kpa=0, kia=0, drop=drop, turn=turn, inc0=[0.7, 2.0])
    o = SimOptions(saturate=False, horizon=60.0, dt_out=0.5, init="zero")
    r = simulate_hfm(b, o)
    assert np.all(r.duty == 0)
    assert np.all(r.extras["toolface_actual"] == 0.0)
    assert np.all(r.extras["cycle_effective_duty"] == 0.0)
    for s in range(2):
        rop = b.rop[s]

        def f(_t, y, rop=rop):
            return [-rop * drop * np.sin(y[0]), -rop * turn / np.sin(y[0])]

        y0 = [b.inc0[s], b.azi0[s]]
        ref = solve_ivp(f, (0, 60), y0, "DOP853", t_eval=o.t_out, rtol=1e-13, atol=1e-14)
        assert np.max(np.abs(r.inc[s] - ref.y[0])) < 1e-10  # the reference's own error: ~1e-11
        assert np.max(np.abs(r.azi[s] - ref.y[1])) < 1e-10
    assert np.max(np.abs(r.inc[:, -1] - b.inc0)) > 0.01  # the disturbances did act


@pytest.mark.parametrize("neutral", SCHEMES)
def test_full_duty_holds_the_toolface_and_builds_at_the_analytic_rate(neutral: str) -> None:
    """D = 1 (no neutral phase: both schemes alike but for the tool's initial state) and a
    frozen measurement (τ_d beyond the horizon): φ → φ_ref and then

    θ_inc(t) = θ₁ + a cos φ_ref (t − t₁),  θ_azi(t) − θ_azi(t₁) = (sin φ_ref / cos φ_ref)
    · ln[tan(θ_inc(t)/2) / tan(θ₁/2)]  (from dθ_azi/dθ_inc = tan φ_ref / sin θ_inc).
    """
    b = Batch.from_scalars(
        n=1, kpi=100.0, kii=0, kpa=60.0, kia=0, drop=0, turn=0, delay=100.0, inc0=1.2, azi0=0.3
    )
    o = SimOptions(
        saturate=False, horizon=40.0, dt_out=1.0, init="zero", controller="pi",
        actuator=Actuator(neutral=neutral),
    )  # fmt: skip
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


def _low_and_high_duty(neutral: str):
    """D = 0.02 and 0.9 held (P-only, frozen measurement), φ_ref ≈ 0: 60 min."""
    b = Batch.from_scalars(
        n=2, kpi=[0.02 / 0.015, 0.9 / 0.015], kii=0, kpa=0, kia=0, drop=0, turn=0, delay=100.0
    )
    o = SimOptions(saturate=False, horizon=60.0, init="zero", actuator=Actuator(neutral=neutral))
    r = simulate_hfm(b, o)
    assert np.allclose(r.extras["cycle_duty"][:, 0], [0.02, 0.9])
    return r


def test_rotate_low_duty_cycles_deliver_less_than_commanded() -> None:
    """``rotate``: with k_p = 1 s⁻¹ and a free-rotation phase, a short steer phase is mostly
    spent turning towards φ_ref (a first-order position loop with a 0.77 s time constant
    cannot reach within 5° of a reference up to π away in 0.2 s), so the curvature delivered
    along φ_ref is a small fraction of D; a long one reaches it early and delivers nearly D."""
    r = _low_and_high_duty("rotate")
    reach, eff = r.extras["cycle_reach_fraction"], r.extras["cycle_effective_duty"]
    assert np.mean(reach[0] == 1.0) > 0.7  # D = 0.02: mostly never reaches within the steer phase
    assert np.mean(eff[0]) / 0.02 < 0.6
    assert np.median(reach[1]) < 0.35
    assert 0.8 < np.mean(eff[1]) / 0.9 < 1.0


def test_release_delivers_the_commanded_curvature_once_the_toolface_is_there() -> None:
    """``release``: the position loop holds φ_ref through the neutral phase, so after the first
    cycles every steer phase starts with the toolface at its reference (reach fraction 0)
    and delivers D along φ_ref — even D = 0.02, a 0.2 s steer phase — and nothing across."""
    r = _low_and_high_duty("release")
    reach, eff = r.extras["cycle_reach_fraction"], r.extras["cycle_effective_duty"]
    lat = r.extras["cycle_lateral_duty"]
    d = r.extras["cycle_duty"]
    later = slice(3, None)  # the tool starts at rest at φ = 0, φ_ref = 0: a few cycles to settle
    assert np.all(reach[:, later] == 0.0)
    assert np.allclose(eff[:, later], d[:, later], rtol=1e-9)
    assert np.max(np.abs(lat[:, later])) < 1e-9
    assert np.allclose(eff.sum(axis=1), d.sum(axis=1), rtol=1e-3)


# -- consistency with the LFM (docs/simulation.md §2) -------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("neutral", SCHEMES)
def test_hfm_approaches_the_saturated_lfm(neutral: str) -> None:
    """Per level T_a ×0.1, k_p ×10, t_cycle ×½ — and ω̂_tf ×4, k_vi ×4: max |HFM − LFM(saturate)|
    over 150 min shrinks monotonically, for both schemes.

    With ω̂_tf and k_vi fixed the limit would not be the LFM: turning to φ_ref takes up to
    π/ω̂_tf (0.5 s) plus the velocity loop's slow mode (1 + k_vp)/k_vi (0.25 s) whatever T_a
    and k_p are, and under ``rotate`` a neutral phase shorter than a turn no longer averages
    the curvature out, so as t_cycle → 0 the delivered curvature would fall short of
    D·K_dls. Letting ω̂_tf·t_cycle and k_vi·t_cycle grow makes the actuator ideal on the
    cycle's time scale, which is what "approaches the LFM" needs (docs/simulation.md §2.5).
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
    base = Actuator(neutral=neutral)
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
    # measured, release: 1.9e-4, 7.4e-5, 3.4e-5, 1.6e-5 rad (first order in t_cycle);
    # rotate: 4.5e-2, 3.2e-3, 1.1e-3, 3.9e-4 rad (with ω̂_tf and k_vi held fixed instead:
    # 4.5e-2, 3.1e-2, 4.2e-2, 7.1e-2 — no convergence)
    assert all(e1 < e0 for e0, e1 in zip(errs, errs[1:], strict=False)), errs
    assert errs[-1] < 0.2 * errs[0], errs


# -- invariants over random inputs -----------------------------------------------------------------


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    k_p=st.sampled_from([1.0, 3.0, 20.0]),
    saturate=st.booleans(),
    neutral=st.sampled_from(SCHEMES),
)
def test_invariants_on_random_draws(seed: int, k_p: float, saturate: bool, neutral: str) -> None:
    """Whatever the draw: D ∈ [0, 1]; the reach fraction is in [0, 1], NaN exactly when D = 0;
    the delivered curvature |(eff, lat)| never exceeds K_dls (it is a mean of unit vectors),
    and under ``release`` not D·K_dls (only the steer phase delivers); angles are wrapped; the
    initial attitude is reported at t = 0."""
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
    act = Actuator(k_p=k_p * 60.0, neutral=neutral)  # type: ignore[arg-type]
    o = SimOptions(horizon=3.0, saturate=saturate, actuator=act)
    r = simulate_hfm(b, o)
    assert np.all(r.status == SampleStatus.OK)
    d = r.extras["cycle_duty"]
    assert np.all((d >= 0) & (d <= 1))
    reach = r.extras["cycle_reach_fraction"]
    assert np.array_equal(np.isnan(reach), d == 0)
    assert np.all((reach[d > 0] >= 0) & (reach[d > 0] <= 1))
    eff, lat = r.extras["cycle_effective_duty"], r.extras["cycle_lateral_duty"]
    assert np.all(np.hypot(eff, lat) <= (d if neutral == "release" else 1.0) + 1e-12)
    for key in ("toolface_actual", "cycle_toolface_ref"):
        assert np.all(np.abs(r.extras[key]) <= math.pi)
    assert np.array_equal(r.inc[:, 0], b.inc0) and np.array_equal(r.azi[:, 0], b.azi0)
