"""Refined jobs with the real simulator: jobs/paper-edge.toml, reduced to seconds.

The same certificate in process whether each cell's next block is simulated only after
the previous one (run_local) or whole stages are handed out at once and come back in a
shuffled order; and a leaf's stored pass/fail is what a direct simulation of its own
sequence gives.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

import bpicert.shared.mc.work as work
from bpicert.shared.mc.criteria import evaluate
from bpicert.shared.mc.pipeline import merge_units, parse_spec, run_local, tables_equal
from bpicert.shared.mc.sampling import cell_samples, tree_of

EDGE = Path(__file__).parent.parent / "jobs" / "paper-edge.toml"


def _reduced() -> str:
    text = EDGE.read_text()
    doc = tomllib.loads(text)
    assert doc["refine"]["levels"] >= 3 and set(doc["controller"]) == {"bpi", "pi"}
    # a weaker (ε, δ), two levels and no LMI: a few hundred trajectories
    text = text.replace("epsilon = 0.05", "epsilon = 0.25").replace("delta = 1e-2", "delta = 0.1")
    text = text.replace("levels = 4", "levels = 2").replace("chunk = 64", "chunk = 16")
    return text.replace('notions = ["delay-margin"]', "notions = []")


@pytest.fixture(scope="module")
def edge():
    spec = parse_spec(_reduced())
    return spec, run_local(spec)


def test_paper_edge_refines_where_the_edge_is(edge) -> None:
    spec, cert = edge
    reg = cert.regions.to_pandas()
    assert reg.delta_cell.sum() <= spec.certify.delta
    for ctrl in ("bpi", "pi"):
        r = reg[reg.controller == ctrl]
        leaves = r[r.leaf]
        assert (leaves.verdict == "certified").any() and (leaves.verdict == "violated").any()
        assert r.level.max() == 2  # the edge is inside the envelope: split down to the bottom
        # long delays fail on their probe and are not split further
        top = leaves[leaves.delay_min_lo >= 8.0]
        assert len(top) and (top.verdict == "violated").all() and (top.n == 16).all()


def test_eager_shuffled_execution_gives_the_same_certificate(edge, results_eagerly) -> None:
    spec, cert = edge
    assert tables_equal(merge_units(spec, results_eagerly(spec, 1)), cert)


def test_a_leaf_holds_its_own_sequence_simulated(edge) -> None:
    """An independent path to one leaf's verdict data: draw the leaf's sequence from the
    seed and simulate it in one batch."""
    spec, cert = edge
    reg = cert.regions.to_pandas()
    smp = cert.samples.to_pandas()
    deep = reg[(reg.leaf) & (reg.level == 2) & (reg.controller == "pi")].iloc[0]
    mine = smp[(smp.cell_id == deep.cell_id) & (smp.controller == "pi")]
    params = cell_samples(spec, tree_of(spec).cell(deep.cell_id), 0, int(deep.n))
    cols = work.simulate_metrics(spec, "lfm", "pi", params)
    passed, _, _ = evaluate(cols, spec.criteria)
    np.testing.assert_array_equal(mine.passed.to_numpy(), passed)
    np.testing.assert_array_equal(mine.delay_min.to_numpy(), params["delay"])
