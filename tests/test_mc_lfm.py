"""The pipeline with the real simulators and metrics: jobs/smoke.toml and quickstart.toml."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bpicert.shared.mc.envelope import PARAMETERS
from bpicert.shared.mc.pipeline import (
    compute_unit,
    load_spec,
    merge_units,
    parse_spec,
    plan_units,
    read_certificate,
    run_local,
    tables_equal,
    write_certificate,
)

JOBS = Path(__file__).parent.parent / "jobs"


@pytest.fixture(scope="module")
def smoke():
    spec = load_spec(JOBS / "smoke.toml")
    return spec, run_local(spec)


def test_smoke_any_chunking_and_order_gives_the_same_certificate(smoke) -> None:
    spec, ref = smoke
    other = parse_spec(spec.text.replace("chunk = 4", "chunk = 3"))
    ids = [u.unit_id for u in plan_units(other)][::-1]
    cert = merge_units(other, {uid: compute_unit(other, uid) for uid in ids})
    assert tables_equal(cert, ref)


def test_samples_match_a_direct_simulation(smoke) -> None:
    """Each stored metric is what simulate + compute_metrics give for the stored parameters."""
    from bpicert.shared.sim.contract import Batch, SimOptions, simulate
    from bpicert.shared.sim.metrics import compute_metrics

    spec, cert = smoke
    df = cert.samples.to_pandas()
    for ctrl in spec.controller:
        rows = df[df.controller == ctrl].iloc[::5]
        p = {n: rows[PARAMETERS[n].column].to_numpy() for n in PARAMETERS}
        g = p["gain_scale"]
        batch = Batch(rop=p["rop"], kdls=p["kdls"], drop=p["drop"], turn=p["turn"],
                      delay=p["delay"], inc0=p["inc0"], azi0=p["azi0"], step_inc=p["step_inc"],
                      step_azi=p["step_azi"], kpi=p["kpi"] * g, kii=p["kii"] * g,
                      kpa=p["kpa"] * g, kia=p["kia"] * g)  # fmt: skip
        np.testing.assert_allclose(p["delay"], p["sensor_offset"] / p["rop"])
        opts = SimOptions(controller=ctrl, saturate=True, horizon=300.0, dt_out=1.0,
                          divergence_bound=0.1)  # fmt: skip
        m = compute_metrics(simulate("lfm", batch, opts), settle_band=0.1).as_columns()
        for name in ("max_abs_err_rad", "settle_min", "overshoot"):
            np.testing.assert_array_equal(rows[name].to_numpy(), np.asarray(m[name], float))
        # the criteria, evaluated here by hand from the job's [criteria]
        ok = (
            (np.asarray(m["status"]) == 0)
            & (np.asarray(m["max_abs_err_rad"]) <= 0.1)
            & (np.asarray(m["settle_min"]) <= 250.0)
            & (np.asarray(m["overshoot"]) <= 0.75)
        )
        np.testing.assert_array_equal(rows["passed"].to_numpy(), ok)


def test_smoke_verdicts_are_consistent(smoke) -> None:
    spec, cert = smoke
    reg = cert.regions.to_pandas()
    assert len(reg) == 2 * 2 and (reg.n == 8).all()
    # 8 samples never certify eps = 0.05 at delta_cell = 5e-3
    assert set(reg.verdict) <= {"violated", "inconclusive"}
    assert ((reg.failures > 0) == (reg.verdict == "violated")).all()


@pytest.mark.slow
def test_quickstart_certificate_and_report(tmp_path: Path) -> None:
    from bpicert.services.cli import main

    spec = load_spec(JOBS / "quickstart.toml")
    out = write_certificate(run_local(spec), tmp_path / "quickstart", job_id="test")
    data = read_certificate(out)
    reg = data.regions_df
    grid = reg[reg.level == 0]
    assert len(grid) == 8 * 2 and spec.refine.levels == 2 and reg.level.max() == 2
    # the envelope contains the safe region's boundary; the cells it crosses are split
    leaves = reg[reg.leaf]
    assert (leaves.verdict == "certified").any() and (leaves.verdict == "violated").any()
    ok = leaves[leaves.verdict == "certified"]
    assert (ok.n >= ok.n_required).all()
    _readme_map_holds(spec, data)
    assert main(["report", str(out)]) == 0
    for ctrl in ("bpi", "pi"):
        assert (out / f"map_lfm_{ctrl}.png").stat().st_size > 10_000
    assert (out / "summary.md").is_file()


def _readme_map_holds(spec, data) -> None:
    """README: for the quickstart job (grid cells split along delay where the edge crosses
    them) BPI is certified at 0–3 min of delay at either ROP and 3–6 min at 200–300 ft/h,
    PI at 0–4.5 min at either ROP and 4.5–5.25 min at 200–300 ft/h. Where they differ at
    200–300 ft/h, 5.25–6 min, the verdicts are re-checked on the solve_ivp reference
    integrator with the criteria evaluated here: the PI's stored counterexample really
    fails, the BPI's samples there nearest to failing really pass."""
    from bpicert.shared.mc.envelope import PARAMETERS
    from bpicert.shared.mc.sampling import to_batch
    from bpicert.shared.mc.work import sim_options
    from bpicert.shared.sim.reference.lfm import reference_lfm
    from bpicert.shared.units import FT

    reg, smp = data.regions_df, data.samples_df
    to_fth = 60 / FT
    certified = {
        (r.controller, round(r.rop_m_per_min_lo * to_fth), round(r.rop_m_per_min_hi * to_fth),
         round(r.delay_min_lo, 2), round(r.delay_min_hi, 2))
        for r in reg.itertuples() if r.leaf and r.verdict == "certified"
    }
    assert certified == {
        ("bpi", 100, 200, 0, 3), ("bpi", 200, 300, 0, 3), ("bpi", 200, 300, 3, 6),
        ("pi", 100, 200, 0, 3), ("pi", 100, 200, 3, 4.5), ("pi", 200, 300, 0, 3),
        ("pi", 200, 300, 3, 4.5), ("pi", 200, 300, 4.5, 5.25),
    }
    row = reg[(reg.controller == "pi") & reg.leaf & (reg.rop_m_per_min_lo * to_fth > 150)
              & (reg.delay_min_lo > 5.2) & (reg.delay_min_hi < 6.1)].iloc[0]
    crit = spec.criteria
    columns = {p.column: name for name, p in PARAMETERS.items()}

    def params_of(rows) -> dict:
        return {name: rows[col].to_numpy(np.float64) for col, name in columns.items()}

    def passes(controller: str, rows) -> bool:
        res = reference_lfm(to_batch(params_of(rows)), sim_options(spec, controller))
        assert res.status[0] == 0
        ok = True
        for theta, ref in ((res.inc[0], res.ref_inc[0]), (res.azi[0], res.ref_azi[0])):
            step = ref - theta[0]
            err = ref - theta
            outside = np.flatnonzero(np.abs(err) > crit.settle_band * abs(step))
            if outside.size == 0:
                settle = 0.0
            elif outside[-1] == res.t.size - 1:
                settle = np.inf  # outside the band at the horizon
            else:
                settle = res.t[outside[-1] + 1]
            overshoot = max(0.0, float(np.max(-err * np.sign(step)))) / abs(step)
            ok &= bool(np.abs(err).max() <= crit.max_abs_err and settle <= crit.settle_within
                       and overshoot <= crit.max_overshoot)
        return ok

    pi = smp[(smp.cell_id == row.cell_id) & (smp.controller == "pi")]
    worst = pi[pi["sample"] == int(row.worst_sample)]
    assert row.verdict == "violated" and not passes("pi", worst)
    delay = smp[PARAMETERS["delay"].column]
    bpi = smp[(smp.cell == row.cell) & (smp.controller == "bpi")
              & (delay >= row.delay_min_lo) & (delay < row.delay_min_hi)]
    assert len(bpi) and bpi.passed.all()
    nearest = bpi.sort_values("limit_ratio", ascending=False)
    for i in range(2):
        assert passes("bpi", nearest.iloc[i : i + 1])

