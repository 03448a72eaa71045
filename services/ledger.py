"""The coordinator's durable ledger: jobs, unit ranges, leases and attempts in SQLite (WAL).

A state machine with one method per transition, each one SQL transaction, testable
without any network. Time is an explicit argument (wall-clock seconds) so tests can
drive deadlines and a restarted coordinator can compare them with stored ones. The
states and the one table of allowed transitions are in :mod:`bpicert.services.states`;
every ``UPDATE`` of a state here takes its ``IN (...)`` from that table.

**Constant work per unit.** A job is stored as *ranges* of units (one per cell ×
fidelity × controller and one for the LMI batches: :func:`~bpicert.shared.mc.work.
plan_groups`), not as one row per unit: submitting a million-unit job writes a few
hundred rows. A unit gets its own row only when it is first leased (or skipped, or
reported done without a lease); the job row keeps counters per state, updated in the
same transaction as the unit, so progress, status and completion never count rows.
Every per-unit statement is a primary-key or partial-index lookup whose cost does not
depend on the job's size nor on how many jobs the ledger holds (tested by counting
SQLite VM steps). docs/service.md §4 has the states, §6 what this costs.

**Attempt accounting** (decided here, documented for operators): ``attempts`` counts
leases granted, ``failures`` counts attempts that ended badly *because of the unit or its
worker* (lease expired, worker's liveliness lost, computation raised). Only ``failures``
is held against ``max_attempts``. A coordinator restart is nobody's fault but the
coordinator's, so re-queueing outstanding leases on restart does not count — restarts
alone can never fail a job. A result for a unit that arrives after its lease was
reassigned is still accepted (results are deterministic); the aggregator keeps the first
result per unit.

**A job that grows** (adaptive refinement): :meth:`Ledger.units_done` takes units to add
and units to skip and applies them in the same transaction as the completions, so a job
never looks complete between a unit's result and the units that result spawned. Adding a
unit that is already known is a no-op.
"""

from __future__ import annotations

import secrets
import sqlite3
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bpicert.services.ledger_schema import (
    JOB_COLUMNS,
    MAX_UNITS,
    SCHEMA,
    Completion,
    Granted,
    JobRow,
    LedgerError,
    RangePlan,
    Requeued,
    check_range,
    split_id,
    sub_range,
)
from bpicert.services.states import (
    JOB_TRANSITIONS,
    UNIT_TRANSITIONS,
    JobState,
    UnitState,
)

__all__ = ["Ledger", "LedgerError", "RangePlan", "Granted", "Requeued", "JobRow", "Completion"]

Q, L, D = UnitState.QUEUED, UnitState.LEASED, UnitState.DONE
_SRC = {event: t.sql_source() for event, t in UNIT_TRANSITIONS.items()}
_JOB_SRC = {event: t.sql_source() for event, t in JOB_TRANSITIONS.items()}
#: counter column of each unit state (a fresh unit counts as queued, and in n_fresh)
_COL = {s: f"n_{s.value}" for s in UnitState}


@dataclass
class _Delta:
    """Counter changes of one job within a transaction, written once at its end."""

    counts: Counter[str] = field(default_factory=Counter)

    def move(self, before: str, after: str, n_samples: int = 0, *, fresh: bool = False) -> None:
        self.counts[_COL[UnitState(before)]] -= 1
        self.counts[_COL[UnitState(after)]] += 1
        if fresh:
            self.counts["n_fresh"] -= 1
        if before == L and after == Q:  # a re-queue, in the same UPDATE as the move
            self.counts["n_requeued"] += 1
        if after == D:
            self.counts["samples_done"] += n_samples


class Ledger:
    """SQLite-backed ledger of one coordinator. Not thread-safe: one owner thread."""

    def __init__(
        self, path: str | Path, *, lease_seconds: float = 30.0, max_attempts: int = 3
    ) -> None:
        if lease_seconds <= 0:
            raise ValueError("lease_seconds must be > 0")
        if max_attempts < 1:
            raise ValueError("max_attempts must be >= 1")
        self.path = Path(path)
        self.lease_seconds = float(lease_seconds)
        self.max_attempts = int(max_attempts)
        self.db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
        self.db.execute("PRAGMA journal_mode=WAL")
        # WAL + NORMAL: a commit survives a process crash (the coordinator's failure mode);
        # only a power loss may drop the last transactions, which leases tolerate anyway.
        self.db.execute("PRAGMA synchronous=NORMAL")
        self.db.execute("PRAGMA cache_size=-65536")  # 64 MiB: the hot B-tree pages stay
        self.db.executescript(SCHEMA)
        if "n_requeued" not in {r[1] for r in self.db.execute("PRAGMA table_info(jobs)")}:
            # a ledger written before the counter: its jobs' earlier re-queues read as 0
            self.db.execute("ALTER TABLE jobs ADD COLUMN n_requeued INTEGER NOT NULL DEFAULT 0")
        self._deltas: dict[str, _Delta] = {}
        # lease ids: a random prefix per process and a counter, so that consecutive
        # leases sit side by side in the lease index instead of at random places
        self._lease_prefix = secrets.token_hex(4)
        self._lease_n = 0

    def close(self) -> None:
        self.db.close()

    # -- transactions --------------------------------------------------------------------
    def _run(self, fn: Any, *args: Any, **kw: Any) -> Any:
        """Run ``fn`` in one IMMEDIATE transaction; counter deltas are written at its end."""
        self.db.execute("BEGIN IMMEDIATE")
        self._deltas = {}
        try:
            out = fn(*args, **kw)
            self._flush()
            self.db.execute("COMMIT")
            return out
        except BaseException:
            self._deltas = {}
            if self.db.in_transaction:
                self.db.execute("ROLLBACK")
            raise

    def _delta(self, job_id: str) -> _Delta:
        return self._deltas.setdefault(job_id, _Delta())

    def _flush(self) -> None:
        for job_id, delta in self._deltas.items():
            cols = [(c, n) for c, n in delta.counts.items() if n]
            if cols:
                sets = ", ".join(f"{c} = {c} + ?" for c, _ in cols)
                self.db.execute(
                    f"UPDATE jobs SET {sets} WHERE job_id=?", (*(n for _, n in cols), job_id)
                )
        self._deltas = {}

    def _job(self, job_id: str, cols: str = "state") -> tuple[Any, ...]:
        row = self.db.execute(f"SELECT {cols} FROM jobs WHERE job_id=?", (job_id,)).fetchone()
        if row is None:
            raise LedgerError(f"job_id: unknown job {job_id!r}")
        return tuple(row)

    # -- submit and grow -----------------------------------------------------------------
    def submit(
        self,
        job_id: str,
        *,
        name: str,
        spec_text: str,
        sha256: str,
        ranges: Sequence[RangePlan],
        now: float | None = None,
        max_attempts: int | None = None,
    ) -> None:
        """Add a job and its unit ranges (every unit queued, in plan order)."""
        now = time.time() if now is None else now
        if sum(r.count for r in ranges) == 0:
            raise LedgerError("units: a job needs at least one unit")

        def tx() -> None:
            if self.db.execute("SELECT 1 FROM jobs WHERE job_id=?", (job_id,)).fetchone():
                raise LedgerError(f"job_id: {job_id!r} already exists")
            seq = self.db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs").fetchone()[0]
            self.db.execute(
                "INSERT INTO jobs (job_id, seq, name, spec_text, sha256, state, max_attempts,"
                " created) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    job_id, seq, name, spec_text, sha256, JobState.RUNNING,
                    max_attempts or self.max_attempts, now,
                ),
            )  # fmt: skip
            self._add(job_id, ranges, check_known=False)

        self._run(tx)

    def add_units(self, job_id: str, ranges: Sequence[RangePlan]) -> int:
        """Add units to a running job; units it already has are left alone. Returns how
        many were new."""
        return int(self._run(self._add_checked, job_id, ranges))

    def _add_checked(self, job_id: str, ranges: Sequence[RangePlan]) -> int:
        (state,) = self._job(job_id)
        if state not in JOB_TRANSITIONS["grow"].source:
            raise LedgerError(f"job_id: job {job_id} is {state}; units are added to running jobs")
        return self._add(job_id, ranges, check_known=True)

    def _add(self, job_id: str, ranges: Sequence[RangePlan], *, check_known: bool) -> int:
        n_ranges, n_total = self._job(job_id, "n_ranges, n_total")
        added = 0
        seen: dict[str, int] = {}
        for r in ranges:
            check_range(r)
            if seen.setdefault(r.id_prefix, r.id_width) != r.id_width:
                raise LedgerError(f"units: {r.id_prefix!r} with two id widths")
            parts = self._unknown_parts(job_id, r) if check_known else [r]
            for part in parts:
                self.db.execute(
                    "INSERT INTO ranges (job_id, seq, kind, id_prefix, id_width, first, count,"
                    " samples, per_unit) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        job_id, n_ranges, part.kind, part.id_prefix, part.id_width, part.first,
                        part.count, part.samples, part.per_unit,
                    ),
                )  # fmt: skip
                n_ranges += 1
                added += part.count
                d = self._delta(job_id).counts
                for col in ("n_total", "n_queued", "n_fresh"):
                    d[col] += part.count
                d["samples_total"] += part.samples
        self.db.execute("UPDATE jobs SET n_ranges=? WHERE job_id=?", (n_ranges, job_id))
        if n_total + added > MAX_UNITS:
            raise LedgerError(f"units: {n_total + added} units, at most {MAX_UNITS} per job")
        return added

    def _unknown_parts(self, job_id: str, r: RangePlan) -> list[RangePlan]:
        """The parts of ``r`` that no existing range of the job covers."""
        lo, hi = r.first, r.first + r.count
        rows = self.db.execute(
            "SELECT first, count, id_width FROM ranges WHERE job_id=? AND id_prefix=?"
            " AND first<? AND first>=COALESCE((SELECT first FROM ranges WHERE job_id=?"
            " AND id_prefix=? AND first<=? ORDER BY first DESC LIMIT 1), ?) ORDER BY first",
            (job_id, r.id_prefix, hi, job_id, r.id_prefix, lo, lo),
        ).fetchall()
        parts, at = [], lo
        for first, count, width in rows:
            if width != r.id_width:
                raise LedgerError(f"units: {r.id_prefix!r} already has ids {width} digits wide")
            if first > at:
                parts.append(sub_range(r, at, min(first, hi)))
            at = max(at, first + count)
        if at < hi:
            parts.append(sub_range(r, at, hi))
        return parts

    # -- leases --------------------------------------------------------------------------
    def lease(
        self, worker_id: str, max_units: int = 1, *, share: int = 1, now: float | None = None
    ) -> list[Granted]:
        """Hand out up to ``max_units`` queued units (oldest job first; within a job,
        re-queued units before fresh ones) to one worker.

        With ``share`` workers asking, one request takes at most a ``2·share``-th of a
        job's queued units (at least one): a worker whose idea of a unit's length is
        stale (tiny units last job, long ones now) cannot take a job all for itself.
        """
        now = time.time() if now is None else now
        want, share = max(1, int(max_units)), max(1, int(share))
        return list(self._run(self._lease, worker_id, want, share, now))

    def _lease(self, worker_id: str, want: int, share: int, now: float) -> list[Granted]:
        db = self.db
        deadline = now + self.lease_seconds
        grants: list[Granted] = []
        after = 0
        while len(grants) < want:
            job = db.execute(
                "SELECT job_id, seq, n_queued - n_fresh, n_fresh, cursor, n_ranges, n_rows"
                " FROM jobs WHERE state='running' AND n_queued>0 AND seq>? ORDER BY seq LIMIT 1",
                (after,),
            ).fetchone()
            if job is None:
                break
            job_id, after, requeued, fresh, cursor, n_ranges, n_rows = job
            delta = self._delta(job_id)
            take = want  # how far this job may fill the grants
            if share > 1:
                take = min(want, len(grants) + max(1, -(-(requeued + fresh) // (2 * share))))

            if requeued:
                rows = db.execute(
                    "SELECT unit_id, n_samples FROM units WHERE job_id=? AND state='queued'"
                    " ORDER BY seq LIMIT ?",
                    (job_id, take - len(grants)),
                ).fetchall()
                for unit_id, n in rows:
                    lease_id = self._lease_id()
                    self._set(
                        job_id, unit_id, "lease",
                        "lease_id=?, worker_id=?, deadline=?, leased_at=?, attempts=attempts+1",
                        (lease_id, worker_id, deadline, now),
                    )  # fmt: skip
                    grants.append(Granted(lease_id, job_id, unit_id, int(n), deadline))
                    delta.move(Q, L)
            while len(grants) < take and fresh > 0 and cursor < n_ranges:
                r = db.execute(
                    "SELECT kind, id_prefix, id_width, first, count, samples, per_unit, next"
                    " FROM ranges WHERE job_id=? AND seq=?",
                    (job_id, cursor),
                ).fetchone()
                plan, nxt = RangePlan(r[0], r[1], r[2], r[4], r[5], r[6], r[3]), r[7]
                while len(grants) < take and nxt < plan.count:
                    k = plan.first + nxt
                    nxt += 1
                    unit_id, n = plan.unit_id(k), plan.n_samples(k)
                    lease_id = self._lease_id()
                    cur = db.execute(
                        "INSERT INTO units (job_id, unit_id, seq, n_samples, state, attempts,"
                        " lease_id, worker_id, deadline, leased_at)"
                        " VALUES (?, ?, ?, ?, ?, 1, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
                        (job_id, unit_id, n_rows, n, L, lease_id, worker_id, deadline, now),
                    )
                    if cur.rowcount == 0:  # skipped or reported before it was ever leased
                        continue
                    n_rows += 1
                    fresh -= 1
                    grants.append(Granted(lease_id, job_id, unit_id, n, deadline))
                    delta.move(Q, L, fresh=True)
                db.execute(
                    "UPDATE ranges SET next=? WHERE job_id=? AND seq=?", (nxt, job_id, cursor)
                )
                if nxt >= plan.count:
                    cursor += 1
            db.execute(
                "UPDATE jobs SET cursor=?, n_rows=? WHERE job_id=?", (cursor, n_rows, job_id)
            )
            self._flush()  # the next job query must see this job's counters
        return grants

    def renew(
        self, worker_id: str, lease_ids: Iterable[str], *, now: float | None = None
    ) -> tuple[list[str], list[str]]:
        """Extend live leases held by ``worker_id``; returns (valid, revoked)."""
        now = time.time() if now is None else now

        def tx() -> tuple[list[str], list[str]]:
            valid, revoked = [], []
            for lease_id in lease_ids:
                cur = self.db.execute(
                    "UPDATE units SET deadline=? WHERE lease_id=? AND worker_id=?"
                    " AND state='leased'",
                    (now + self.lease_seconds, lease_id, worker_id),
                )
                (valid if cur.rowcount else revoked).append(lease_id)
            return valid, revoked

        return self._run(tx)  # type: ignore[no-any-return]

    def release(
        self,
        worker_id: str,
        lease_id: str,
        *,
        error: str | None = None,
        now: float | None = None,
    ) -> Requeued | None:
        """A worker gives a unit back: a hand-back (no error) or a failed computation."""
        now = time.time() if now is None else now

        def tx() -> Requeued | None:
            row = self.db.execute(
                "SELECT job_id, unit_id FROM units WHERE lease_id=? AND worker_id=?"
                " AND state='leased'",
                (lease_id, worker_id),
            ).fetchone()
            if row is None:
                return None
            job_id, unit_id = row
            if error is None:
                self._requeue(job_id, unit_id, lease_id, now, "released")
                return Requeued(job_id, unit_id, "released", False)
            return self._failure(job_id, unit_id, lease_id, now, "error", error)

        return self._run(tx)  # type: ignore[no-any-return]

    def expire(self, *, now: float | None = None) -> list[Requeued]:
        """Re-queue (or fail) every unit whose lease deadline has passed."""
        now = time.time() if now is None else now

        def tx() -> list[Requeued]:
            rows = self.db.execute(
                "SELECT job_id, unit_id, lease_id FROM units WHERE state='leased' AND deadline<?",
                (now,),
            ).fetchall()
            out = [self._failure(j, u, lid, now, "expired", "lease expired") for j, u, lid in rows]
            return [r for r in out if r is not None]

        # the common case, nothing overdue, costs one index probe and no write transaction
        probe = self.db.execute(
            "SELECT 1 FROM units WHERE state='leased' AND deadline<? LIMIT 1", (now,)
        ).fetchone()
        return self._run(tx) if probe else []  # type: ignore[no-any-return]

    def worker_lost(
        self, worker_id: str, *, now: float | None = None, count: bool = True
    ) -> list[Requeued]:
        """A worker's liveliness token vanished: its leases are re-queued at once.

        With ``count=False`` no failure is recorded yet: the caller decides later (with
        :meth:`charge`) whether the worker really died or only lost its router for a
        moment and came back.
        """
        now = time.time() if now is None else now
        why = f"worker {worker_id} lost"

        def tx() -> list[Requeued]:
            rows = self.db.execute(
                "SELECT job_id, unit_id, lease_id FROM units INDEXED BY units_deadline"
                " WHERE state='leased' AND worker_id=?",
                (worker_id,),
            ).fetchall()
            if count:
                out = [self._failure(j, u, lid, now, "lost", why) for j, u, lid in rows]
                return [r for r in out if r is not None]
            for j, u, lid in rows:
                self._requeue(j, u, lid, now, "lost")
            return [Requeued(j, u, why, False) for j, u, _ in rows]

        return self._run(tx)  # type: ignore[no-any-return]

    def charge(
        self, job_id: str, unit_id: str, why: str, *, now: float | None = None
    ) -> Requeued | None:
        """Count one failure against a unit after the fact (its worker never came back).

        The unit keeps its current state unless the failure reaches the limit, which
        fails it and its job. Nothing happens to a unit that is already finished.
        """
        now = time.time() if now is None else now

        def tx() -> Requeued | None:
            row = self.db.execute(
                "SELECT u.state, u.failures + 1, j.max_attempts, j.state FROM units u"
                " JOIN jobs j USING (job_id) WHERE u.job_id=? AND u.unit_id=?",
                (job_id, unit_id),
            ).fetchone()
            if row is None or row[0] not in UNIT_TRANSITIONS["fail"].source or row[3] != "running":
                return None
            state, failures, limit, _ = row
            self.db.execute(
                "UPDATE units SET failures=?, last_error=? WHERE job_id=? AND unit_id=?",
                (failures, why, job_id, unit_id),
            )
            if failures < limit:
                return Requeued(job_id, unit_id, why, False)
            self._fail_unit(job_id, unit_id, state, failures, limit, why, now)
            return Requeued(job_id, unit_id, why, True)

        return self._run(tx)  # type: ignore[no-any-return]

    def recover(self, *, now: float | None = None) -> int:
        """After a coordinator restart: every outstanding lease is void (not a failure)."""
        now = time.time() if now is None else now

        def tx() -> int:
            rows = self.db.execute(
                "SELECT job_id, unit_id, lease_id FROM units INDEXED BY units_deadline"
                " WHERE state='leased'"
            ).fetchall()
            for j, u, lid in rows:
                self._requeue(j, u, lid, now, "coordinator-restart")
            return len(rows)

        return int(self._run(tx))

    # -- completion ----------------------------------------------------------------------
    def unit_done(
        self, job_id: str, unit_id: str, *, now: float | None = None
    ) -> tuple[str, bool, bool]:
        """One unit's result is persisted: (job state, ignored, complete). See
        :meth:`units_done`; an id the job does not have is a :class:`LedgerError`."""
        out = self.units_done(job_id, [unit_id], now=now)
        if out.unknown:
            raise LedgerError(f"unit_id: job {job_id} has no unit {unit_id!r}")
        return out.state, bool(out.ignored), out.complete

    def units_done(
        self,
        job_id: str,
        unit_ids: Sequence[str],
        *,
        add: Sequence[RangePlan] = (),
        skip: Sequence[str] = (),
        now: float | None = None,
    ) -> Completion:
        """The aggregator has persisted these units' results.

        Idempotent: a unit reported again is a duplicate and changes nothing. ``add``
        and ``skip`` (adaptive refinement) are applied in the same transaction, before
        the job's completeness is decided; both are ignored once the job has stopped
        running (a retried batch whose first delivery was applied). The job is complete
        (state ``merging``) when no unit is queued or leased; ``complete`` stays true
        while it waits for its certificate, so a restarted aggregator that re-announces
        learns it must merge.
        """
        now = time.time() if now is None else now
        return self._run(self._units_done, job_id, unit_ids, add, skip, now)  # type: ignore[no-any-return]

    def _units_done(
        self,
        job_id: str,
        unit_ids: Sequence[str],
        add: Sequence[RangePlan],
        skip: Sequence[str],
        now: float,
    ) -> Completion:
        (state,) = self._job(job_id)
        running = state == JobState.RUNNING
        ignored, unknown = [], []
        delta = self._delta(job_id)
        for unit_id in unit_ids:
            row = self._unit_row(job_id, unit_id)
            if row is None:
                unknown.append(unit_id)
                continue
            ustate, current_lease, n, fresh = row
            if not running or ustate not in UNIT_TRANSITIONS["done"].source:
                ignored.append(unit_id)
                continue
            if current_lease is not None:
                # the current lease ends "done" even when an earlier one (expired, its
                # worker stopped) delivered: which lease's result won is the aggregator's
                self._end_attempt(job_id, unit_id, now, "done")
            if fresh:
                self._insert_row(job_id, unit_id, n, D)
            else:
                self._set(job_id, unit_id, "done", "lease_id=NULL, deadline=NULL")
            delta.move(ustate, D, n, fresh=fresh)
        added = skipped = 0
        if running:  # a job that no longer runs neither grows nor skips (a retried batch)
            added = self._add(job_id, add, check_known=True) if add else 0
            skipped = self._skip(job_id, skip, now) if skip else 0
            state = self._settle(job_id)
        return Completion(state, tuple(ignored), tuple(unknown), added, skipped)

    def skip(self, job_id: str, unit_ids: Sequence[str], *, now: float | None = None) -> int:
        """Mark queued or leased units as not needed; returns how many changed. May
        complete the job (see :meth:`units_done`, which does this atomically)."""
        now = time.time() if now is None else now

        def tx() -> int:
            (state,) = self._job(job_id)
            if state != JobState.RUNNING:
                return 0
            n = self._skip(job_id, unit_ids, now)
            self._settle(job_id)
            return n

        return int(self._run(tx))

    def _skip(self, job_id: str, unit_ids: Sequence[str], now: float) -> int:
        n = 0
        for unit_id in unit_ids:
            row = self._unit_row(job_id, unit_id)
            if row is None:
                raise LedgerError(f"skip: job {job_id} has no unit {unit_id!r}")
            ustate, lease_id, n_samples, fresh = row
            if ustate not in UNIT_TRANSITIONS["skip"].source:
                continue
            if fresh:
                self._insert_row(job_id, unit_id, n_samples, UnitState.SKIPPED)
            else:
                if lease_id is not None:
                    self._end_attempt(job_id, unit_id, now, "skipped")
                self._set(job_id, unit_id, "skip", "lease_id=NULL, deadline=NULL")
            self._delta(job_id).move(ustate, UnitState.SKIPPED, fresh=fresh)
            n += 1
        return n

    def _settle(self, job_id: str) -> str:
        """The job's state after this transaction's unit changes: complete when nothing
        is queued or leased any more."""
        self._flush()
        state, queued, leased = self._job(job_id, "state, n_queued, n_leased")
        if state in JOB_TRANSITIONS["complete"].source and queued == 0 and leased == 0:
            self.db.execute(
                f"UPDATE jobs SET state=? WHERE job_id=? AND state IN {_JOB_SRC['complete']}",
                (JobState.MERGING, job_id),
            )
            return JobState.MERGING
        return str(state)

    def job_done(self, job_id: str, certificate: str, *, now: float | None = None) -> str:
        """The certificate is written; idempotent. Returns the job state."""
        now = time.time() if now is None else now

        def tx() -> str:
            (state,) = self._job(job_id)
            if state in JOB_TRANSITIONS["certify"].source:
                self.db.execute(
                    "UPDATE jobs SET state=?, certificate=?, finished=? WHERE job_id=?",
                    (JobState.DONE, certificate, now, job_id),
                )
                return JobState.DONE
            if state == JobState.RUNNING:
                raise LedgerError(f"job_id: {job_id} still has units to compute")
            return str(state)

        return self._run(tx)  # type: ignore[no-any-return]

    def fail_job(self, job_id: str, reason: str, *, now: float | None = None) -> str:
        """The certificate cannot be produced (merge failed): the job fails with ``reason``."""
        return self._stop(job_id, "fail", JobState.FAILED, reason, now)

    def cancel(self, job_id: str, *, now: float | None = None) -> str:
        """Stop a job: its queued and leased units will never be handed out again.
        Idempotent; a finished job keeps its state."""
        return self._stop(job_id, "cancel", JobState.CANCELED, "canceled by operator", now)

    def _stop(self, job_id: str, event: str, target: str, reason: str, now: float | None) -> str:
        now = time.time() if now is None else now

        def tx() -> str:
            (state,) = self._job(job_id)
            if state not in JOB_TRANSITIONS[event].source:
                return str(state)
            self._stop_job(job_id, target, reason, now)
            return target

        return self._run(tx)  # type: ignore[no-any-return]

    # -- queries -------------------------------------------------------------------------
    def spec(self, job_id: str) -> str:
        return str(self._job(job_id, "spec_text")[0])

    def jobs(self, job_id: str | None = None, *, recent: int = 100) -> list[JobRow]:
        """One job, or every running/merging job and the ``recent`` latest others, in
        submission order. Reads job rows only (counters), never units."""
        if job_id is not None:
            return [JobRow(*self._job(job_id, JOB_COLUMNS))]
        rows = self.db.execute(
            f"SELECT seq, {JOB_COLUMNS} FROM jobs WHERE state IN ('running', 'merging')"
            f" UNION SELECT * FROM (SELECT seq, {JOB_COLUMNS} FROM jobs ORDER BY seq DESC LIMIT ?)"
            " ORDER BY seq",
            (recent,),
        ).fetchall()
        return [JobRow(*r[1:]) for r in rows]

    def holdings(self, job_id: str, per_worker: int = 8) -> dict[str, tuple[int, list[str]]]:
        """What each worker holds of the job: worker id → (units leased, the first
        ``per_worker`` of them by lease time). Reads the live leases only (the partial
        lease index), in time proportional to the leases outstanding, never to the job."""
        rows = self.db.execute(
            "SELECT worker_id, unit_id, n FROM (SELECT worker_id, unit_id,"
            " ROW_NUMBER() OVER (PARTITION BY worker_id ORDER BY leased_at, unit_id) AS k,"
            " COUNT(*) OVER (PARTITION BY worker_id) AS n FROM units INDEXED BY units_deadline"
            " WHERE state='leased' AND job_id=?) WHERE k<=? ORDER BY worker_id, k",
            (job_id, per_worker),
        ).fetchall()
        out: dict[str, tuple[int, list[str]]] = {}
        for worker_id, unit_id, n in rows:
            out.setdefault(worker_id, (int(n), []))[1].append(unit_id)
        return out

    def unit(self, job_id: str, unit_id: str) -> dict[str, Any]:
        """A unit's row; a unit never leased reads as queued (or canceled in a stopped job)
        with no attempts."""
        cur = self.db.execute("SELECT * FROM units WHERE job_id=? AND unit_id=?", (job_id, unit_id))
        row = cur.fetchone()
        if row is not None:
            return dict(zip([d[0] for d in cur.description], row, strict=True))
        found = self._unit_row(job_id, unit_id)
        if found is None:
            raise LedgerError(f"unit_id: job {job_id} has no unit {unit_id!r}")
        return {
            "job_id": job_id, "unit_id": unit_id, "n_samples": found[2], "state": found[0],
            "attempts": 0, "failures": 0, "lease_id": None, "worker_id": None,
        }  # fmt: skip

    def attempts(self, job_id: str) -> list[dict[str, Any]]:
        """Every lease of the job, ended or live (a diagnostic query: it reads the whole
        attempts table)."""
        cur = self.db.execute(
            "SELECT lease_id, job_id, unit_id, worker_id, started, ended, outcome, error"
            " FROM attempts WHERE job_id=? UNION ALL SELECT lease_id, job_id, unit_id,"
            " worker_id, leased_at, NULL, NULL, NULL FROM units INDEXED BY units_deadline"
            " WHERE state='leased' AND job_id=? ORDER BY 5",
            (job_id, job_id),
        )
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]

    def audit(self, job_id: str) -> dict[str, int]:
        """Units per state counted the slow way (rows, and the ranges' units without a
        row), for tests and operators to check the job row's counters against."""
        (state,) = self._job(job_id)
        counts = Counter(
            dict(
                self.db.execute(
                    "SELECT state, COUNT(*) FROM units WHERE job_id=? GROUP BY state", (job_id,)
                ).fetchall()
            )
        )
        total = self.db.execute(
            "SELECT COALESCE(SUM(count), 0) FROM ranges WHERE job_id=?", (job_id,)
        ).fetchone()[0]
        virtual = total - sum(counts.values())
        counts[Q if state == JobState.RUNNING else UnitState.CANCELED] += virtual
        return {s.value: int(counts.get(s.value, 0)) for s in UnitState} | {
            "total": int(total),
            "fresh": int(virtual) if state == JobState.RUNNING else 0,
        }

    # -- internals -----------------------------------------------------------------------
    def _range_of(self, job_id: str, unit_id: str) -> RangePlan | None:
        prefix, k, _ = split_id(unit_id)
        r = self.db.execute(
            "SELECT kind, id_prefix, id_width, count, samples, per_unit, first FROM ranges"
            " WHERE job_id=? AND id_prefix=? AND first<=? ORDER BY first DESC LIMIT 1",
            (job_id, prefix, k),
        ).fetchone()
        if r is None:
            return None
        plan = RangePlan(*r)
        if k >= plan.first + plan.count or plan.unit_id(k) != unit_id:
            return None
        return plan

    def _unit_row(self, job_id: str, unit_id: str) -> tuple[str, str | None, int, bool] | None:
        """(state, lease_id, n_samples, fresh) of a unit, with or without its own row."""
        row = self.db.execute(
            "SELECT state, lease_id, n_samples FROM units WHERE job_id=? AND unit_id=?",
            (job_id, unit_id),
        ).fetchone()
        if row is not None:
            return row[0], row[1], row[2], False
        plan = self._range_of(job_id, unit_id)
        if plan is None:
            return None
        (state,) = self._job(job_id)
        k = split_id(unit_id)[1]
        ustate = Q if state in (JobState.RUNNING, JobState.MERGING) else UnitState.CANCELED
        return ustate, None, plan.n_samples(k), ustate == Q

    def _insert_row(self, job_id: str, unit_id: str, n_samples: int, state: str) -> None:
        (n_rows,) = self._job(job_id, "n_rows")
        self.db.execute(
            "INSERT INTO units (job_id, unit_id, seq, n_samples, state) VALUES (?, ?, ?, ?, ?)",
            (job_id, unit_id, n_rows, n_samples, state),
        )
        self.db.execute("UPDATE jobs SET n_rows=n_rows+1 WHERE job_id=?", (job_id,))

    def _set(
        self, job_id: str, unit_id: str, event: str, sets: str = "", args: tuple[Any, ...] = ()
    ) -> None:
        """Apply transition ``event`` to a unit's row, refusing a row not in its source."""
        assign = f"state='{UNIT_TRANSITIONS[event].target}'" + (f", {sets}" if sets else "")
        cur = self.db.execute(
            f"UPDATE units SET {assign} WHERE job_id=? AND unit_id=? AND state IN {_SRC[event]}",
            (*args, job_id, unit_id),
        )
        if cur.rowcount != 1:
            raise LedgerError(f"unit_id: {unit_id} of {job_id} cannot {event} from its state")

    def _lease_id(self) -> str:
        if self._lease_n >= 1 << 32:
            self._lease_prefix, self._lease_n = secrets.token_hex(4), 0
        self._lease_n += 1
        return f"{self._lease_prefix}{self._lease_n:08x}"

    def _end_attempt(
        self, job_id: str, unit_id: str, now: float, outcome: str, error: str | None = None
    ) -> None:
        """Log the unit's live lease as ended (before its row forgets the lease)."""
        self.db.execute(
            "INSERT INTO attempts (lease_id, job_id, unit_id, worker_id, started, ended,"
            " outcome, error) SELECT lease_id, job_id, unit_id, worker_id, leased_at, ?, ?, ?"
            " FROM units WHERE job_id=? AND unit_id=? AND state='leased'",
            (now, outcome, error, job_id, unit_id),
        )

    def _requeue(self, job_id: str, unit_id: str, lease_id: str, now: float, outcome: str) -> None:
        """A leased unit back to the queue without a failure counted."""
        self._end_attempt(job_id, unit_id, now, outcome)
        self._set(job_id, unit_id, "requeue", "lease_id=NULL, worker_id=NULL, deadline=NULL")
        self._delta(job_id).move(L, Q)

    def _failure(
        self, job_id: str, unit_id: str, lease_id: str, now: float, outcome: str, why: str
    ) -> Requeued | None:
        """A leased unit's attempt ended badly: re-queued with one more failure, or failed
        (and its job) at the limit. ``None`` if the lease is no longer current (an earlier
        failure in the same transaction stopped the job)."""
        row = self.db.execute(
            "SELECT u.state, u.lease_id, u.failures + 1, j.max_attempts FROM units u"
            " JOIN jobs j USING (job_id) WHERE u.job_id=? AND u.unit_id=?",
            (job_id, unit_id),
        ).fetchone()
        if row is None or row[0] != L or row[1] != lease_id:
            return None
        _, _, failures, limit = row
        self._end_attempt(job_id, unit_id, now, outcome, why if outcome == "error" else None)
        if failures >= limit:
            self._fail_unit(job_id, unit_id, L, failures, limit, why, now)
            return Requeued(job_id, unit_id, why, True)
        self._set(
            job_id, unit_id, "requeue",
            "failures=?, last_error=?, lease_id=NULL, worker_id=NULL, deadline=NULL",
            (failures, why),
        )  # fmt: skip
        self._delta(job_id).move(L, Q)
        return Requeued(job_id, unit_id, why, False)

    def _fail_unit(
        self, job_id: str, unit_id: str, ustate: str, failures: int, limit: int, why: str,
        now: float,
    ) -> None:  # fmt: skip
        self._set(
            job_id, unit_id, "fail",
            "failures=?, last_error=?, lease_id=NULL, worker_id=NULL, deadline=NULL",
            (failures, why),
        )  # fmt: skip
        self._delta(job_id).move(ustate, UnitState.FAILED)
        reason = f"unit {unit_id} failed {failures} times (limit {limit}); last: {why}"
        self._stop_job(job_id, JobState.FAILED, reason, now)

    def _stop_job(self, job_id: str, state: str, reason: str, now: float) -> None:
        """The job stops: its open units are canceled — rows by partial index, units never
        leased by closing the ranges — in time proportional to the units outstanding."""
        db = self.db
        self._flush()
        db.execute(
            "UPDATE jobs SET state=?, reason=?, finished=? WHERE job_id=?",
            (state, reason, now, job_id),
        )
        db.execute(
            "INSERT INTO attempts (lease_id, job_id, unit_id, worker_id, started, ended,"
            " outcome) SELECT lease_id, job_id, unit_id, worker_id, leased_at, ?, ? FROM units"
            " INDEXED BY units_deadline WHERE state='leased' AND job_id=?",
            (now, state, job_id),
        )
        cancel = f"state='{UNIT_TRANSITIONS['cancel'].target}', lease_id=NULL, deadline=NULL"
        for open_state in sorted(UNIT_TRANSITIONS["cancel"].source):
            # the state as a literal: only then may SQLite use the partial index
            db.execute(
                f"UPDATE units SET {cancel} WHERE job_id=? AND state='{open_state}'", (job_id,)
            )
        db.execute(
            "UPDATE jobs SET n_canceled = n_canceled + n_queued + n_leased, n_queued=0,"
            " n_leased=0, n_fresh=0, cursor=n_ranges WHERE job_id=?",
            (job_id,),
        )
