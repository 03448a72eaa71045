"""The coordinator's ledger as a state machine, without any network: leases, renewals,
expiry, lost workers, the attempt limit, restarts, idempotent completion."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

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
