"""The certification service over real Zenoh: separate router, coordinator, aggregator
and worker processes on 127.0.0.1, with faults. Every run must end with the certificate
of ``bpicert run --workers 1`` — same samples, regions and lmi tables — with nothing lost
and no sample twice."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

SLOW = {"BPICERT_TEST_UNIT_SLEEP": "0.4"}  # each unit lasts long enough to be hit mid-way


def _assert_same_certificate(path: str | Path, reference: Path) -> None:
    from bpicert.shared.mc.pipeline import read_certificate, tables_equal

    got, ref = read_certificate(path), read_certificate(reference)
    keys = ["cell", "sample", "fidelity", "controller"]
    assert not got.samples_df.duplicated(keys).any(), "a sample appears twice"
    assert got.n_samples == ref.n_samples, "samples lost"
    assert tables_equal(got, ref)


def _start(cluster, workers: int = 2, lease: str = "3", env=None) -> list[str]:
    cluster.router()
    cluster.coordinator("--lease-seconds", lease)
    cluster.aggregator()
    return [cluster.worker(i, env=env) for i in range(workers)]


WORKERS = ["worker-0", "worker-1"]


def _marks(procs) -> dict[str, int]:
    return {n: procs.mark(n) for n in WORKERS}


def _wait_felt(procs, event: str, marks: dict[str, int], job_units: int) -> None:
    """Until a worker logs ``event`` after ``marks``, or every unit of the job has been
    acknowledged to the workers (then no worker has anything left to feel it with)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:
        if any(e["event"] == event for n in WORKERS for e in procs.events(n)[marks[n] :]):
            return
        if len({e["unit_id"] for n in WORKERS for e in procs.acked(n)}) == job_units:
            return
        time.sleep(0.05)
    raise AssertionError(f"no worker logged {event!r} within 30 s")


def _progress(sample) -> dict:
    import json

    return json.loads(sample.payload.to_bytes())


def _duplicates(procs) -> int:
    return sum(e["event"] == "result-duplicate" for e in procs.events("aggregator"))


def test_separate_daemons_match_single_worker_run(cluster, procs, job_spec, reference_certificate):
    _start(cluster)
    res = procs.run("submit", str(job_spec), "--wait", "--connect", cluster.endpoint)
    assert res.returncode == 0, res.stderr[-2000:]
    job_id, cert = res.stdout.split()
    assert cert == str(cluster.out.resolve() / job_id)
    _assert_same_certificate(cert, reference_certificate)
    job = cluster.status(job_id)
    assert job.state == "done" and job.units_done == job.units_total
    # both workers took part
    workers = {e["worker_id"] for e in procs.leases()}
    assert len(workers) == 2


def _leased_to(procs, wid: str) -> list[dict]:
    return [e for e in procs.leases() if e["worker_id"] == wid]


def _catch_mid_unit(procs, name: str = "worker-0") -> tuple[str, dict, dict]:
    """Wait until the worker is into a unit after its first (warm) one while it holds the
    next one leased ahead; return its id, the lease being computed and the one ahead."""
    wid = procs.wait_event(name, "ready")["worker_id"]
    procs.wait_event(name, "unit-computed")
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60:
        leased = _leased_to(procs, wid)
        computed = [e for e in procs.events(name) if e["event"] == "unit-computed"]
        # units are computed in the order they were leased
        if len(leased) >= len(computed) + 2:
            return wid, leased[len(computed)], leased[len(computed) + 1]
        time.sleep(0.01)
    raise AssertionError(f"{name} got no further unit")


def _ledger_failures(cluster) -> int:
    """Failures counted against the units, read from the coordinator's ledger."""
    import sqlite3

    db = sqlite3.connect(f"file:{cluster.state / 'ledger.sqlite3'}?mode=ro", uri=True)
    try:
        return int(db.execute("SELECT COALESCE(SUM(failures), 0) FROM units").fetchone()[0])
    finally:
        db.close()


def _done_units(procs) -> list[str]:
    return [
        u for e in procs.events("coordinator") if e["event"] == "units-done" for u in e["units"]
    ]


def _wait_done(procs, unit: str, timeout: float = 30.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if unit in _done_units(procs):
            return
        time.sleep(0.05)
    raise AssertionError(f"{unit} not done within {timeout} s")


def test_worker_sigkill_mid_unit(cluster, procs, job_spec, reference_certificate):
    """Killed while computing one unit and holding the next leased ahead: both are
    re-queued at once, computed by the other worker, each counted once."""
    _start(cluster, env=SLOW)
    job_id = cluster.submit(job_spec)
    wid, current, ahead = _catch_mid_unit(procs)
    procs.kill("worker-0")
    gone = procs.wait_event("coordinator", "worker-gone", timeout=30, worker_id=wid)
    assert gone["requeued"] >= 2  # the unit being computed and the one leased ahead
    requeued = {
        e["unit_id"]
        for e in procs.events("coordinator")
        if e["event"] == "unit-requeued" and e.get("worker_id") == wid
    }
    assert {current["unit_id"], ahead["unit_id"]} <= requeued
    job = cluster.wait(job_id)
    assert job.state == "done", job.reason
    _assert_same_certificate(job.certificate, reference_certificate)
    done = _done_units(procs)
    assert len(done) == len(set(done)) == job.units_total  # nothing lost, nothing twice


def test_worker_sigstop_past_lease_then_sigcont(cluster, procs, job_spec, reference_certificate):
    _start(cluster, lease="2", env=SLOW)
    job_id = cluster.submit(job_spec)
    wid, lease, ahead = _catch_mid_unit(procs)
    procs.signal("worker-0", signal.SIGSTOP)
    unit = lease["unit_id"]
    # both leases expire — the unit being computed and the one leased ahead — and both go
    # to worker-1, which delivers them first
    for u in (unit, ahead["unit_id"]):
        procs.wait_event("coordinator", "unit-requeued", timeout=30, unit_id=u, why="lease expired")
        _wait_done(procs, u)
    procs.signal("worker-0", signal.SIGCONT)
    job = cluster.wait(job_id)
    assert job.state == "done", job.reason
    _assert_same_certificate(job.certificate, reference_certificate)
    # the stopped worker's late result reached the aggregator and was dropped
    late = procs.wait_event(
        "aggregator", "result-duplicate", timeout=30, unit_id=unit, lease_id=lease["lease_id"]
    )
    assert late["worker_id"] == wid
    assert procs.procs["worker-0"].poll() is None  # and the worker carried on
    done = _done_units(procs)
    assert len(done) == len(set(done)) == job.units_total


def test_coordinator_sigkill_and_restart(cluster, procs, job_spec, reference_certificate):
    _start(cluster, env=SLOW)
    job_id = cluster.submit(job_spec)
    cluster.wait_until(job_id, lambda j: j.units_done >= 3)
    marks = _marks(procs)
    procs.kill("coordinator")
    # restart once the others have felt the loss (a renew or a lease request failed)
    procs.wait_any(WORKERS, ("renew-failed", "coordinator-unreachable"), 30, since=marks)
    cluster.coordinator("--lease-seconds", "3", name="coordinator-2")
    ready = procs.events("coordinator-2")
    assert any(e["event"] == "ready" for e in ready)
    job = cluster.wait(job_id)
    assert job.state == "done", job.reason
    _assert_same_certificate(job.certificate, reference_certificate)


def test_aggregator_sigkill_and_restart(cluster, procs, job_spec, reference_certificate):
    _start(cluster, env=SLOW)
    job_id = cluster.submit(job_spec)
    cluster.wait_until(job_id, lambda j: j.units_done >= 3)
    marks = _marks(procs)
    procs.kill("aggregator")
    _wait_felt(procs, "aggregator-unreachable", marks, job_units=cluster.status(job_id).units_total)
    cluster.aggregator(name="aggregator-2")
    ready = [e for e in procs.events("aggregator-2") if e["event"] == "ready"]
    assert ready[0]["reannounced"] >= 3
    job = cluster.wait(job_id)
    assert job.state == "done", job.reason
    _assert_same_certificate(job.certificate, reference_certificate)


def test_worker_started_before_router(cluster, procs, job_spec, reference_certificate):
    cluster.worker(0)
    procs.wait_event("worker-0", "router-unreachable", 30)  # it tried, and keeps trying
    assert procs.procs["worker-0"].poll() is None
    cluster.router()
    cluster.coordinator()
    cluster.aggregator()
    job = cluster.wait(cluster.submit(job_spec))
    assert job.state == "done", job.reason
    _assert_same_certificate(job.certificate, reference_certificate)
    assert any(e["event"] == "router-unreachable" for e in procs.events("worker-0"))


def test_sigterm_drains_a_worker(cluster, procs, job_spec, reference_certificate):
    """SIGTERM mid-unit: the unit is finished and delivered, the rest handed back, exit 0."""
    # a lease long enough that no renew can miss its deadline on a loaded machine: this test
    # is about the drain, and any re-queue other than a hand-back would fail it
    _start(cluster, workers=1, lease="15", env=SLOW)
    job_id = cluster.submit(job_spec)
    wid, current, ahead = _catch_mid_unit(procs)
    procs.signal("worker-0", signal.SIGTERM)  # at once: inside the unit's 0.4 s
    assert procs.procs["worker-0"].wait(30) == 0
    ev = procs.events("worker-0")
    acked = {e["lease_id"] for e in procs.acked("worker-0")}
    handed = {e["lease_id"] for e in ev if e["event"] == "handing-back"}
    assert current["lease_id"] in acked, "the unit in progress was not finished and delivered"
    assert ahead["lease_id"] in handed, "the unit leased ahead was not handed back"
    for e in _leased_to(procs, wid):  # every unit it held: delivered or handed back
        assert e["lease_id"] in acked or e["lease_id"] in handed, e
    # a drain is not a failure: no unit re-queued for any other reason than the hand-back,
    # except one whose result the worker had delivered and whose completion reached the
    # coordinator just after the worker's token went (re-queued, then done; not charged)
    others = [
        e
        for e in procs.events("coordinator")
        if e["event"] == "unit-requeued" and e["why"] != "released"
    ]
    delivered = {e["unit_id"] for e in procs.acked("worker-0")}
    assert all(e["why"] == f"worker {wid} lost" and e["unit_id"] in delivered for e in others)
    assert _ledger_failures(cluster) == 0
    job = cluster.status(job_id)
    assert job.state == "running" and job.units_leased == 0
    cluster.worker(1)
    job = cluster.wait(job_id)
    assert job.state == "done", job.reason
    _assert_same_certificate(job.certificate, reference_certificate)


TINY = """
name = "drain-tiny"
seed = 3
fidelity = ["lfm"]
controller = ["bpi"]

[gains]
saturate = true

[envelope]
rop = { uniform = ["50 ft/h", "300 ft/h"] }
delay = { uniform = ["0 min", "6 min"] }

[scenario]
horizon = "20 min"

[certify]
samples_per_cell = 20000
chunk = 1

[lmi]
notions = []
"""


def test_a_worker_draining_without_its_coordinator_stops_at_once(cluster, procs, tmp_path):
    """SIGTERM to a worker holding many tiny units leased ahead, its coordinator gone:
    the first hand-back that finds no coordinator ends the drain (the rest return at
    their lease deadline), so it stops in seconds, not in a second per unit."""
    job = tmp_path / "tiny.toml"
    job.write_text(TINY)
    _start(cluster, workers=1, lease="30")
    cluster.submit(job)
    wid = procs.wait_event("worker-0", "ready")["worker_id"]
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60:
        computed = sum(e["event"] == "unit-computed" for e in procs.events("worker-0"))
        # warm (its estimate of a unit made), and holding 20 units: it keeps ~0.2 s ahead
        if computed >= 20 and len(_leased_to(procs, wid)) - computed >= 20:
            time.sleep(0.1)  # for the last lease's reply to reach it
            break
        time.sleep(0.02)
    else:
        raise AssertionError("the worker never held 20 units ahead")
    # stopped while the coordinator goes, so that it cannot compute what it holds first
    procs.signal("worker-0", signal.SIGSTOP)
    procs.kill("coordinator")
    procs.signal("worker-0", signal.SIGTERM)
    t1 = time.monotonic()
    procs.signal("worker-0", signal.SIGCONT)
    assert procs.procs["worker-0"].wait(30) == 0
    ev = procs.events("worker-0")
    assert sum(e["event"] == "release-undelivered" for e in ev) == 1, [e["event"] for e in ev][-30:]
    abandoned = [e for e in ev if e["event"] == "hand-back-abandoned"]
    assert len(abandoned) == 1 and abandoned[0]["units"] >= 10, abandoned
    assert time.monotonic() - t1 < 15


def test_waiting_for_a_job_wakes_on_its_final_event(cluster, procs, job_spec):
    """`bpicert run` and `submit --wait` see the job done when its final event arrives,
    not at their next status poll: with a poll of an hour the wait still ends with it."""
    import threading

    from bpicert.services import client

    _start(cluster, workers=1)
    job_id = cluster.submit(job_spec)
    got: list = []
    waiter = threading.Thread(
        target=lambda: got.append(
            client.wait_job(cluster.session, cluster.keys, job_id, poll=3600.0)
        ),
        daemon=True,
    )
    waiter.start()
    job = cluster.wait(job_id)  # polls on its own, as before
    assert job.state == "done", job.reason
    waiter.join(30)
    assert got and got[0].state == "done", "the wait did not end with the job's final event"


def test_worker_concurrency_spawns_processes(cluster, procs, job_spec, reference_certificate):
    cluster.router()
    cluster.coordinator()
    cluster.aggregator()
    cluster.worker(0, "--concurrency", "2")
    events: list = []
    sub = cluster.session.declare_subscriber(cluster.keys.events("*"), events.append)
    try:
        job = cluster.wait(cluster.submit(job_spec))
        assert job.state == "done", job.reason
        _assert_same_certificate(job.certificate, reference_certificate)
        workers = {e["worker_id"] for e in procs.leases()}
        assert len(workers) == 2  # two processes, two sessions, two tokens
        # the event of the final state is published before status can report it, but may
        # reach this subscriber after the status reply did
        t0 = time.monotonic()
        while not any(_progress(e)["state"] == "done" for e in list(events)):
            assert time.monotonic() - t0 < 20, "no progress event with state done"
            time.sleep(0.05)
    finally:
        sub.undeclare()
    last = _progress(events[-1])
    assert last["type"] == "progress" and last["state"] == "done"
    assert last["units_done"] == last["units_total"] == job.units_total
    procs.signal("worker-0", signal.SIGTERM)
    assert procs.procs["worker-0"].wait(30) == 0


def test_router_sigkill_and_restart(cluster, procs, job_spec, reference_certificate):
    """Every daemon is a client of the router: they reconnect and the job completes."""
    _start(cluster, env=SLOW)
    job_id = cluster.submit(job_spec)
    cluster.wait_until(job_id, lambda j: j.units_done >= 2)
    marks = _marks(procs)
    procs.kill("router")
    # restart once the daemons have felt the loss (their requests found no route)
    felt = ("renew-failed", "coordinator-unreachable", "aggregator-unreachable")
    procs.wait_any(WORKERS, felt, 30, since=marks)
    cluster.router(name="router-2")
    job = cluster.wait(job_id, timeout=120)
    assert job.state == "done", job.reason
    _assert_same_certificate(job.certificate, reference_certificate)
    # the workers' tokens vanished with the router, but they came back: nothing charged
    ev = procs.events("coordinator")
    if any(e["event"] == "worker-gone" and e["requeued"] for e in ev):
        assert any(e["event"] == "worker-back" for e in ev)
    assert not any(e["event"] == "worker-charged" for e in ev)


def test_daemons_stop_under_a_burst_of_signals(cluster, procs):
    """A handler that set the stop event itself deadlocked a daemon that got a second
    SIGTERM while the first was being handled (a coordinator whose ``bpicert run`` was
    SIGKILLed hung in nested ``Event.set``). Each daemon, idle and waiting on its event,
    gets 1000 SIGTERM/SIGINT in a tight loop and must still stop within seconds."""
    import os

    cluster.router()
    cluster.coordinator()
    cluster.aggregator()
    for name in ("coordinator", "aggregator", "router"):
        p = procs.procs[name]
        for i in range(1000):
            os.kill(p.pid, signal.SIGTERM if i % 2 else signal.SIGINT)
        code = p.wait(20)  # a hang is the failure; then it must have stopped cleanly
        assert any(e["event"] == "stopped" for e in procs.events(name)), procs.tail(name)
        # 0, or a signal of the burst landing after the interpreter dropped its handlers
        assert code in (0, -signal.SIGTERM, -signal.SIGINT), procs.tail(name)


def test_idle_workers_back_off_and_wake_on_submit(cluster, procs, job_spec, reference_certificate):
    """With nothing to do a worker's lease requests thin out to one every 2 s; a submit
    wakes it at once (the wake-up is what made the job start, not the next poll)."""
    _start(cluster, workers=1)
    procs.wait_event("worker-0", "ready")
    time.sleep(6.0)  # idle: polls at 0, 0.2, 0.6, 1.4, 3.0, 5.0 s (every 0.2 s before: 30)
    job_id = cluster.submit(job_spec)
    job = cluster.wait(job_id)
    assert job.state == "done", job.reason
    _assert_same_certificate(job.certificate, reference_certificate)
    procs.signal("worker-0", signal.SIGTERM)
    assert procs.procs["worker-0"].wait(30) == 0
    (stopped,) = [e for e in procs.events("worker-0") if e["event"] == "stopped"]
    assert stopped["wakes"] >= 1, stopped
    assert stopped["idle_polls"] <= 12, stopped
