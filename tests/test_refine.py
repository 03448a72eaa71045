"""Adaptive refinement: cell ids and boxes, sequences with reuse, the rule, the tree.

The simulator is replaced by an analytic stand-in (``_edge``): a trajectory fails when
its delay exceeds a limit that grows with ROP (and is lower for PI), so each map has a
straight edge across the ROP × delay envelope. The real simulators run refined jobs in
test_refine_jobs.py.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator

import numpy as np
import pytest

import bpicert.shared.mc.work as work
from bpicert.services.messages import UNIT_ID_RE
from bpicert.shared.errors import SpecError, SpecErrors
from bpicert.shared.mc.envelope import PARAMETERS, parse_cell_id
from bpicert.shared.mc.pipeline import merge_units, parse_spec, run_local, tables_equal
from bpicert.shared.mc.refine import Leaf, Sample, Split, decide, unit_ranges
from bpicert.shared.mc.sampling import cell_draws, cell_samples, tree_of
from bpicert.shared.mc.verdict import Verdict

SPEC = """
name = "edge"
seed = {seed}
fidelity = "lfm"
controller = ["bpi", "pi"]

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}
turn = {{ uniform = ["-0.5 deg/100ft", "0.5 deg/100ft"] }}
gain_scale = {{ log_uniform = [0.5, 2.0] }}

[regions]
rop = 2
delay = 2

[certify]
epsilon = 0.1
delta = 0.05
chunk = {chunk}
{extra}
[refine]
levels = {levels}
{refine}
"""


def _spec(seed: int = 7, chunk: int = 16, levels: int = 2, refine: str = "", extra: str = ""):
    return parse_spec(
        SPEC.format(seed=seed, chunk=chunk, levels=levels, refine=refine, extra=extra)
    )


def _edge(spec, fidelity, controller, params):
    """Fails when delay > 4 min (3 for PI) + 3 min per m/min of ROP."""
    d = params["delay"]
    lim = (4.0 if controller == "bpi" else 3.0) + 3.0 * params["rop"]
    status = (d > lim).astype(np.int8)
    n = d.shape[0]
    return {
        "status": status,
        "max_abs_err_rad": 0.01 + 0.1 * status + 0.001 * d,
        "settle_min": np.full(n, 20.0),
        "overshoot": np.zeros(n),
        "saturated_min": np.zeros(n),
    }


@pytest.fixture(autouse=True)
def edge_simulator(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setattr(work, "simulate_metrics", _edge)
    yield


@pytest.fixture(scope="module")
def refined():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(work, "simulate_metrics", _edge)
        return run_local(_spec())


# -- spec -------------------------------------------------------------------------------


def test_refine_section_defaults_and_canonical_axes() -> None:
    spec = _spec(levels=0)
    assert spec.refine.levels == 0 and spec.refine.axes == ()
    spec = _spec(refine='axes = ["delay", "rop"]\nprobe = 8')
    assert spec.refine.axes == ("rop", "delay")  # region order, whatever the file's
    assert spec.refine.probe == 8
    assert _spec(refine='axes = ["delay"]').refine.axes == ("delay",)
    assert _spec().refine.axes == ("rop", "delay") and _spec().refine.probe == 16


@pytest.mark.parametrize(
    ("refine", "levels", "field", "what"),
    [
        ('axes = ["turn"]', 2, "refine.axes", "allowed"),
        ('axes = ["rop", "rop"]', 2, "refine.axes", "at most once"),
        ("axes = []", 2, "refine.axes", "non-empty"),
        ("", 9, "refine.levels", "0..8"),
        ("", -1, "refine.levels", "0..8"),
        ("probe = 0", 2, "refine.probe", "1..10000"),
        ("depth = 2", 2, "refine.depth", "unknown key"),
    ],
)
def test_bad_refine_names_field_value_and_allowed(refine, levels, field, what) -> None:
    with pytest.raises(SpecErrors) as info:
        _spec(levels=levels, refine=refine)
    errs = [e for e in info.value.errors if e.field == field]
    assert errs and what in errs[0].allowed, info.value.errors


def test_refinement_needs_region_axes_and_few_halvings() -> None:
    text = SPEC.format(seed=1, chunk=4, levels=2, refine="", extra="").replace(
        "rop = 2\ndelay = 2\n", ""
    )
    with pytest.raises(SpecErrors) as info:
        parse_spec(text)
    assert [e.field for e in info.value.errors] == ["refine.levels"]
    many = SPEC.format(seed=1, chunk=4, levels=8, refine="", extra="").replace(
        "rop = 2\ndelay = 2\n", "rop = 2\ndelay = 2\nturn = 2\ngain_scale = 2\n"
    )
    with pytest.raises(SpecErrors, match="at most 24 halvings"):
        parse_spec(many)


def test_delta_ledger_per_level_by_hand() -> None:
    spec = _spec()  # 2 maps, 4 grid cells, levels 2, d = 2
    for level in range(3):
        want = 0.05 / (2 * 3 * 4 * 4**level)
        assert spec.delta_at(level) == pytest.approx(want, rel=1e-15)
        n = math.ceil(math.log(1 / want) / -math.log(0.9))
        assert spec.n_required_at(level) == n
    # without refinement: δ over both maps' 4 cells
    assert _spec(levels=0).delta_cell == pytest.approx(0.05 / 8)
    # the union bound over every cell that could exist sums to δ exactly
    total = sum(
        spec.n_maps * tree_of(spec).possible_cells(lv) * spec.delta_at(lv) for lv in range(3)
    )
    assert total == pytest.approx(0.05, rel=1e-12)


# -- cells and boxes ----------------------------------------------------------------------


def test_cell_ids_parse_only_in_canonical_spelling() -> None:
    assert parse_cell_id("c003.2.1") == (3, (2, 1))
    assert parse_cell_id("c1000") == (1000, ())
    for bad in ("c3", "c003.", "c003..1", "c003.01", "c003.-1", "x003", "c003.2a", ""):
        with pytest.raises(ValueError):
            parse_cell_id(bad)
    tree = tree_of(_spec())
    for bad in ("c004", "c000.4", "c000.0.0.0.0x"):
        with pytest.raises(ValueError):
            tree.cell(bad)


def test_children_tile_their_parent_exactly() -> None:
    spec = _spec()
    tree = tree_of(spec)
    for cell_id in ("c000", "c003.1", "c002.3"):
        parent = tree.cell(cell_id)
        kids = tree.children(parent)
        assert [k.cell_id for k in kids] == [f"{cell_id}.{i}" for i in range(4)]
        (_, plo, phi), (_, qlo, qhi) = parent.bounds
        mr, md = tree.midpoints(parent)
        assert mr == pytest.approx(0.5 * (plo + phi), rel=1e-15)
        # child 2 = upper ROP half, lower delay half (the first refined axis is the high bit)
        assert kids[2].bounds == (("rop", mr, phi), ("delay", qlo, md))
        assert kids[0].bounds[0][1] == plo and kids[3].bounds[1][2] == qhi  # bitwise
        # a box is computable from its id alone
        assert tree.cell(kids[1].cell_id) == kids[1]
    # a grandchild's outer edges are its grandparent's, bit for bit
    g = tree.cell("c001.3.3")
    assert g.box("rop")[1] == tree.cell("c001").box("rop")[1]
    assert g.box("delay")[1] == tree.cell("c001").box("delay")[1]


def test_log_uniform_axes_split_geometrically() -> None:
    text = SPEC.format(seed=1, chunk=4, levels=1, refine="", extra="").replace(
        "rop = 2\ndelay = 2\n", "gain_scale = 1\n"
    )
    spec = parse_spec(text)
    tree = tree_of(spec)
    lo, hi = tree.children(tree.cell("c000"))[0].box("gain_scale")
    assert (lo, hi) == (0.5, pytest.approx(1.0, rel=1e-15))  # sqrt(0.5 · 2)


# -- sequences ---------------------------------------------------------------------------


def test_grid_cell_slices_equal_one_direct_draw() -> None:
    """The jump-ahead slice is the stream itself: an independent draw of the whole
    stream (numpy's documented default_rng(SeedSequence)) sliced gives the same."""
    spec = _spec(levels=0, chunk=5)
    cell = tree_of(spec).cell("c002")
    n = spec.samples_per_cell
    ss = np.random.SeedSequence(entropy=7, spawn_key=(2, list(PARAMETERS).index("delay")))
    u = np.random.default_rng(ss).random(n)
    lo, hi = cell.box("delay")
    want = lo + (hi - lo) * u
    got = np.concatenate([cell_samples(spec, cell, a, min(a + 7, n))["delay"] for a in
                          range(0, n, 7)])  # fmt: skip
    np.testing.assert_array_equal(got, want)


def test_child_sequence_is_parents_in_box_samples_then_its_own() -> None:
    spec = _spec()
    tree = tree_of(spec)
    parent = tree.cell("c001")
    n_parent = spec.n_cert_at(0)
    whole = cell_draws(spec, parent, 0, n_parent)
    for child in tree.children(parent):
        inside = np.ones(n_parent, bool)
        for axis in ("rop", "delay"):
            lo, hi = child.box(axis)
            top = hi == parent.box(axis)[1]
            v = whole.params[axis]
            inside &= (v >= lo) & ((v <= hi) if top else (v < hi))
        seq = cell_draws(spec, child)
        k = int(inside.sum())
        assert 0 < k < len(seq) == spec.n_cert_at(1)
        for name in whole.params:
            np.testing.assert_array_equal(seq.params[name][:k], whole.params[name][inside])
        assert (seq.stream_level[:k] == 0).all() and (seq.stream_level[k:] == 1).all()
        np.testing.assert_array_equal(seq.stream_index[:k], np.flatnonzero(inside))
        np.testing.assert_array_equal(seq.stream_index[k:], np.arange(len(seq) - k))
        for axis in ("rop", "delay"):
            lo, hi = child.box(axis)
            assert ((seq.params[axis] >= lo) & (seq.params[axis] <= hi)).all()
        # any slice of the sequence is the same values
        for a, b in ((0, 3), (k - 1, k + 2), (k + 5, len(seq))):
            part = cell_draws(spec, child, a, b)
            np.testing.assert_array_equal(part.params["turn"], seq.params["turn"][a:b])


def test_refined_sequences_are_draws_from_the_restricted_distribution() -> None:
    """Pooled over seeds, a level-2 cell's sequence (reused head and fresh tail alike)
    is uniform on its box in ROP and delay, log-uniform in gain_scale, and the reused
    head is not shifted against the tail."""
    from scipy import stats

    heads, tails = [], []
    for seed in range(40):
        spec = _spec(seed=seed)
        tree = tree_of(spec)
        cell = tree.cell("c003.1.2")
        k = int((cell_draws(spec, cell).stream_level < 2).sum())
        d = cell_draws(spec, cell)
        lo, hi = cell.box("delay")
        u = (d.params["delay"] - lo) / (hi - lo)
        heads.append(u[:k])
        tails.append(u[k:])
        g = d.params["gain_scale"]
        assert stats.kstest(g, stats.loguniform(0.5, 2.0).cdf).pvalue > 1e-4
    head, tail = np.concatenate(heads), np.concatenate(tails)
    assert len(head) > 300 and len(tail) > 300
    assert stats.kstest(head, "uniform").pvalue > 1e-3
    assert stats.kstest(tail, "uniform").pvalue > 1e-3
    assert stats.ks_2samp(head, tail).pvalue > 1e-3


# -- the rule ----------------------------------------------------------------------------


def _p(s: str) -> np.ndarray:
    return np.array([c == "." for c in s], bool)  # "." pass, "x" fail


def test_rule_by_hand() -> None:
    spec = _spec(chunk=4, refine="probe = 4")
    n0 = 4
    # ln(1/δ_cell)/ln(1/0.9) with δ_cell = 0.05 / (2 · 3 · 4 · 4^level): 58.6, 71.7, 84.9
    assert [spec.n_cert_at(lv) for lv in range(3)] == [59, 72, 85]
    assert decide(spec, 0, 0, _p("...")) == Sample(n0)
    assert decide(spec, 0, 0, _p("xxxx")) == Leaf(Verdict.VIOLATED, 4)  # all fail: not split
    assert decide(spec, 0, 0, _p("x...")) == Split(4)
    assert decide(spec, 2, 0, _p("x...")) == Leaf(Verdict.VIOLATED, 4)  # deepest level
    assert decide(spec, 0, 0, _p("....")) == Sample(59)
    # a failure in the body ends the cell at the end of its block (blocks of 4 from n0)
    assert decide(spec, 0, 0, _p("...." + "....." + "...")) == Sample(59)
    assert decide(spec, 0, 0, _p("...." + "....x...")) == Split(12)
    # … only once every earlier block is known: here the block [8, 12) is incomplete
    assert decide(spec, 0, 0, _p("...." + "....x.")) == Sample(12)
    assert decide(spec, 0, 0, _p("." * 58)) == Sample(59)
    assert decide(spec, 0, 0, _p("." * 59)) == Leaf(Verdict.CERTIFIED, 59)
    # 9 inherited samples are one block: a failure among them decides at once
    assert decide(spec, 1, 9, _p("....." + "x...")) == Split(9)
    assert decide(spec, 1, 9, _p("." * 9)) == Sample(72)
    # the body's blocks start at the inherited count: [9, 13), [13, 17), …
    assert decide(spec, 1, 9, _p("." * 13 + "x...")) == Split(17)
    assert unit_ranges(spec, 1, 9)[:2] == [(9, 13), (13, 17)]
    assert unit_ranges(spec, 1, 2)[:2] == [(2, 4), (4, 8)]  # probe rest, then the body
    # fewer samples than the certification count: inconclusive, never certified
    low = _spec(chunk=4, extra="samples_per_cell = 20\n")
    assert decide(low, 0, 0, _p("." * 20)) == Leaf(Verdict.INCONCLUSIVE, 20)


def test_rule_without_refinement_is_the_grid() -> None:
    spec = _spec(levels=0, chunk=4)
    n = spec.samples_per_cell
    assert decide(spec, 0, 0, _p("xxxx")) == Sample(n)  # no probe, no early stop
    assert decide(spec, 0, 0, _p("x" * n)) == Leaf(Verdict.VIOLATED, n)
    assert decide(spec, 0, 0, _p("." * n)) == Leaf(Verdict.CERTIFIED, n)


# -- the tree, determinism, the certificate ---------------------------------------------


@pytest.mark.parametrize("order_seed", [0, 1])
def test_eager_shuffled_scheduling_gives_the_same_certificate(
    refined, order_seed, results_eagerly
) -> None:
    spec = _spec()
    results = results_eagerly(spec, order_seed)
    n_lazy = refined.n_samples
    sims = sum(t.num_rows for uid, t in results.items() if uid.startswith("sim/"))
    assert sims >= n_lazy  # eager work may be simulated past a decision, then dropped
    cert = merge_units(spec, results)
    assert tables_equal(cert, refined)
    # the order the results are handed to the merge does not matter either
    items = list(results.items())
    random.Random(order_seed).shuffle(items)
    assert tables_equal(merge_units(spec, dict(items)), refined)


def test_every_trajectory_once_under_its_leaf_and_the_leaves_tile(refined) -> None:
    spec = refined.spec
    reg = refined.regions.to_pandas()
    smp = refined.samples.to_pandas()
    tree = tree_of(spec)
    env = spec.envelope
    area = env["rop"].width * env["delay"].width
    for ctrl in spec.controller:
        r = reg[reg.controller == ctrl]
        leaves = r[r.leaf]
        s = smp[smp.controller == ctrl]
        # each trajectory is listed once: (grid cell, drawing stream, index) is unique
        owner = [
            ".".join(cid.split(".")[: lv + 1])
            for cid, lv in zip(s.cell_id, s.stream_level, strict=True)
        ]
        key = list(zip(owner, s.stream_index, strict=True))
        assert len(set(key)) == len(key)
        assert set(s.cell_id) <= set(leaves.cell_id)
        assert leaves.n.sum() == len(s)
        for _, lf in leaves.iterrows():
            mine = s[s.cell_id == lf.cell_id]
            assert len(mine) == lf.n and (mine["sample"].to_numpy() == np.arange(lf.n)).all()
            assert int((~mine.passed).sum()) == lf.failures
            for col in ("rop_m_per_min", "delay_min"):
                v = mine[col]
                assert ((v >= lf[f"{col}_lo"]) & (v <= lf[f"{col}_hi"])).all()
            # the samples are the leaf's own sequence, recomputed from the seed
            want = cell_samples(spec, tree.cell(lf.cell_id), 0, lf.n)
            np.testing.assert_array_equal(mine["delay_min"].to_numpy(), want["delay"])
        # the leaves tile the envelope: areas add up and no two overlap
        boxes = leaves[["rop_m_per_min_lo", "rop_m_per_min_hi", "delay_min_lo",
                        "delay_min_hi"]].to_numpy()  # fmt: skip
        total = ((boxes[:, 1] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 2])).sum()
        assert total == pytest.approx(area, rel=1e-12)
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                ox = min(a[1], b[1]) - max(a[0], b[0])
                oy = min(a[3], b[3]) - max(a[2], b[2])
                assert ox <= 1e-12 or oy <= 1e-12
        # parents: every non-root row's parent is a split row of the same map
        split = set(r[~r.leaf].cell_id)
        assert (r[~r.leaf].verdict == "split").all()
        assert all(p in split for p in r.parent.dropna())
        assert set(r[r.level == 0].cell_id) == {f"c{i:03d}" for i in range(4)}


def test_refined_map_finds_the_edge_and_the_ledger_holds(refined) -> None:
    spec = refined.spec
    reg = refined.regions.to_pandas()
    # the δ every row was tested at sums to at most δ (rows ⊆ the cells that could exist)
    assert reg.delta_cell.sum() <= spec.certify.delta
    for _, r in reg.iterrows():
        assert r.delta_cell == spec.delta_at(r.level)
        assert r.ci_level == 1 - r.delta_cell
    cert = reg[reg.verdict == "certified"]
    assert (cert.fail_rate_hi <= spec.certify.epsilon).all() and (cert.failures == 0).all()
    assert (cert.n == cert.n_required).all()
    # refinement happened where the edge is, down to level 2, on both maps
    for ctrl in ("bpi", "pi"):
        r = reg[reg.controller == ctrl]
        assert r.level.max() == 2 and (r.verdict == "certified").any()
        assert (r.verdict == "violated").any()
    # every certified leaf's true failure rate (the area beyond the edge, integrated on
    # a fine grid; ROP and delay are uniform) is at most ε
    for _, r in cert.iterrows():
        rop = np.linspace(r.rop_m_per_min_lo, r.rop_m_per_min_hi, 801)
        d = np.linspace(r.delay_min_lo, r.delay_min_hi, 801)
        lim = (4.0 if r.controller == "bpi" else 3.0) + 3.0 * rop
        assert (d[:, None] > lim[None, :]).mean() <= spec.certify.epsilon
    # split rows carry no LMI verdict; leaves do
    assert reg[~reg.leaf].lmi_certified.isna().all()


def test_refined_unit_ids_are_pure_parseable_and_on_the_wire(refined, results_eagerly) -> None:
    spec = refined.spec
    ids = list(results_eagerly(spec, 3))
    assert any(i.startswith("sim/c001.") for i in ids)
    for uid in ids:
        assert UNIT_ID_RE.match(uid), uid
        u = work.unit_of(spec, uid)
        assert u.unit_id == uid
    for bad in (
        "sim/c001.2/lfm/bpi/s0:00-16",  # not canonical
        "sim/c001.2/lfm/bpi/s1:0-16",  # wrong stage
        "sim/c001.2/lfm/bpi/s0:0-17",  # crosses the probe's end
        "sim/c001.2/lfm/bpi/s1:20-30",  # not a whole chunk, not at the end
        "sim/c001.2/hfm/bpi/s0:0-16",  # not a fidelity of the job
        "sim/c001.4/lfm/bpi/s0:0-16",  # no child 4 in 2-D
        "sim/c001.0.0.0/lfm/bpi/s0:0-16",  # deeper than levels
        "sim/c001/lfm/bpi/k00",  # the unrefined form
        "lmi/c001.2/bpi/quadratic-polytope/0",  # not a notion of the job
    ):
        with pytest.raises(SpecError) as info:
            work.unit_of(spec, bad)
        assert info.value.field == "unit_id"


def test_merge_refuses_missing_and_foreign_units(refined, results_eagerly) -> None:
    spec = refined.spec
    results = results_eagerly(spec, 5)
    deep = sorted(u for u in results if u.startswith("sim/c001.0."))[0]
    # a unit the replay needs is missing
    missing = {k: v for k, v in results.items() if k != "sim/c001/lfm/bpi/s0:0-16"}
    with pytest.raises(SpecError, match="missing 1: sim/c001/lfm/bpi/s0:0-16"):
        merge_units(spec, missing)
    with pytest.raises(SpecError, match="not in the plan"):
        merge_units(spec, {**results, "sim/c000.0/lfm/bpi/s0:0-16": results[deep]})
    with pytest.raises(SpecError, match="not in the plan"):
        merge_units(spec, {**results, "lmi/c000/bpi/delay-margin/0": results[deep]})


def test_a_refined_job_has_no_plan_fixed_at_submit() -> None:
    """plan_units/plan_groups refuse it in one line, naming where it starts instead: its
    first units, the grid cells' probes."""
    spec = _spec()
    for plan in (work.plan_units, work.plan_groups):
        with pytest.raises(SpecError) as info:
            plan(spec)
        assert info.value.field == "refine.levels" and "first_units" in info.value.allowed
    first = [u.unit_id for u in work.first_units(spec)]
    assert first[:2] == ["sim/c000/lfm/bpi/s0:0-16", "sim/c000/lfm/pi/s0:0-16"]
    assert len(first) == 4 * 2


def test_levels_zero_is_the_grid(refined) -> None:
    """levels = 0: today's units, every cell sampled to N (no probe, no early stop)."""
    spec = _spec(levels=0)
    cert = run_local(spec)
    reg = cert.regions.to_pandas()
    assert len(reg) == 8 and reg.leaf.all() and (reg.level == 0).all()
    assert (reg.n == spec.samples_per_cell).all() and reg.parent.isna().all()
    assert all(u.startswith("sim/c0") and u.split("/")[-1].startswith("k") for u in
               (x.unit_id for x in work.plan_units(spec)))  # fmt: skip
    assert reg.delta_cell.sum() == pytest.approx(0.05)
