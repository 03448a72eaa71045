"""Split, compute, merge: any split into units and any merge order give one certificate.

The simulator is replaced here by a cheap analytic stand-in (``_toy``) so that many
splits can be tried; the LMI notion is the real ``delay-margin``. The real simulators
run through the same pipeline in test_mc_lfm.py.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bpicert.shared.mc.work as units_mod
from bpicert.shared.errors import SchemaError, SpecError
from bpicert.shared.mc.pipeline import (
    compute_unit,
    merge_units,
    parse_spec,
    plan_units,
    read_certificate,
    run_local,
    tables_equal,
    write_certificate,
)
from bpicert.shared.mc.sampling import cell_samples
from bpicert.shared.mc.schema import SCHEMA_VERSION
from bpicert.shared.mc.work import cells_of

SPEC = """
name = "toy"
seed = 20261213
fidelity = ["lfm", "hfm"]
controller = ["bpi", "pi"]

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}
turn = {{ normal = {{ mean = "0 deg/100ft", sd = "0.3 deg/100ft", lo = "-0.5 deg/100ft", \
hi = "0.5 deg/100ft" }} }}
gain_scale = {{ log_uniform = [0.5, 2.0] }}

[regions]
rop = 2
delay = 3

[criteria]
max_abs_err = "0.1 rad"

[certify]
samples_per_cell = {n}
chunk = {chunk}

[lmi]
notions = ["delay-margin"]
batch = {batch}
"""


def _toy(spec, fidelity, controller, params):
    """Metrics as a smooth function of the parameters: fails for long delays, more so for PI."""
    d, g = params["delay"], params["gain_scale"]
    n = d.shape[0]
    k = 2.0 if controller == "bpi" else 1.0
    err = 0.015 * (1 + d * g / k) * (1.1 if fidelity == "hfm" else 1.0)
    status = np.where(err > 0.2, 1, 0).astype(np.int8)
    return {
        "status": status,
        "max_abs_err_rad": err,
        "settle_min": 20 * d,
        "overshoot": d / 10,
        "saturated_min": np.zeros(n),
    }


@pytest.fixture(autouse=True)
def toy_simulator(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setattr(units_mod, "simulate_metrics", _toy)
    yield


def _spec(n: int = 12, chunk: int = 5, batch: int = 2):
    return parse_spec(SPEC.format(n=n, chunk=chunk, batch=batch))


@pytest.fixture(scope="module")
def reference():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(units_mod, "simulate_metrics", _toy)
        spec = _spec(chunk=12, batch=100)
        return run_local(spec)


def test_plan_is_deterministic_and_ids_are_short() -> None:
    spec = _spec()
    a, b = plan_units(spec), plan_units(_spec())
    assert [u.unit_id for u in a] == [u.unit_id for u in b]
    ids = [u.unit_id for u in a]
    assert len(set(ids)) == len(ids)
    assert ids[0] == "sim/c000/lfm/bpi/k00" and ids[-1].startswith("lmi/b")
    assert all(i.isascii() and len(i) <= 24 for i in ids)
    sims = [u for u in a if u.kind == "sim"]
    assert sum(u.n_samples for u in sims) == 6 * 2 * 2 * 12
    assert all(u.cost > 0 for u in a)
    # chunk 5 over 12 samples: 5, 5, 2
    assert [u.n_samples for u in sims[:3]] == [5, 5, 2]


@pytest.mark.slow
@settings(max_examples=15, deadline=None)
@given(
    chunk=st.integers(1, 12),
    batch=st.integers(1, 5),
    order_seed=st.integers(0, 2**32 - 1),
)
def test_any_split_and_merge_order_gives_the_same_certificate(
    reference,
    chunk: int,
    batch: int,
    order_seed: int,
) -> None:
    spec = _spec(chunk=chunk, batch=batch)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(units_mod, "simulate_metrics", _toy)
        ids = [u.unit_id for u in plan_units(spec)]
        random.Random(order_seed).shuffle(ids)  # completion order
        results = {uid: compute_unit(spec, uid) for uid in ids}
    cert = merge_units(spec, results)
    assert tables_equal(cert, reference)
    # the same unit arriving twice (a retry) is one key: merging again changes nothing
    results[ids[0]] = compute_unit(spec, ids[0])
    assert tables_equal(merge_units(spec, results), reference)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(2, 40), data=st.data())
def test_samples_of_any_split_concatenate_to_the_whole(n: int, data) -> None:
    spec = _spec(n=n)
    cell = cells_of(spec)[data.draw(st.integers(0, 5))]
    whole = cell_samples(spec, cell)
    cuts = sorted(set(data.draw(st.lists(st.integers(1, n - 1), max_size=5))))
    bounds = [0, *cuts, n]
    parts = [cell_samples(spec, cell, a, b) for a, b in zip(bounds, bounds[1:], strict=False)]
    for name, arr in whole.items():
        np.testing.assert_array_equal(np.concatenate([p[name] for p in parts]), arr)


def test_samples_respect_cell_boxes_and_the_envelope() -> None:
    spec = _spec(n=400)
    for cell in cells_of(spec):
        s = cell_samples(spec, cell)
        for axis in ("rop", "delay"):
            lo, hi = cell.box(axis)
            assert np.all((s[axis] >= lo) & (s[axis] <= hi))
        lim = 0.5 * math.pi / 180 / 30.48
        assert np.all(np.abs(s["turn"]) <= lim * (1 + 1e-12))
        assert np.all((s["gain_scale"] >= 0.5) & (s["gain_scale"] <= 2.0))
        assert np.all(s["kpa"] == 0.13)  # fixed at the nominal value


def test_distributions_match_scipy() -> None:
    from scipy import stats

    spec = _spec(n=2000)
    s = cell_samples(spec, cells_of(spec)[0])
    sd = 0.3 * math.pi / 180 / 30.48
    tn = stats.truncnorm(-0.5 / 0.3, 0.5 / 0.3, loc=0.0, scale=sd)
    assert stats.kstest(s["turn"], tn.cdf).pvalue > 1e-3
    lu = stats.loguniform(0.5, 2.0)
    assert stats.kstest(s["gain_scale"], lu.cdf).pvalue > 1e-3
    box = cells_of(spec)[0].box("rop")
    assert stats.kstest(s["rop"], stats.uniform(box[0], box[1] - box[0]).cdf).pvalue > 1e-3


def test_cells_use_distinct_streams_and_delay_can_be_derived() -> None:
    spec = _spec()
    c0, c1 = cells_of(spec)[:2]
    assert not np.array_equal(cell_samples(spec, c0)["turn"], cell_samples(spec, c1)["turn"])
    derived = parse_spec(
        SPEC.format(n=8, chunk=8, batch=1)
        .replace("delay = 3\n", "")
        .replace(
            'delay = {{ uniform = ["0 min", "8 min"] }}\n'.replace("{{", "{").replace("}}", "}"), ""
        )
    )
    s = cell_samples(derived, cells_of(derived)[0])
    np.testing.assert_allclose(s["delay"], s["sensor_offset"] / s["rop"], rtol=1e-15)
    # the paper's nominal: 14.997 ft behind the bit at 200 ft/h is 14.997/200 h = 4.4991 min
    nominal = parse_spec('name = "nominal"\nseed = 1\n[certify]\nsamples_per_cell = 2\n')
    d = cell_samples(nominal, cells_of(nominal)[0])["delay"]
    np.testing.assert_allclose(d, 14.997 / 200 * 60, rtol=1e-12)


def test_verdicts_and_worst_counterexample(reference) -> None:
    reg = reference.regions.to_pandas()
    smp = reference.samples.to_pandas()
    assert len(reg) == 6 * 2 * 2
    assert set(reg["verdict"]) <= {"certified", "violated", "inconclusive"}
    for _, r in reg.iterrows():
        rows = smp[
            (smp.cell == r.cell) & (smp.fidelity == r.fidelity) & (smp.controller == r.controller)
        ]
        assert r.n == len(rows) == 12
        assert r.failures == int((~rows.passed).sum())
        if r.failures:
            assert r.verdict == "violated"
            worst = (
                rows[~rows.passed]
                .sort_values(
                    ["limit_ratio", "max_abs_err_rad", "sample"], ascending=[False, False, True]
                )
                .iloc[0]
            )
            assert r.worst_sample == worst["sample"]
            assert r.worst_delay_min == worst.delay_min
        else:
            # 12 samples are far below N = ⌈ln(1/δ_cell)/ln(1/(1 − ε))⌉ at ε 0.05 and
            # δ_cell = 1e-2 / (4 maps × 6 cells): ln(2400) / ln(1/0.95) = 151.7
            assert r.verdict == "inconclusive"
            assert r.n_required == math.ceil(math.log(24 / 1e-2) / math.log(1 / 0.95)) == 152
    assert (reg.verdict == "violated").any() and (reg.verdict == "inconclusive").any()
    # failed_criterion is set exactly on the failed rows
    assert (smp.failed_criterion.isna() == smp.passed).all()


def test_lmi_columns_beside_the_verdicts(reference) -> None:
    reg = reference.regions.to_pandas()
    lmi = reference.lmi.to_pandas()
    assert set(lmi.notion) == {"delay-margin"} and (lmi.status == "certified").all()
    for _, r in reg.iterrows():
        ok = r.lmi_delay_margin_delay_max_min > r.delay_hi_min
        assert r.lmi_delay_margin_certified == ok
    assert reg.lmi_delay_margin_certified.any()


def test_merge_refuses_missing_and_extra_units() -> None:
    spec = _spec()
    results = {u.unit_id: compute_unit(spec, u.unit_id) for u in plan_units(spec)}
    some = dict(results)
    gone = sorted(some)[:2]
    for k in gone:
        del some[k]
    with pytest.raises(SpecError) as info:
        merge_units(spec, some)
    assert info.value.field == "units" and all(g in str(info.value) for g in gone)
    with pytest.raises(SpecError, match="not in the plan"):
        merge_units(spec, {**results, "sim/c999/lfm/bpi/k00": results[gone[0]]})
    with pytest.raises(SpecError) as info:
        compute_unit(spec, "sim/c999/lfm/bpi/k00")
    assert info.value.field == "unit_id"
    first = plan_units(spec)[0].unit_id
    with pytest.raises(SchemaError):
        merge_units(spec, {**results, first: results[first].slice(0, 1)})


def test_write_read_roundtrip_and_metadata(reference, tmp_path) -> None:
    import pyarrow.parquet as pq

    out = write_certificate(reference, tmp_path / "cert", job_id="job-1")
    assert sorted(p.name for p in out.iterdir()) == [
        "job.toml",
        "lmi.parquet",
        "manifest.json",
        "regions.parquet",
        "samples.parquet",
    ]
    assert (out / "job.toml").read_text() == reference.spec.text
    data = read_certificate(out)
    assert tables_equal(data, reference)
    assert data.spec.sha256 == reference.spec.sha256
    meta = pq.read_schema(out / "regions.parquet").metadata
    assert meta[b"bpicert.schema_version"] == str(SCHEMA_VERSION).encode()
    assert meta[b"bpicert.job_id"] == b"job-1"
    assert meta[b"bpicert.seed"] == b"20261213"
    assert meta[b"bpicert.spec"].decode() == reference.spec.text
    # plain pandas reads it too
    import pandas as pd

    assert len(pd.read_parquet(out / "samples.parquet")) == reference.n_samples
    # replacing an existing certificate leaves no temp dirs behind
    write_certificate(reference, out, job_id="job-2")
    assert read_certificate(out).metadata["job_id"] == "job-2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cert"]


def test_refuses_to_overwrite_what_is_not_a_certificate(reference, tmp_path) -> None:
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("x")
    with pytest.raises(SpecError):
        write_certificate(reference, tmp_path / "precious", job_id="j")
    assert (tmp_path / "precious" / "thesis.tex").exists()


def test_future_schema_version_is_refused(reference, tmp_path) -> None:
    from dataclasses import replace

    from bpicert.shared.mc.manifest import Manifest

    out = write_certificate(reference, tmp_path / "cert", job_id="j")
    path = out / "manifest.json"
    manifest = Manifest.from_bytes(path.read_bytes(), path)
    path.write_bytes(replace(manifest, schema_version=SCHEMA_VERSION + 1).to_bytes())
    with pytest.raises(SchemaError, match="newer"):
        read_certificate(out)


def test_tables_equal_sees_a_changed_value(reference) -> None:
    from dataclasses import replace

    col = reference.samples.column("max_abs_err_rad").to_numpy().copy()
    col[3] += 1e-12
    i = reference.samples.schema.get_field_index("max_abs_err_rad")
    changed = replace(
        reference, samples=reference.samples.set_column(i, "max_abs_err_rad", pa.array(col))
    )
    assert not tables_equal(changed, reference)


def test_a_failed_write_leaves_no_partial_certificate(reference, tmp_path, monkeypatch) -> None:
    import pyarrow.parquet as pq

    real = pq.write_table

    def failing(table, where, **kw):
        if str(where).endswith("lmi.parquet"):
            raise OSError("disk full")
        return real(table, where, **kw)

    monkeypatch.setattr(pq, "write_table", failing)
    with pytest.raises(OSError, match="disk full"):
        write_certificate(reference, tmp_path / "cert", job_id="j")
    assert list(tmp_path.iterdir()) == []
    # an existing certificate survives a failed replacement untouched
    monkeypatch.setattr(pq, "write_table", real)
    out = write_certificate(reference, tmp_path / "cert", job_id="old")
    monkeypatch.setattr(pq, "write_table", failing)
    with pytest.raises(OSError):
        write_certificate(reference, out, job_id="new")
    monkeypatch.setattr(pq, "write_table", real)
    assert read_certificate(out).metadata["job_id"] == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cert"]


def _units_of(spec, data) -> dict[str, pa.Table]:
    """A refined certificate's samples and LMI rows split back into the units its job
    computed. The units are found by driving the refinement rule afresh (one range of a
    cell at a time, as run_local does); a unit's rows are the certificate's samples drawn
    where the unit's positions are drawn (the ancestor's stream at ``stream_level``, index
    ``stream_index``), whichever leaf holds them now."""
    from bpicert.shared.mc.sampling import cell_draws

    def path(cell_id: str) -> tuple[int, ...]:
        return tuple(int(x) for x in cell_id.split(".")[1:])

    names = ("fidelity", "controller", "cell", "cell_id", "stream_level", "stream_index")
    cols = {k: data.samples.column(k).to_pylist() for k in names}
    row_of = {}
    for i, (fid, ctrl, cell, leaf, level, index) in enumerate(zip(*cols.values(), strict=True)):
        row_of[fid, ctrl, cell, path(leaf)[:level], level, index] = i
    samples = data.samples.replace_schema_metadata(None)
    at = samples.schema.get_field_index("cell_id")
    samples = samples.set_column(at, "cell_id", samples.column(at).cast(pa.string()))
    results: dict[str, pa.Table] = {}
    trees = units_mod.job_trees(spec)
    for (_, fid, ctrl), tree in trees.items():
        while todo := tree.take():
            for cell, a, b in todo:
                unit = units_mod.sim_unit(spec, cell, fid, ctrl, a, b)
                draws = cell_draws(spec, cell, a, b)
                drawn = zip(draws.stream_level.tolist(), draws.stream_index.tolist(), strict=True)
                rows = [row_of[fid, ctrl, cell.index, cell.path[:lv], lv, ix] for lv, ix in drawn]
                t = samples.take(pa.array(rows, pa.int64()))
                t = t.set_column(t.schema.get_field_index("cell_id"), "cell_id",
                                 pa.array([cell.cell_id] * len(rows), pa.string()))  # fmt: skip
                t = t.set_column(t.schema.get_field_index("sample"), "sample",
                                 pa.array(np.arange(a, b, dtype=np.int32)))  # fmt: skip
                results[unit.unit_id] = t
                tree.feed(unit.cell_id, a, b, t.column("passed").to_numpy(zero_copy_only=False))
    lmi = data.lmi.to_pylist()
    wanted = units_mod.lmi_units(spec, trees)
    assert len(wanted) == len(lmi)
    for row, (_, unit) in zip(lmi, wanted, strict=True):
        results[unit.unit_id] = units_mod.rows_to_table([row])
    return results


def test_committed_nightly_baseline_is_consistent_with_the_code() -> None:
    """Split the baseline's own samples/lmi rows back into units and merge them again: the
    regions (verdicts, intervals, worst counterexamples, LMI columns) must come out the
    same, and every sample is used (the refinement rule, replayed, asks for exactly the
    trajectories the certificate holds)."""
    from pathlib import Path

    import pandas as pd

    base = Path(__file__).parent.parent / "jobs" / "baselines" / "nightly"
    data = read_certificate(base)
    spec = data.spec
    assert spec.refine.levels  # the nightly job refines: its units follow from its results
    results = _units_of(spec, data)
    assert sum(t.num_rows for u, t in results.items() if u.startswith("sim/")) == data.n_samples
    again = merge_units(spec, results)
    pd.testing.assert_frame_equal(again.regions.to_pandas(), data.regions_df, check_exact=True)
