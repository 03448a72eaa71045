"""The job's ``[hfm]`` section and sampled drilling cycles: parsing in field units, Table 4
defaults, one-line errors, no effect on an LFM-only job, per-sample t_cycle and k_p through
sampling, the unit computation and samples.parquet."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from bpicert.shared.errors import SpecError, SpecErrors
from bpicert.shared.mc.pipeline import compute_unit, parse_spec, plan_units
from bpicert.shared.mc.sampling import cell_samples, to_batch
from bpicert.shared.mc.work import cells_of, sim_options
from bpicert.shared.sim.contract import Actuator
from bpicert.shared.sim.hfm import simulate_hfm

JOB = """
name = "hfm-spec"
seed = 11
fidelity = "lfm"
controller = "bpi"

[gains]
kpi = 8.594367
kii = 0.5729578
kpa = 7.448451
kia = 0.5729578

[scenario]
inc0 = "60 deg"
horizon = "30 min"

[envelope]
rop = { uniform = ["150 ft/h", "250 ft/h"] }

[regions]
rop = 2

[certify]
samples_per_cell = 3
chunk = 3
"""


def _with(text: str, section: str, body: str) -> str:
    """``text`` with ``body`` added at the top of ``[section]`` (appended when absent)."""
    head = f"[{section}]\n"
    if head in text:
        return text.replace(head, head + body + "\n", 1)
    return text + "\n" + head + body + "\n"


def test_defaults_are_table_4_and_release() -> None:
    spec = parse_spec(JOB)
    assert spec.hfm == Actuator()
    assert spec.hfm.neutral == "release"
    # Table 4 in minutes, written out here rather than read from the code
    assert spec.hfm.t_cycle == pytest.approx(10 / 60) and spec.hfm.k_p == pytest.approx(60.0)
    assert spec.hfm.t_a == pytest.approx(0.05 / 60) and spec.hfm.k_vi == pytest.approx(360.0)
    assert spec.hfm.w_tf == pytest.approx(2 * math.pi * 60) and spec.hfm.k_vp == 0.5
    assert spec.nominal["t_cycle"] == spec.hfm.t_cycle and spec.nominal["k_p"] == spec.hfm.k_p
    assert sim_options(spec, "bpi").actuator == spec.hfm


@pytest.mark.parametrize("w_tf", ['"1 rev/s"', '"360 deg/s"', '"6.283185307179586 rad/s"'])
def test_field_units_reach_the_actuator(w_tf: str) -> None:
    body = (
        f'neutral = "rotate"\nt_cycle = "20 s"\nk_p = "2 s^-1"\nk_vp = 0.7\nk_vi = "3 s^-1"\n'
        f't_a = "0.1 s"\nw_tf = {w_tf}'
    )
    spec = parse_spec(_with(JOB, "hfm", body))
    a = spec.hfm
    assert a.neutral == "rotate"
    assert a.t_cycle == pytest.approx(20 / 60) and a.k_p == pytest.approx(120.0)
    assert a.k_vp == 0.7 and a.k_vi == pytest.approx(180.0) and a.t_a == pytest.approx(0.1 / 60)
    assert a.w_tf == pytest.approx(2 * math.pi * 60, rel=1e-12)
    assert sim_options(spec, "pi").actuator == a


CASES = [
    ("t_cycle zero", 't_cycle = "0 s"', "hfm.t_cycle", "positive"),
    ("t_cycle negative", 't_cycle = "-10 s"', "hfm.t_cycle", "positive"),
    ("t_cycle bare number", "t_cycle = 10", "hfm.t_cycle", "quoted"),
    ("t_cycle no unit", 't_cycle = "10"', "hfm.t_cycle", "unit is required"),
    ("t_cycle wrong dimension", 't_cycle = "10 ft"', "hfm.t_cycle", "dimension"),
    ("k_p not a frequency", 'k_p = "1 deg/s"', "hfm.k_p", "dimension"),
    ("k_p zero", 'k_p = "0 s^-1"', "hfm.k_p", "positive"),
    ("w_tf zero", 'w_tf = "0 rev/s"', "hfm.w_tf", "positive"),
    ("k_vp negative", "k_vp = -0.5", "hfm.k_vp", "[0, inf]"),
    ("k_vp a string", 'k_vp = "0.5"', "hfm.k_vp", "plain number"),
    ("unknown scheme", 'neutral = "spin"', "hfm.neutral", "'release', 'rotate'"),
    ("unknown key", 'k_d = "1 s"', "hfm.k_d", "allowed"),
]


@pytest.mark.parametrize(("what", "line", "field", "words"), CASES, ids=[c[0] for c in CASES])
def test_bad_values_are_one_line_naming_the_field(
    what: str, line: str, field: str, words: str
) -> None:
    with pytest.raises(SpecErrors) as info:
        parse_spec(_with(JOB, "hfm", line))
    errors = info.value.errors
    assert [e.field for e in errors] == [field], [str(e) for e in errors]
    text = str(errors[0])
    assert "\n" not in text and text.startswith(f"{field}: got ") and words in text


def test_hfm_as_a_table_is_required() -> None:
    with pytest.raises(SpecErrors) as info:
        parse_spec('hfm = "rotate"\n' + JOB)
    assert [e.field for e in info.value.errors] == ["hfm"]


def test_an_hfm_section_has_no_effect_on_an_lfm_job() -> None:
    plain = parse_spec(JOB)
    with_hfm = parse_spec(_with(JOB, "hfm", 'neutral = "rotate"\nt_cycle = "3 s"\nk_p = "7 s^-1"'))
    units = [u.unit_id for u in plan_units(plain)]
    assert units == [u.unit_id for u in plan_units(with_hfm)]
    sim = [u for u in units if u.startswith("sim/")]
    for uid in sim:
        a, b = compute_unit(plain, uid), compute_unit(with_hfm, uid)
        # every metric equal; only the recorded (unused) cycle parameters differ
        same = [c for c in a.column_names if c not in ("t_cycle_min", "k_p_per_min")]
        assert a.select(same).equals(b.select(same)), uid
        assert np.all(b.column("t_cycle_min").to_numpy() == pytest.approx(3 / 60))


SAMPLED = """
name = "hfm-sampled"
seed = 5
fidelity = "hfm"
controller = "bpi"

[gains]
kpi = 8.594367
kii = 0.5729578
kpa = 7.448451
kia = 0.5729578

[scenario]
inc0 = "60 deg"
horizon = "20 min"

[hfm]
neutral = "release"

[envelope]
rop = { uniform = ["150 ft/h", "250 ft/h"] }
t_cycle = { uniform = ["5 s", "20 s"] }
k_p = { log_uniform = ["0.5 s^-1", "4 s^-1"] }

[regions]
t_cycle = 2

[certify]
samples_per_cell = 4
chunk = 4
"""


def test_sampled_cycle_and_gain_reach_the_kernel_and_samples_parquet() -> None:
    spec = parse_spec(SAMPLED)
    assert spec.envelope["t_cycle"].lo == pytest.approx(5 / 60)
    assert spec.envelope["k_p"].hi == pytest.approx(240.0)
    cells = cells_of(spec)
    assert [c.box("t_cycle") for c in cells] == [
        pytest.approx((5 / 60, 12.5 / 60)),
        pytest.approx((12.5 / 60, 20 / 60)),
    ]
    for cell in cells:
        uid = f"sim/{cell.cell_id}/hfm/bpi/k00"
        table = compute_unit(spec, uid)
        t_cycle = table.column("t_cycle_min").to_numpy()
        k_p = table.column("k_p_per_min").to_numpy()
        lo, hi = cell.box("t_cycle")
        assert np.all((t_cycle >= lo) & (t_cycle <= hi)) and np.unique(t_cycle).size == 4
        assert np.all((k_p >= 30.0) & (k_p <= 240.0)) and np.unique(k_p).size == 4
        # each sample's metrics are those of a run with its own cycle and gain as constants
        params = cell_samples(spec, cell)
        batch = to_batch(params)
        opts = sim_options(spec, "bpi")
        for s in range(4):
            one = replace(batch.take([s]), t_cycle=None, k_p=None)
            act = Actuator(t_cycle=float(t_cycle[s]), k_p=float(k_p[s]), neutral="release")
            alone = simulate_hfm(one, replace(opts, actuator=act))
            err = abs(alone.azi[0, -1] - alone.ref_azi[0])
            got = table.column("final_err_rad").to_numpy()[s]
            want = max(err, abs(alone.inc[0, -1] - alone.ref_inc[0]))
            assert got == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_sampling_a_cycle_leaves_the_other_draws_unchanged() -> None:
    fixed = parse_spec(SAMPLED.replace('t_cycle = { uniform = ["5 s", "20 s"] }\n', "").replace(
        "[regions]\nt_cycle = 2", "[regions]\nrop = 2"
    ))  # fmt: skip
    sampled = parse_spec(SAMPLED.replace("[regions]\nt_cycle = 2", "[regions]\nrop = 2"))
    for a, b in zip(cells_of(fixed), cells_of(sampled), strict=True):
        pa, pb = cell_samples(fixed, a), cell_samples(sampled, b)
        assert np.array_equal(pa["rop"], pb["rop"]) and np.array_equal(pa["k_p"], pb["k_p"])
        assert np.all(pa["t_cycle"] == pytest.approx(10 / 60)) and np.ptp(pb["t_cycle"]) > 0


def test_a_sampled_range_must_be_positive() -> None:
    bad = SAMPLED.replace('["5 s", "20 s"]', '["0 s", "20 s"]')
    with pytest.raises(SpecErrors) as info:
        parse_spec(bad)
    assert [e.field for e in info.value.errors] == ["envelope.t_cycle"]
    assert isinstance(info.value.errors[0], SpecError)


def test_an_older_certificate_reads_as_the_rotating_cycle_with_table_4() -> None:
    """Before schema 3 every HFM run rotated the tool in the neutral phase at Table 4's
    cycle and gain: a certificate of then reads with exactly that (tests/data holds one)."""
    from pathlib import Path

    from bpicert.shared.mc.pipeline import read_certificate

    cert = read_certificate(Path(__file__).parent / "data" / "legacy-schema1")
    assert cert.metadata["schema_version"] == "1"
    assert cert.spec.hfm == Actuator(neutral="rotate")
    smp = cert.samples_df
    assert np.all(smp["t_cycle_min"] == 10 / 60) and np.all(smp["k_p_per_min"] == 60.0)
    reg = cert.regions_df
    worst = reg["worst_sample"].notna()
    assert worst.any() and (~worst).any()
    assert np.all(reg.loc[worst, "worst_t_cycle_min"] == 10 / 60)
    assert reg.loc[~worst, "worst_k_p_per_min"].isna().all()
    cols = list(smp.columns)
    assert cols.index("t_cycle_min") == cols.index("gain_scale") + 1
