"""The coordinator's ledger as a state machine, without any network: leases, renewals,
expiry, lost workers, the attempt limit, restarts, idempotent completion."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from bpicert.services.ledger import Ledger, LedgerError, RangePlan

T0 = 1_000_000.0


def _units(n: int, prefix: str = "u") -> list[RangePlan]:
    """Units u0, u1, ... of 10 samples each."""
    return [RangePlan("sim", prefix, 1, n, 10 * n, 10)]


@pytest.fixture
def ledger(tmp_path: Path) -> Ledger:
    lg = Ledger(tmp_path / "l.sqlite3", lease_seconds=10, max_attempts=3)
    yield lg
    lg.close()


def _submit(lg: Ledger, job: str = "a-00000000-000000", n: int = 3) -> str:
    lg.submit(job, name="a", spec_text="spec", sha256="0" * 64, ranges=_units(n), now=T0)
    return job


def test_lease_hands_out_each_unit_once_in_plan_order(ledger: Ledger) -> None:
    job = _submit(ledger, n=5)
    a = ledger.lease("w1", 2, now=T0)
    b = ledger.lease("w2", 10, now=T0)
    assert [g.unit_id for g in a] == ["u0", "u1"]
    assert [g.unit_id for g in b] == ["u2", "u3", "u4"]
    assert ledger.lease("w3", 1, now=T0) == []
    assert len({g.lease_id for g in a + b}) == 5
    assert all(g.deadline == T0 + 10 for g in a + b)
    (row,) = ledger.jobs(job)
    assert (row.units_total, row.units_leased, row.samples_total) == (5, 5, 50)


def test_with_several_workers_one_request_takes_a_share(ledger: Ledger) -> None:
    """2 workers: one request takes at most a quarter of the job's queued units, so a
    worker asking for far too many (its estimate from another job) leaves the rest."""
    _submit(ledger, n=100)
    assert len(ledger.lease("w1", 256, share=2, now=T0)) == 25
    assert len(ledger.lease("w2", 256, share=2, now=T0)) == 19  # a quarter of 75, rounded up
    assert len(ledger.lease("w1", 256, share=1, now=T0)) == 56  # alone: everything left
    assert ledger.lease("w2", 256, share=2, now=T0) == []


def test_oldest_job_first(ledger: Ledger) -> None:
    _submit(ledger, "a-00000000-000001", 1)
    ledger.submit(
        "b-00000000-000002", name="b", spec_text="s", sha256="1" * 64, ranges=_units(1), now=T0 + 1
    )
    assert [g.job_id for g in ledger.lease("w", 5, now=T0)] == [
        "a-00000000-000001",
        "b-00000000-000002",
    ]


def test_renew_extends_only_own_live_leases(ledger: Ledger) -> None:
    _submit(ledger, n=2)
    g1, g2 = ledger.lease("w1", 2, now=T0)
    valid, revoked = ledger.renew("w1", [g1.lease_id, "f" * 16], now=T0 + 8)
    assert valid == [g1.lease_id] and revoked == ["f" * 16]
    assert ledger.renew("w2", [g2.lease_id], now=T0 + 8) == ([], [g2.lease_id])
    # g1 was renewed at T0+8 (deadline T0+18), g2 was not (deadline T0+10)
    requeued = ledger.expire(now=T0 + 12)
    assert [r.unit_id for r in requeued] == [g2.unit_id]
    assert ledger.unit(g1.job_id, g1.unit_id)["state"] == "leased"


def test_expiry_requeues_and_a_late_result_still_counts_once(ledger: Ledger) -> None:
    job = _submit(ledger, n=1)
    (g,) = ledger.lease("w1", 1, now=T0)
    (r,) = ledger.expire(now=T0 + 11)
    assert r.why == "lease expired" and not r.job_failed
    assert ledger.renew("w1", [g.lease_id], now=T0 + 11) == ([], [g.lease_id])
    (g2,) = ledger.lease("w2", 1, now=T0 + 12)
    assert g2.unit_id == g.unit_id and g2.lease_id != g.lease_id
    # the stopped worker's result arrives first: accepted, the unit is done once
    assert ledger.unit_done(job, g.unit_id, now=T0 + 13) == (
        "merging",
        False,
        True,
    )
    assert ledger.unit_done(job, g.unit_id, now=T0 + 14) == (
        "merging",
        True,
        True,
    )
    assert ledger.renew("w2", [g2.lease_id], now=T0 + 14) == ([], [g2.lease_id])
    (row,) = ledger.jobs(job)
    assert (row.units_done, row.samples_done) == (1, 10)


def test_worker_lost_requeues_at_once(ledger: Ledger) -> None:
    _submit(ledger, n=3)
    ledger.lease("w1", 2, now=T0)
    ledger.lease("w2", 1, now=T0)
    lost = ledger.worker_lost("w1", now=T0 + 1)
    assert sorted(r.unit_id for r in lost) == ["u0", "u1"]
    assert [g.unit_id for g in ledger.lease("w3", 5, now=T0 + 1)] == ["u0", "u1"]


def test_attempt_limit_fails_the_job_with_the_reason_and_spares_others(ledger: Ledger) -> None:
    job = _submit(ledger, "a-00000000-000001", 2)
    other = "b-00000000-000002"
    ledger.submit(
        other, name="b", spec_text="s", sha256="1" * 64, ranges=_units(1, "v"), now=T0 + 1
    )
    for attempt in range(3):
        (g,) = [x for x in ledger.lease("w", 1, now=T0) if x.job_id == job] or [None]
        assert g is not None and g.unit_id == "u0", attempt
        out = ledger.release("w", g.lease_id, error="ValueError: boom", now=T0)
        assert out.job_failed == (attempt == 2)
    (row,) = ledger.jobs(job)
    assert row.state == "failed"
    assert row.reason == "unit u0 failed 3 times (limit 3); last: ValueError: boom"
    # nothing of the failed job is handed out any more; the other job is
    assert [g.job_id for g in ledger.lease("w", 5, now=T0)] == [other]
    assert ledger.unit(job, "u1")["state"] == "canceled"


def test_expiries_count_towards_the_limit(ledger: Ledger) -> None:
    job = _submit(ledger, n=1)
    for i in range(3):
        ledger.lease("w", 1, now=T0 + 100 * i)
        ledger.expire(now=T0 + 100 * i + 11)
    (row,) = ledger.jobs(job)
    assert row.state == "failed" and "lease expired" in row.reason


def test_hand_back_is_not_a_failure(ledger: Ledger) -> None:
    job = _submit(ledger, n=1)
    for _ in range(5):
        (g,) = ledger.lease("w", 1, now=T0)
        assert ledger.release("w", g.lease_id, now=T0).why == "released"
    u = ledger.unit(job, "u0")
    assert (u["state"], u["failures"], u["attempts"]) == ("queued", 0, 5)


def test_requeued_counts_every_lease_that_came_back_and_nothing_else(tmp_path: Path) -> None:
    """One re-queue per lease that ended with its unit back in the queue — expired, worker
    lost, raised below the limit, handed back, voided by a restart — counted from the
    returns of each transition; a unit that fails for good, a result, a cancel do not."""
    path = tmp_path / "l.sqlite3"
    lg = Ledger(path, lease_seconds=10, max_attempts=2)
    job = _submit(lg, n=6)
    a, b, c, d, e, f = lg.lease("w1", 6, now=T0)
    assert lg.release("w1", a.lease_id, now=T0) is not None  # handed back: 1
    assert not lg.release("w1", b.lease_id, error="boom", now=T0).job_failed  # raised: 2
    lg.unit_done(job, c.unit_id, now=T0)  # done: not a re-queue
    assert len(lg.worker_lost("w1", now=T0 + 1, count=False)) == 3  # d, e, f: 5
    assert lg.jobs(job)[0].requeued == 5
    assert lg.charge(job, d.unit_id, "worker w1 lost", now=T0 + 2) is not None  # no move
    assert len(lg.lease("w2", 6, now=T0 + 2)) == 5
    # u0 back (6); u1's second failure fails it and the job, whose other leases are canceled
    assert [(r.unit_id, r.job_failed) for r in lg.expire(now=T0 + 13)] == [
        ("u0", False),
        ("u1", True),
    ]
    (row,) = lg.jobs(job)
    assert (row.state, row.requeued, row.units_failed) == ("failed", 6, 1), row
    job2 = _submit(lg, "b-00000000-000000", n=2)
    lg.lease("w3", 2, now=T0 + 20)
    lg.close()
    lg = Ledger(path, lease_seconds=10, max_attempts=2)
    assert lg.recover(now=T0 + 21) == 2
    assert lg.jobs(job2)[0].requeued == 2
    lg.cancel(job2, now=T0 + 22)
    assert [r.requeued for r in lg.jobs()] == [6, 2]
    lg.close()


def test_a_ledger_from_before_the_requeue_counter_is_upgraded(tmp_path: Path) -> None:
    """The column is added to an existing ledger; its jobs start counting from 0."""
    path = tmp_path / "l.sqlite3"
    lg = Ledger(path, lease_seconds=10)
    job = _submit(lg, n=2)
    (g, _) = lg.lease("w1", 2, now=T0)
    lg.close()
    db = sqlite3.connect(path)
    db.execute("ALTER TABLE jobs DROP COLUMN n_requeued")
    db.commit()
    db.close()
    lg = Ledger(path, lease_seconds=10)
    assert lg.jobs(job)[0].requeued == 0
    lg.release("w1", g.lease_id, now=T0 + 1)
    assert lg.jobs(job)[0].requeued == 1
    lg.close()


def test_holdings_are_capped_per_worker_and_say_how_many(ledger: Ledger) -> None:
    job = _submit(ledger, n=12)
    ledger.lease("w1", 10, now=T0)
    ledger.lease("w2", 1, now=T0 + 1)
    other = _submit(ledger, "b-00000000-000000", n=1)
    ledger.lease("w1", 1, now=T0 + 2)  # u11 of the first job, before the other job's unit
    ledger.lease("w1", 1, now=T0 + 3)
    assert ledger.holdings(job, per_worker=3) == {
        "w1": (11, ["u0", "u1", "u2"]),
        "w2": (1, ["u10"]),
    }
    assert ledger.holdings(other) == {"w1": (1, ["u0"])}
    ledger.worker_lost("w1", now=T0 + 4)
    assert ledger.holdings(job) == {"w2": (1, ["u10"])}


def test_restart_voids_leases_without_counting_failures(tmp_path: Path) -> None:
    path = tmp_path / "l.sqlite3"
    lg = Ledger(path, lease_seconds=10, max_attempts=1)
    job = _submit(lg, n=2)
    lg.lease("w1", 2, now=T0)
    lg.unit_done(job, "u1", now=T0 + 1)
    lg.close()  # a SIGKILL leaves the same committed state behind (WAL)
    for restart in range(3):  # even with max_attempts=1, restarts never fail the job
        lg = Ledger(path, lease_seconds=10, max_attempts=1)
        assert lg.recover(now=T0 + 2) == (1 if restart == 0 else 0)
        (row,) = lg.jobs(job)
        assert (row.state, row.units_done, row.units_leased) == ("running", 1, 0)
        if restart < 2:
            lg.lease("w2", 1, now=T0 + 3)
            lg.recover(now=T0 + 4)
        lg.close()
    lg = Ledger(path, lease_seconds=10, max_attempts=1)
    assert lg.unit(job, "u0")["failures"] == 0
    (g,) = lg.lease("w3", 5, now=T0 + 5)
    assert g.unit_id == "u0"
    assert lg.unit_done(job, "u0", now=T0 + 6) == ("merging", False, True)
    assert lg.job_done(job, "/certs/x", now=T0 + 7) == "done"
    assert lg.job_done(job, "/certs/x", now=T0 + 8) == "done"  # idempotent
    (row,) = lg.jobs(job)
    assert (row.state, row.certificate) == ("done", "/certs/x")
    outcomes = [a["outcome"] for a in lg.attempts(job)]
    # u1 done on its first lease; u0 voided by three restarts, then done
    assert outcomes.count("coordinator-restart") == 3 and outcomes.count("done") == 2
    lg.close()


def test_states_written_in_sql_are_the_enums_values() -> None:
    """The partial indexes need states as SQL literals: each must be a state's value."""
    import inspect
    import re

    import bpicert.services.ledger as ledger_mod
    import bpicert.services.ledger_schema as schema_mod
    from bpicert.services.states import JobState, UnitState

    source = inspect.getsource(ledger_mod) + inspect.getsource(schema_mod)
    literals = set(re.findall(r"state\s*(?:=|!=)\s*'(\w+)'", source))
    for group in re.findall(r"state\s+IN\s*\(([^)]*)\)", source):
        literals |= set(re.findall(r"'(\w+)'", group))
    assert literals and literals <= {s.value for s in UnitState} | {s.value for s in JobState}


def test_journal_is_wal(ledger: Ledger) -> None:
    mode = sqlite3.connect(ledger.path).execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"


def test_cancel_stops_handing_out(ledger: Ledger) -> None:
    job = _submit(ledger, n=3)
    (g,) = ledger.lease("w", 1, now=T0)
    assert ledger.cancel(job, now=T0) == "canceled"
    assert ledger.lease("w", 5, now=T0) == []
    assert ledger.renew("w", [g.lease_id], now=T0) == ([], [g.lease_id])
    assert ledger.unit_done(job, g.unit_id, now=T0) == ("canceled", True, False)
    assert ledger.cancel(job, now=T0) == "canceled"


def test_bad_transitions_are_errors(ledger: Ledger) -> None:
    job = _submit(ledger, n=1)
    with pytest.raises(LedgerError, match="job_id"):
        ledger.unit_done("z-00000000-000000", "u0")
    with pytest.raises(LedgerError, match="unit_id"):
        ledger.unit_done(job, "nope")
    with pytest.raises(LedgerError, match="already exists"):
        _submit(ledger, job, 1)
    with pytest.raises(LedgerError, match="still has units"):
        ledger.job_done(job, "/x")
    with pytest.raises(LedgerError, match="at least one unit"):
        ledger.submit("c-00000000-000000", name="c", spec_text="", sha256="", ranges=[])
    assert ledger.release("w", "0" * 16) is None


def test_merge_failure_fails_the_job(ledger: Ledger) -> None:
    job = _submit(ledger, n=1)
    (g,) = ledger.lease("w", 1, now=T0)
    assert ledger.unit_done(job, g.unit_id, now=T0)[0] == "merging"
    assert ledger.fail_job(job, "certificate merge failed: ValueError: x", now=T0) == "failed"
    (row,) = ledger.jobs(job)
    assert (row.state, row.reason) == ("failed", "certificate merge failed: ValueError: x")
    assert ledger.fail_job(job, "again", now=T0) == "failed"  # idempotent, first reason kept
    assert ledger.jobs(job)[0].reason == "certificate merge failed: ValueError: x"


def test_lost_worker_charged_only_later(ledger: Ledger) -> None:
    job = _submit(ledger, n=2)
    ledger.lease("w1", 2, now=T0)
    lost = ledger.worker_lost("w1", now=T0 + 1, count=False)
    assert sorted(r.unit_id for r in lost) == ["u0", "u1"] and not any(r.job_failed for r in lost)
    assert ledger.unit(job, "u0")["failures"] == 0  # nothing counted yet
    (g,) = ledger.lease("w2", 1, now=T0 + 2)
    ledger.unit_done(job, g.unit_id, now=T0 + 3)
    assert ledger.charge(job, "u0", "worker w1 lost", now=T0 + 4) is None  # done: no charge
    for i in range(2):
        out = ledger.charge(job, "u1", "worker w1 lost", now=T0 + 5)
        assert out is not None and not out.job_failed
        assert ledger.unit(job, "u1")["failures"] == i + 1
    assert ledger.charge(job, "u1", "worker w1 lost", now=T0 + 6).job_failed
    (row,) = ledger.jobs(job)
    assert row.state == "failed" and row.reason.startswith("unit u1 failed 3 times")
    assert ledger.charge(job, "u1", "again", now=T0 + 7) is None


# -- a job that grows (adaptive refinement) --------------------------------------------------


def test_units_added_with_a_completion_keep_the_job_running(ledger: Ledger) -> None:
    job = _submit(ledger, n=2)
    g = ledger.lease("w", 2, now=T0)
    ledger.unit_done(job, g[0].unit_id, now=T0)
    # the last unit's result asks for 3 more units: the job must not complete in between
    more = RangePlan("sim", "v", 1, 3, 30, 10)
    out = ledger.units_done(job, [g[1].unit_id], add=[more], now=T0)
    assert (out.state, out.complete, out.added) == ("running", False, 3)
    (row,) = ledger.jobs(job)
    assert (row.units_total, row.units_done, row.units_queued, row.samples_total) == (5, 2, 3, 50)
    # the same batch again (a lost reply): nothing added twice, nothing counted twice
    again = ledger.units_done(job, [g[1].unit_id], add=[more], now=T0)
    assert (again.added, again.ignored) == (0, (g[1].unit_id,))
    assert ledger.add_units(job, [RangePlan("sim", "v", 1, 2, 20, 10, first=2)]) == 1  # v3 new
    assert [x.unit_id for x in ledger.lease("w", 10, now=T0)] == ["v0", "v1", "v2", "v3"]
    assert ledger.audit(job) == _counters(ledger, job)


def test_skipped_units_complete_a_job_and_are_never_leased(ledger: Ledger) -> None:
    job = _submit(ledger, n=4)
    (g,) = ledger.lease("w", 1, now=T0)
    (g2,) = ledger.lease("w", 1, now=T0)
    # u0 done; its result makes u1 (leased) and u2, u3 (never leased) unnecessary
    out = ledger.units_done(job, [g.unit_id], skip=["u1", "u2", "u3"], now=T0)
    assert (out.state, out.skipped) == ("merging", 3)
    assert ledger.lease("w", 5, now=T0) == []
    assert ledger.renew("w", [g2.lease_id], now=T0) == ([], [g2.lease_id])  # revoked
    # the skipped unit's late result changes nothing
    assert ledger.unit_done(job, "u1", now=T0) == ("merging", True, True)
    (row,) = ledger.jobs(job)
    assert (row.units_done, row.units_skipped, row.samples_done) == (1, 3, 10)
    assert ledger.audit(job) == _counters(ledger, job)


def test_partial_overlaps_add_only_the_unknown_units(ledger: Ledger) -> None:
    job = _submit(ledger, n=2)  # u0, u1
    assert ledger.add_units(job, [RangePlan("sim", "u", 1, 5, 50, 10)]) == 3  # u2..u4
    assert ledger.add_units(job, [RangePlan("sim", "u", 1, 3, 30, 10, first=3)]) == 1  # u5
    assert ledger.jobs(job)[0].units_total == 6
    with pytest.raises(LedgerError, match="digits wide"):
        ledger.add_units(job, [RangePlan("sim", "u", 2, 1, 10, 10, first=9)])
    ledger.cancel(job, now=T0)
    with pytest.raises(LedgerError, match="running jobs"):
        ledger.add_units(job, [RangePlan("sim", "w", 1, 1, 10, 10)])


def _counters(lg: Ledger, job: str) -> dict[str, int]:
    (r,) = lg.jobs(job)
    return {
        "queued": r.units_queued,
        "leased": r.units_leased,
        "done": r.units_done,
        "failed": r.units_failed,
        "canceled": r.units_canceled,
        "skipped": r.units_skipped,
        "total": r.units_total,
        "fresh": lg.audit(job)["fresh"],  # not a counter the job row reports
    }


# -- the cost of a transition does not depend on the size of the ledger ----------------------


class _Meter:
    """SQLite VM instructions, statements and rows changed by the code in the block."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db

    def __enter__(self) -> _Meter:
        self.steps = self.statements = 0
        self._changes = self.db.total_changes

        def step() -> int:
            self.steps += 1
            return 0

        def statement(_sql: str) -> None:
            self.statements += 1

        self.db.set_progress_handler(step, 1)
        self.db.set_trace_callback(statement)
        return self

    def __exit__(self, *exc: object) -> None:
        self.db.set_progress_handler(None, 1)
        self.db.set_trace_callback(None)
        self.changes = self.db.total_changes - self._changes

    @property
    def cost(self) -> tuple[int, int, int]:
        return self.steps, self.statements, self.changes


def _big_ledger(path: Path, n_units: int, n_done: int, other_jobs: int) -> tuple[Ledger, str]:
    lg = Ledger(path, lease_seconds=10, max_attempts=3)
    half = n_units // 2
    ranges = [RangePlan("sim", "sim/c000/lfm/bpi/k", 2, half, half, 1)]
    ranges.append(RangePlan("sim", "sim/c001/lfm/bpi/k", 2, n_units - half, n_units - half, 1))
    for j in range(other_jobs):  # finished jobs the ledger still holds
        old = f"old-00000000-{j:06d}"
        lg.submit(old, name="old", spec_text="s", sha256="0" * 64, ranges=ranges, now=T0)
        lg.cancel(old, now=T0)
    job = "big-00000000-000000"
    lg.submit(job, name="big", spec_text="s", sha256="0" * 64, ranges=ranges, now=T0)
    done = 0
    while done < n_done:
        grants = lg.lease("w0", min(256, n_done - done), now=T0)
        lg.units_done(job, [g.unit_id for g in grants], now=T0)
        done += len(grants)
    return lg, job


def _costs(lg: Ledger, job: str) -> dict[str, tuple[int, int, int]]:
    m = _Meter(lg.db)
    out = {}
    with m:
        (g,) = lg.lease("w1", 1, now=T0)
    out["lease 1"] = m.cost
    with m:
        lg.renew("w1", [g.lease_id], now=T0)
    out["renew"] = m.cost
    with m:
        lg.unit_done(job, g.unit_id, now=T0)
    out["unit_done"] = m.cost
    with m:
        grants = lg.lease("w1", 8, now=T0)
    out["lease 8"] = m.cost
    with m:
        lg.units_done(job, [x.unit_id for x in grants[:4]], now=T0)
    out["units_done 4"] = m.cost
    with m:
        lg.release("w1", grants[4].lease_id, error="ValueError: x", now=T0)
    out["release"] = m.cost
    with m:
        lg.expire(now=T0 + 1)
    out["expire (none due)"] = m.cost
    with m:
        lg.holdings(job)
    out["holdings (4 leased)"] = m.cost
    with m:
        lg.worker_lost("w1", now=T0 + 1, count=False)
    out["worker_lost"] = m.cost
    with m:
        lg.jobs(job)
    out["status of the job"] = m.cost
    with m:
        rows = lg.jobs()
    out["status of all, per job listed"] = (m.steps // len(rows), m.statements, m.changes)
    return out


def test_cost_per_transition_does_not_grow_with_the_ledger(tmp_path: Path) -> None:
    """Counted, not timed: the SQLite VM instructions, statements and rows changed by each
    per-unit transition in a ledger of 10^2 units (50 done) and in one of 10^5 units
    (10^4 done) beside 3 other 10^5-unit jobs. A COUNT(*) or any scan over the job's
    units would cost thousands of instructions more in the big one."""
    small, job_s = _big_ledger(tmp_path / "s.sqlite3", 100, 50, other_jobs=0)
    big, job_b = _big_ledger(tmp_path / "b.sqlite3", 100_000, 10_000, other_jobs=3)
    try:
        cs, cb = _costs(small, job_s), _costs(big, job_b)
    finally:
        small.close()
        big.close()
    for op, (steps, statements, changes) in cs.items():
        b_steps, b_statements, b_changes = cb[op]
        assert b_statements == statements and b_changes == changes, (op, cs[op], cb[op])
        assert b_steps <= steps + 16, (op, cs[op], cb[op])  # a few more for the 3 other jobs


# -- the ledger as a state machine, driven by Hypothesis --------------------------------------


class LedgerMachine(RuleBasedStateMachine):
    """Random sequences of every transition (with restarts, time passing, lost workers,
    growth and skips) against four invariants: counters equal counts; every unit done
    at most once and a finished job's units all done or skipped; failures never above
    the limit; nothing leased in a job that is not running. Every observed change of a
    unit's or a job's state must be one the transition table allows."""

    MAX_ATTEMPTS = 2

    def __init__(self) -> None:
        super().__init__()
        import tempfile

        self.dir = tempfile.TemporaryDirectory()
        self.path = Path(self.dir.name) / "l.sqlite3"
        self.lg = Ledger(self.path, lease_seconds=10, max_attempts=self.MAX_ATTEMPTS)
        self.now = T0
        self.jobs: list[str] = []
        self.units: dict[str, list[str]] = {}
        self.grants: list = []
        self.lost: list[tuple[str, str]] = []
        self.done: dict[str, set[str]] = {}
        self.added = 0
        self.requeued: dict[str, int] = {}
        self.snapshot = self._states()

    def teardown(self) -> None:
        self.lg.close()
        self.dir.cleanup()

    # -- helpers
    def _states(self) -> dict[tuple[str, str], str]:
        out = {}
        for job in self.jobs:
            out[(job, "")] = self.lg.jobs(job)[0].state
            for u in self.units[job]:
                out[(job, u)] = self.lg.unit(job, u)["state"]
        return out

    def _grant(self, data) -> object:
        return data.draw(st.sampled_from(self.grants)) if self.grants else None

    # -- rules
    @rule(sizes=st.lists(st.integers(1, 4), min_size=1, max_size=3))
    def submit(self, sizes: list[int]) -> None:
        job = f"j{len(self.jobs)}-00000000-{len(self.jobs):06d}"
        ranges = [RangePlan("sim", f"r{i}u", 1, n, 2 * n, 2) for i, n in enumerate(sizes)]
        self.lg.submit(job, name="j", spec_text="s", sha256="0" * 64, ranges=ranges, now=self.now)
        self.jobs.append(job)
        self.units[job] = [r.unit_id(k) for r in ranges for k in range(r.count)]
        self.done[job] = set()
        self.requeued[job] = 0

    def _back(self, items: list) -> None:
        """Count what a transition says it put back in the queue (not what it failed)."""
        for r in items:
            if r is not None and not r.job_failed:
                self.requeued[r.job_id] += 1

    @rule(worker=st.sampled_from(["w0", "w1", "w2"]), n=st.integers(1, 4))
    def lease(self, worker: str, n: int) -> None:
        grants = self.lg.lease(worker, n, now=self.now)
        for g in grants:
            assert self.lg.jobs(g.job_id)[0].state == "running"
            self.grants.append((worker, g))

    @rule(worker=st.sampled_from(["w0", "w1", "w2"]))
    def renew(self, worker: str) -> None:
        mine = [g.lease_id for w, g in self.grants if w == worker]
        self.lg.renew(worker, mine, now=self.now)

    @rule(data=st.data(), error=st.booleans())
    def release(self, data, error: bool) -> None:
        pick = self._grant(data)
        if pick is not None:
            worker, g = pick
            self._back(
                [self.lg.release(worker, g.lease_id, error="boom" if error else None, now=self.now)]
            )

    @rule(seconds=st.sampled_from([1.0, 11.0]))
    def time_passes(self, seconds: float) -> None:
        self.now += seconds
        self._back(self.lg.expire(now=self.now))

    @rule(worker=st.sampled_from(["w0", "w1", "w2"]), count=st.booleans())
    def worker_lost(self, worker: str, count: bool) -> None:
        lost = self.lg.worker_lost(worker, now=self.now, count=count)
        self._back(lost)
        for r in lost:
            if not count:
                self.lost.append((r.job_id, r.unit_id))

    @rule(data=st.data())
    def charge(self, data) -> None:
        if self.lost:
            job, unit = data.draw(st.sampled_from(self.lost))
            self.lg.charge(job, unit, "worker lost", now=self.now)

    @rule(data=st.data(), grow=st.booleans())
    def units_done(self, data, grow: bool) -> None:
        if not self.jobs:
            return
        job = data.draw(st.sampled_from(self.jobs))
        ids = data.draw(st.lists(st.sampled_from(self.units[job]), max_size=4))
        skip = data.draw(st.lists(st.sampled_from(self.units[job]), max_size=2))
        add = []
        if grow:
            self.added += 1
            add = [RangePlan("sim", f"g{self.added}u", 1, 2, 4, 2)]
        before = self.lg.jobs(job)[0].state
        out = self.lg.units_done(job, ids, add=add, skip=skip, now=self.now)
        counted = list(ids)
        for u in out.ignored:  # a unit twice in one batch: counted once, ignored once
            counted.remove(u)
        for u in counted:  # every unit done exactly once
            assert u not in self.done[job], u
            self.done[job].add(u)
        if before == "running" and add:
            self.units[job] += [r.unit_id(k) for r in add for k in range(r.count)]

    @rule(data=st.data())
    def cancel(self, data) -> None:
        if self.jobs:
            self.lg.cancel(data.draw(st.sampled_from(self.jobs)), now=self.now)

    @rule(data=st.data())
    def certificate(self, data) -> None:
        merging = [j for j in self.jobs if self.lg.jobs(j)[0].state == "merging"]
        if merging:
            self.lg.job_done(data.draw(st.sampled_from(merging)), "/c", now=self.now)

    @rule(data=st.data())
    def merge_fails(self, data) -> None:
        if self.jobs:
            self.lg.fail_job(data.draw(st.sampled_from(self.jobs)), "merge", now=self.now)

    @rule()
    def restart(self) -> None:
        leased = {job: self.lg.jobs(job)[0].units_leased for job in self.jobs}
        self.lg.close()
        self.lg = Ledger(self.path, lease_seconds=10, max_attempts=self.MAX_ATTEMPTS)
        assert self.lg.recover(now=self.now) == sum(leased.values())
        for job, n in leased.items():  # a restart puts every live lease back
            self.requeued[job] += n

    # -- invariants
    @invariant()
    def transitions_follow_the_table(self) -> None:
        from bpicert.services.states import JOB_TRANSITIONS, UNIT_TRANSITIONS, allowed

        now = self._states()
        for key, after in now.items():
            before = self.snapshot.get(key, "queued" if key[1] else "running")
            table = UNIT_TRANSITIONS if key[1] else JOB_TRANSITIONS
            assert allowed(table, before, after), (key, before, after)
        self.snapshot = now

    @invariant()
    def counters_equal_counts(self) -> None:
        for job in self.jobs:
            assert self.lg.audit(job) == _counters(self.lg, job), job
            (row,) = self.lg.jobs(job)
            assert row.units_total == len(self.units[job])
            assert row.units_done == len(self.done[job])
            assert row.requeued == self.requeued[job], job

    @invariant()
    def failures_within_the_limit_and_nothing_leased_unless_running(self) -> None:
        for job in self.jobs:
            state = self.lg.jobs(job)[0].state
            for u in self.units[job]:
                row = self.lg.unit(job, u)
                assert row["failures"] <= self.MAX_ATTEMPTS
                if state != "running":
                    assert row["state"] != "leased", (job, u, state)
            if state in ("merging", "done"):
                finished = self.lg.jobs(job)[0]
                assert finished.units_done + finished.units_skipped == finished.units_total


TestLedgerMachine = LedgerMachine.TestCase
TestLedgerMachine.settings = settings(max_examples=40, stateful_step_count=30, deadline=None)
