"""Refined jobs on the service: the aggregator grows the job as cells are decided.

First without a network: the ledger keeps a refined job's units as one-unit ranges,
:class:`~bpicert.services.growth.JobGrowth` asks for the same units whatever order the
results come in (and whatever it is fed again after a restart), and its work per result
does not grow with the job. Then over real Zenoh with the real simulator: the certificate
of a refined job is the in-process one for 1 and 2 workers, after a worker and the
coordinator are SIGKILLed just as a parent's children are being planned, and after the
aggregator is.
"""

from __future__ import annotations

import random
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bpicert.services.growth import JobGrowth
from bpicert.services.ledger import Ledger, RangePlan
from bpicert.shared.mc import work
from bpicert.shared.mc.pipeline import merge_units, parse_spec, run_local, tables_equal

REPO = Path(__file__).resolve().parent.parent

#: jobs/paper-edge.toml reduced to seconds: the delay edge (near 6 min for these ROPs)
#: inside the second of two delay cells, refined two levels along delay
EDGE = """
name = "edge-small"
seed = 20261213
fidelity = "lfm"
controller = ["bpi", "pi"]

[tool]
kdls = "8 deg/100ft"

[gains]
kpi = 8.594367
kii = 0.5729578
kpa = 7.448451
kia = 0.5729578
compensator_terms = 3
saturate = true

[scenario]
azi0 = "30 deg"
step_inc = "0.015 rad"
step_azi = "0.015 rad"
horizon = "400 min"

[envelope]
rop = { uniform = ["250 ft/h", "350 ft/h"] }
delay = { uniform = ["0 min", "10 min"] }
inc0 = { uniform = ["30 deg", "60 deg"] }
drop = { uniform = ["0 deg/100ft", "1 deg/100ft"] }
turn = { uniform = ["-0.5 deg/100ft", "0.5 deg/100ft"] }

[regions]
delay = 2

[criteria]
settle_band = 0.1
settle_within = "300 min"
max_overshoot = 0.75
max_abs_err = "0.1 rad"

[certify]
epsilon = 0.25
delta = 0.1
chunk = 4

[refine]
levels = 2
axes = ["delay"]
probe = 4

[lmi]
notions = ["delay-margin"]
"""

#: a synthetic job for JobGrowth alone: its pass/fail is made up (``_passed``)
GRID = """
name = "grid"
seed = 3
fidelity = "lfm"
controller = ["bpi", "pi"]

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}

[regions]
rop = {cells}
delay = 2

[certify]
epsilon = 0.1
delta = 0.05
chunk = 8

[refine]
levels = 2
axes = ["delay"]

[lmi]
notions = []
"""


def _passed(unit: work.Unit, spec) -> np.ndarray:
    """Made-up pass/fail, the same for every ROP column: where its cell reaches past
    5 min of delay, the sample at position 23 of a cell's sequence fails (in the second
    block of the body, so the blocks after it are skipped)."""
    from bpicert.shared.mc.sampling import tree_of

    cell = tree_of(spec).cell(unit.cell_id)
    hi = dict((a, h) for a, _, h in cell.bounds)["delay"]
    pos = np.arange(unit.start, unit.stop)
    return ~((hi > 5.0) & (pos % 29 == 23))


def _drive(spec, order: random.Random | None, results=None):
    """Run a job through JobGrowth and a set-based stand-in for the ledger: the units it
    adds, the ones it skips, the units computed (in completion order)."""
    growth = JobGrowth(spec)
    queue = [u.unit_id for u in work.first_units(spec)]
    known, skipped, done = set(queue), set(), []
    while queue:
        uid = queue.pop(order.randrange(len(queue)) if order else 0)
        if uid in skipped:
            continue
        done.append(uid)
        unit = work.unit_of(spec, uid)
        if unit.kind == "sim":
            passed = (
                _passed(unit, spec)
                if results is None
                else results[uid].column("passed").to_numpy(zero_copy_only=False)
            )
        else:
            passed = None
        growth.feed(uid, passed)
        add, skip = growth.drain()
        assert set(skip) <= known, "told to skip a unit it never asked for"
        skipped |= set(skip)
        for u in add:
            if u.unit_id not in known:
                known.add(u.unit_id)
                queue.append(u.unit_id)
    assert growth.done
    return known, skipped, done


def test_a_refined_job_is_one_unit_ranges_in_the_ledger(tmp_path: Path) -> None:
    """Refined ids parse to (prefix, index): ``…/s1:144-`` + 176; an id without trailing
    digits is its own prefix (width 0). They are leased, added, skipped and completed as
    any unit, re-adding one is a no-op, and the job completes when nothing is open."""
    sim = RangePlan.of_unit("sim", "sim/c003.2/lfm/bpi/s1:144-176", 32)
    assert (sim.id_prefix, sim.id_width, sim.first, sim.count) == (
        "sim/c003.2/lfm/bpi/s1:144-", 3, 176, 1
    )  # fmt: skip
    assert sim.unit_id(176) == "sim/c003.2/lfm/bpi/s1:144-176"
    lmi = RangePlan.of_unit("lmi", "lmi/c003.2/bpi/delay-margin", 0)
    assert (lmi.id_prefix, lmi.id_width, lmi.first) == ("lmi/c003.2/bpi/delay-margin", 0, 0)
    lg = Ledger(tmp_path / "l.sqlite3")
    try:
        first = [RangePlan.of_unit("sim", f"sim/c00{i}/lfm/bpi/s0:0-4", 4) for i in range(2)]
        lg.submit("edge-00000000-000000", name="edge", spec_text="", sha256="", ranges=first)
        got = [g.unit_id for g in lg.lease("w", 10)]
        assert got == ["sim/c000/lfm/bpi/s0:0-4", "sim/c001/lfm/bpi/s0:0-4"]
        kids = [
            RangePlan.of_unit("sim", "sim/c001.0/lfm/bpi/s1:4-8", 4),
            RangePlan.of_unit("sim", "sim/c001.0/lfm/bpi/s1:8-10", 2),
        ]
        out = lg.units_done("edge-00000000-000000", got[:1], add=[*kids, lmi])
        assert (out.state, out.added) == ("running", 3)
        again = lg.units_done("edge-00000000-000000", got[:1], add=[*kids, lmi])
        assert again.added == 0 and again.ignored == (got[0],)
        job = lg.jobs("edge-00000000-000000")[0]
        assert (job.units_total, job.samples_total) == (5, 14)
        # the unit an earlier block made moot is skipped before anyone leases it
        out = lg.units_done("edge-00000000-000000", got[1:], skip=["sim/c001.0/lfm/bpi/s1:8-10"])
        assert out.skipped == 1
        rest = [g.unit_id for g in lg.lease("w", 10)]
        assert rest == ["sim/c001.0/lfm/bpi/s1:4-8", "lmi/c003.2/bpi/delay-margin"]
        assert lg.units_done("edge-00000000-000000", rest).complete
        assert lg.audit("edge-00000000-000000")["skipped"] == 1
    finally:
        lg.close()


def test_growth_asks_for_the_same_units_in_any_order_and_again_after_a_restart() -> None:
    spec = parse_spec(GRID.format(cells=2))
    ref_known, ref_skipped, ref_done = _drive(spec, None)
    assert len(ref_known) > len(work.first_units(spec)) + 4 and ref_skipped  # it refines
    for seed in range(4):
        known, skipped, done = _drive(spec, random.Random(seed))
        # what is asked for, and what is needed, does not depend on the order; a
        # shuffled run may compute a unit a decision then made moot, never miss one
        assert known | skipped == ref_known | ref_skipped
        needed = set(ref_done) - ref_skipped
        assert needed <= set(done)
    # a restarted aggregator fed the log (in the order persisted) asks for nothing new
    again = JobGrowth(spec)
    asked = set()
    for uid in ref_done:
        unit = work.unit_of(spec, uid)
        again.feed(uid, _passed(unit, spec) if unit.kind == "sim" else None)
        add, skip = again.drain()
        asked |= {u.unit_id for u in add} | set(skip)
    assert again.done and asked <= ref_known


def test_growth_work_per_result_does_not_grow_with_the_job() -> None:
    """Python calls per fed result, counted (not timed), for jobs of 1, 10 and 100 times
    the cells: equal. A scan of the trees, the cells or the results so far per result
    would make them grow."""

    def calls_per_unit(cells: int) -> float:
        spec = parse_spec(GRID.format(cells=cells))
        growth = JobGrowth(spec)
        queue = [u.unit_id for u in work.first_units(spec)]
        passed = {}
        n = calls = 0

        def count(frame, event, arg):
            nonlocal calls
            if event == "call":
                calls += 1

        while queue:
            uid = queue.pop(0)
            unit = work.unit_of(spec, uid)
            passed = _passed(unit, spec)
            sys.setprofile(count)
            try:
                growth.feed(uid, passed)
                add, skip = growth.drain()
            finally:
                sys.setprofile(None)
            n += 1
            queue += [u.unit_id for u in add if u.unit_id not in skip]
            queue = [q for q in queue if q not in set(skip)]
        assert growth.done
        return calls / n

    base, ten, hundred = calls_per_unit(1), calls_per_unit(10), calls_per_unit(100)
    # the first cells pay for memoised lookups (the cell tree, the id parser's tables)
    assert ten <= base and hundred == pytest.approx(ten, rel=0.01), (base, ten, hundred)


def test_growth_gives_run_local_s_certificate_with_the_real_simulator() -> None:
    """Fed in a shuffled order the real units of a small refined job, the units the
    growth asks for merge into run_local's certificate."""
    spec = parse_spec(EDGE.replace('notions = ["delay-margin"]', "notions = []"))
    cache: dict = {}

    def compute(s, uid):
        if uid not in cache:
            cache[uid] = work.compute_unit(s, uid)
        return cache[uid]

    ref = run_local(spec, compute=compute)
    known, _, done = _drive(spec, random.Random(5), results=_Lazy(spec, compute))
    cert = merge_units(spec, {u: compute(spec, u) for u in done})
    assert tables_equal(cert, ref)
    assert (cert.regions.to_pandas().level == 2).any()  # the edge was refined


class _Lazy(dict):
    def __init__(self, spec, compute) -> None:
        super().__init__()
        self.spec, self.compute = spec, compute

    def __getitem__(self, uid):
        return self.compute(self.spec, uid)


# -- over Zenoh ---------------------------------------------------------------------------

LAUNCH = "import sys; from bpicert.services.cli import main; sys.exit(main(sys.argv[1:]))"
COMPUTE = "svc_test_compute:compute_unit"
SLOW = {"BPICERT_TEST_UNIT_SLEEP": "0.3"}  # units long enough to be hit mid-way
SUBMITTED = re.compile(r"^job \S+: (\d+) units, \d+ samples$", re.M)
SUMMARY = re.compile(r"^\S+: done, (\d+)/(\d+) units(?: \((\d+) skipped\))?, \d+ samples", re.M)


@pytest.fixture(scope="module")
def edge_job(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("edge") / "edge-small.toml"
    path.write_text(EDGE)
    return path


@pytest.fixture(scope="module")
def edge_reference(edge_job: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The certificate of ``bpicert run --in-process`` (run_local: one block per cell
    at a time, nothing simulated past a decision)."""
    out = tmp_path_factory.mktemp("edge-ref") / "cert"
    res = subprocess.run(
        [sys.executable, "-c", LAUNCH, "run", "--in-process", str(edge_job), "--out", str(out)],
        capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def _refined(procs, name: str) -> list[dict]:
    return [e for e in procs.events(name) if e.get("event") == "units-refined"]


def _wait_refined(procs, name: str, after: int, *, cells: bool = False) -> dict:
    """The first ``units-refined`` event of ``name`` after its first ``after``; with
    ``cells``, one that planned new cells (a parent's children)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        events = _refined(procs, name)
        for i, e in enumerate(events[after:], after):
            prev = events[i - 1]["cells"] if i else 0
            if not cells or e["cells"] > prev:
                return e | {"index": i}
        time.sleep(0.02)
    raise AssertionError(f"{name}: no units-refined after {after}: {procs.tail(name)}")


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_refined_job_on_one_and_two_workers_is_the_in_process_certificate(
    procs, edge_job, edge_reference, identical_certificates
) -> None:
    for n in (1, 2):
        out = procs.root / f"workers-{n}"
        res = procs.run(
            "run", str(edge_job), "--workers", str(n), "--out", str(out), "--compute", COMPUTE
        )
        assert res.returncode == 0, res.stderr[-3000:]
        identical_certificates(out, edge_reference)
        # the job grew from its probes while it ran; skipped units count as finished
        first = int(SUBMITTED.search(res.stderr).group(1))
        done, total, skipped = SUMMARY.search(res.stderr).groups()
        assert first == len(work.first_units(parse_spec(EDGE)))
        assert int(total) > first and int(done) + int(skipped or 0) == int(total)


@pytest.mark.zenoh
@pytest.mark.slow
def test_sigkill_of_a_worker_and_of_the_coordinator_while_children_are_planned(
    cluster, procs, edge_job, edge_reference, identical_certificates
) -> None:
    cluster.router()
    cluster.coordinator("--lease-seconds", "3")
    cluster.aggregator()
    for i in range(2):
        cluster.worker(i, env=SLOW)
    job_id = cluster.submit(edge_job)
    # a cell was decided and split: its children are on their way to the coordinator
    split = _wait_refined(procs, "aggregator", 0, cells=True)
    procs.kill("worker-0")
    nxt = _wait_refined(procs, "aggregator", split["index"] + 1)
    procs.kill("coordinator")
    cluster.coordinator("--lease-seconds", "3", name="coordinator-2")
    job = cluster.wait(job_id)
    assert job.state == "done", job.reason
    identical_certificates(job.certificate, edge_reference)
    assert job.units_done + job.units_skipped == job.units_total
    # both kills hit a running job: the restarted coordinator still had units to lease
    assert any(e["event"] == "worker-gone" for e in procs.events("coordinator"))
    assert any(e["event"] == "units-leased" for e in procs.events("coordinator-2"))
    assert nxt["index"] > split["index"]


@pytest.mark.zenoh
@pytest.mark.slow
def test_sigkill_of_the_aggregator_while_children_are_planned(
    cluster, procs, edge_job, edge_reference, identical_certificates
) -> None:
    """The restarted aggregator rebuilds the trees from its log and asks again for what
    the first one asked (no-ops on the coordinator), then goes on."""
    cluster.router()
    cluster.coordinator("--lease-seconds", "3")
    cluster.aggregator()
    for i in range(2):
        cluster.worker(i, env=SLOW)
    job_id = cluster.submit(edge_job)
    _wait_refined(procs, "aggregator", 0, cells=True)
    procs.kill("aggregator")
    cluster.aggregator(name="aggregator-2")
    job = cluster.wait(job_id)
    assert job.state == "done", job.reason
    identical_certificates(job.certificate, edge_reference)
    ready = [e for e in procs.events("aggregator-2") if e["event"] == "ready"]
    assert ready[0]["reannounced"] >= 1
    assert _refined(procs, "aggregator-2")  # the log fed the trees again
    assert any(e["event"] == "results-persisted" for e in procs.events("aggregator-2"))
