"""The δ ledger holds under adaptive refinement, shown by simulation (docs/statistics.md §4).

A test-only "simulator" whose failure probability is a known function of the parameters
replaces the trajectories: a sample fails when an independent uniform (the envelope's
``turn``, which nothing else uses) falls below p(rop, delay). Everything else is the real
certification logic — the sequences with sample reuse, the refinement rule, the trees and
the ledger — run over many seeds. A *wrongly certified* leaf is a certified leaf whose
true failure probability under the envelope restricted to it exceeds ε; the claim is
P(any wrongly certified leaf) ≤ δ.

Two scenarios:

- **at the edge of the guarantee**: p = 1.02 ε everywhere, so every certified leaf is
  wrong and every cell can be evaluated: the union bound is nearly tight. The observed
  rate must stay ≤ δ, and the same harness with a ledger that forgets to split δ over
  the levels (each level spends δ) must exceed it — the test can fail.
- **a small bad box**: p = 1.5 ε on one small box and 0 elsewhere (a thin unsafe pocket
  that refinement must not certify over).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from bpicert.shared.mc.pipeline import parse_spec
from bpicert.shared.mc.refine import MapTree
from bpicert.shared.mc.sampling import cell_samples, tree_of

EPS = 0.1
DELTA = 0.25

SPEC = f"""
name = "ledger"
seed = 0
fidelity = "lfm"
controller = "bpi"

[envelope]
rop = {{ uniform = ["100 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "10 min"] }}
turn = {{ uniform = ["-0.5 deg/100ft", "0.5 deg/100ft"] }}

[regions]
rop = 1
delay = 1

[certify]
epsilon = {EPS}
delta = {DELTA}
chunk = 16

[refine]
levels = 2
"""

BASE = parse_spec(SPEC)
ENV = BASE.envelope


def _unit(name: str, x: np.ndarray) -> np.ndarray:
    """x as a fraction of its envelope range (the envelope is uniform on each axis)."""
    d = ENV[name]
    return (x - d.lo) / (d.hi - d.lo)


def _everywhere(r: np.ndarray, d: np.ndarray) -> np.ndarray:
    return np.full(r.shape, 1.02 * EPS)


#: the bad box, in fractions of the ROP and delay ranges
BOX = ((0.30, 0.42), (0.55, 0.70))


def _in_box(r: np.ndarray, d: np.ndarray) -> np.ndarray:
    (r0, r1), (d0, d1) = BOX
    return (r >= r0) & (r < r1) & (d >= d0) & (d < d1)


def _box(r: np.ndarray, d: np.ndarray) -> np.ndarray:
    return np.where(_in_box(r, d), 1.5 * EPS, 0.0)


def _true_rate(scenario, bounds: dict[str, tuple[float, float]]) -> float:
    """The failure probability of a leaf: p averaged over its box (exact for the
    constant scenario, by the overlap area for the box)."""
    (r_lo, r_hi), (d_lo, d_hi) = (
        tuple(_unit(a, np.array(bounds[a])).tolist()) for a in ("rop", "delay")
    )
    if scenario is _everywhere:
        return 1.02 * EPS
    (r0, r1), (d0, d1) = BOX
    ov = max(0.0, min(r_hi, r1) - max(r_lo, r0)) * max(0.0, min(d_hi, d1) - max(d_lo, d0))
    return 1.5 * EPS * ov / ((r_hi - r_lo) * (d_hi - d_lo))


def _run(spec, scenario) -> bool:
    """Certify one seed's job; True when some certified leaf is wrong."""
    tree = MapTree(spec, tree_of(spec).root(0))
    while not tree.done:
        for cell, a, b in tree.take():
            s = cell_samples(spec, cell, a, b)
            r, d = _unit("rop", s["rop"]), _unit("delay", s["delay"])
            u = _unit("turn", s["turn"])  # independent of rop and delay
            tree.feed(cell.cell_id, a, b, ~(u < scenario(r, d)))
    for leaf in tree.leaves():
        if leaf.verdict.value == "certified":
            bounds = {name: (lo, hi) for name, lo, hi in leaf.cell.bounds}
            if _true_rate(scenario, bounds) > EPS:
                return True
    return False


def _rate(scenario, runs: int, *, first_seed: int = 0, spec=BASE) -> float:
    bad = sum(_run(replace(spec, seed=first_seed + i), scenario) for i in range(runs))
    return bad / runs


def _upper(runs: int) -> float:
    """δ plus 3.5 binomial standard errors of a rate of δ over ``runs`` (the test's own
    sampling slack: a correct ledger fails this with probability < 3e-4)."""
    return DELTA + 3.5 * math.sqrt(DELTA * (1 - DELTA) / runs)


#: seeded runs of the edge scenario (about 11 ms each); 2,000 runs in all
RUNS = 1000


def test_refinement_ledger_at_the_edge_of_the_guarantee() -> None:
    rate = _rate(_everywhere, RUNS)
    # the guarantee: P(any wrongly certified leaf) ≤ δ (with the sampling slack of RUNS)
    assert rate <= _upper(RUNS), rate
    # and the bound is nearly tight here (0.175 of 0.25 observed), so a broken ledger
    # shows (next test)
    assert rate > 0.4 * DELTA, rate


def test_a_ledger_that_spends_delta_per_level_is_caught(monkeypatch) -> None:
    from bpicert.shared.mc.spec import JobSpec

    def per_level(self, level: int) -> float:  # forgets the (levels + 1) split
        return self.certify.delta / (self.n_cells * 4.0**level)

    monkeypatch.setattr(JobSpec, "delta_at", per_level)
    rate = _rate(_everywhere, RUNS // 2, first_seed=10_000)
    assert rate > _upper(RUNS // 2), rate


def test_a_small_bad_box_is_not_certified_over() -> None:
    rate = _rate(_box, RUNS // 2, first_seed=20_000)
    assert rate <= _upper(RUNS // 2), rate


def test_the_scenarios_failure_rates_are_what_the_test_assumes() -> None:
    """The harness itself: pooled over a grid cell's draws, the failure indicator has
    the stated probability (so "wrongly certified" is judged against the truth)."""
    fails = []
    for seed in range(200):
        s = cell_samples(replace(BASE, seed=seed), tree_of(BASE).root(0), 0, 24)
        u = _unit("turn", s["turn"])
        fails.append(u < 1.02 * EPS)
    f = np.concatenate(fails)
    assert abs(f.mean() - 1.02 * EPS) < 4 * math.sqrt(EPS * (1 - EPS) / f.size)
    # the box's true rate in a cell that contains it entirely is 1.5 ε
    assert _true_rate(_box, {"rop": (ENV["rop"].lo + 0.3 * ENV["rop"].width,
                                     ENV["rop"].lo + 0.42 * ENV["rop"].width),
                             "delay": (5.5, 7.0)}) == pytest.approx(1.5 * EPS)  # fmt: skip
