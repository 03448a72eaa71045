"""The coordinator's durable ledger: jobs, units, leases and attempts in SQLite (WAL).

A state machine with one method per transition, each one SQL transaction, testable
without any network. Time is an explicit argument (wall-clock seconds) so tests can
drive deadlines and a restarted coordinator can compare them with stored ones.

Unit states::

    queued ──lease──▶ leased ──unit_done──▶ done
      ▲                 │
      └─ expire / worker_lost / release(error) while failures < max_attempts
                        │
                        └─ ... once failures reach max_attempts ──▶ failed  (job: failed)

    release(no error)   (a draining worker hands the unit back): queued, no failure counted
    recover()           (coordinator restart): every leased unit queued, no failure counted
    worker_lost(count=False) + charge()  a lost worker's units are re-queued at once and
                        the failure counted only if the worker does not come back
    cancel(job)         queued/leased units: canceled

Attempt accounting (decided here, documented for operators): ``attempts`` counts leases
granted, ``failures`` counts attempts that ended badly *because of the unit or its worker*
(lease expired, worker's liveliness lost, computation raised). Only ``failures`` is held
against ``max_attempts``. A coordinator restart is nobody's fault but the coordinator's, so
re-queueing outstanding leases on restart does not count — restarts alone can never fail a
job. A result for a unit that arrives after its lease was reassigned is still accepted
(results are deterministic); the aggregator keeps the first result per unit.

Job states: ``running`` → ``merging`` (all units done; the aggregator writes the
certificate) → ``done``; or ``failed`` (with a reason) / ``canceled``.
"""

from __future__ import annotations

import secrets
import sqlite3
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpicert.shared.errors import BpicertError

__all__ = ["Ledger", "LedgerError", "UnitPlan", "Granted", "Requeued", "JobRow"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    job_id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,
    name TEXT NOT NULL,
    spec_text TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    state TEXT NOT NULL,
    reason TEXT,
    certificate TEXT,
    max_attempts INTEGER NOT NULL,
    created REAL NOT NULL,
    finished REAL
);
CREATE TABLE IF NOT EXISTS units (
    job_id TEXT NOT NULL,
    unit_id TEXT NOT NULL,
    job_seq INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    kind TEXT NOT NULL,
    n_samples INTEGER NOT NULL,
    cost REAL NOT NULL,
    state TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    failures INTEGER NOT NULL DEFAULT 0,
    lease_id TEXT,
    worker_id TEXT,
    deadline REAL,
    last_error TEXT,
    PRIMARY KEY (job_id, unit_id)
);
CREATE INDEX IF NOT EXISTS units_queue ON units (state, job_seq, seq);
CREATE INDEX IF NOT EXISTS units_lease ON units (lease_id);
CREATE INDEX IF NOT EXISTS units_worker ON units (worker_id, state);
CREATE TABLE IF NOT EXISTS attempts (
    lease_id TEXT PRIMARY KEY,
    job_id TEXT NOT NULL,
    unit_id TEXT NOT NULL,
    worker_id TEXT NOT NULL,
    started REAL NOT NULL,
    ended REAL,
    outcome TEXT,
    error TEXT
);
"""


class LedgerError(BpicertError):
    """A transition that does not apply (unknown job, unknown unit...)."""


@dataclass(frozen=True)
class UnitPlan:
    unit_id: str
    kind: str
    n_samples: int
    cost: float


@dataclass(frozen=True)
class Granted:
    lease_id: str
    job_id: str
    unit_id: str
    n_samples: int
    deadline: float


@dataclass(frozen=True)
class Requeued:
    job_id: str
    unit_id: str
    why: str
    job_failed: bool


@dataclass(frozen=True)
class JobRow:
    job_id: str
    name: str
    state: str
    reason: str | None
    certificate: str | None
    created: float
    units_total: int
    units_done: int
    samples_total: int
    samples_done: int
    leased: int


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
        self.db.executescript(_SCHEMA)

    def close(self) -> None:
        self.db.close()

    # -- helpers -------------------------------------------------------------------------
    def _tx(self) -> sqlite3.Connection:
        self.db.execute("BEGIN IMMEDIATE")
        return self.db

    def _commit(self) -> None:
        self.db.execute("COMMIT")

    def _rollback(self) -> None:
        if self.db.in_transaction:
            self.db.execute("ROLLBACK")

    def _job_state(self, job_id: str) -> str:
        row = self.db.execute("SELECT state FROM jobs WHERE job_id=?", (job_id,)).fetchone()
        if row is None:
            raise LedgerError(f"job_id: unknown job {job_id!r}")
        return str(row[0])

    # -- transitions ---------------------------------------------------------------------
    def submit(
        self,
        job_id: str,
        *,
        name: str,
        spec_text: str,
        sha256: str,
        units: Sequence[UnitPlan],
        now: float | None = None,
        max_attempts: int | None = None,
    ) -> None:
        """Add a job and all its units (queued, in plan order)."""
        now = time.time() if now is None else now
        if not units:
            raise LedgerError("units: a job needs at least one unit")
        ids = [u.unit_id for u in units]
        if len(set(ids)) != len(ids):
            raise LedgerError("units: unit ids are not unique")
        db = self._tx()
        try:
            if db.execute("SELECT 1 FROM jobs WHERE job_id=?", (job_id,)).fetchone():
                raise LedgerError(f"job_id: {job_id!r} already exists")
            seq = db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs").fetchone()[0]
            db.execute(
                "INSERT INTO jobs (job_id, seq, name, spec_text, sha256, state, max_attempts,"
                " created) VALUES (?, ?, ?, ?, ?, 'running', ?, ?)",
                (job_id, seq, name, spec_text, sha256, max_attempts or self.max_attempts, now),
            )
            db.executemany(
                "INSERT INTO units (job_id, unit_id, job_seq, seq, kind, n_samples, cost, state)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, 'queued')",
                [
                    (job_id, u.unit_id, seq, i, u.kind, int(u.n_samples), float(u.cost))
                    for i, u in enumerate(units)
                ],
            )
            self._commit()
        except BaseException:
            self._rollback()
            raise

    def lease(
        self, worker_id: str, max_units: int = 1, *, now: float | None = None
    ) -> list[Granted]:
        """Hand out up to ``max_units`` queued units (oldest job first) to one worker."""
        now = time.time() if now is None else now
        deadline = now + self.lease_seconds
        db = self._tx()
        try:
            rows = db.execute(
                "SELECT job_id, unit_id, n_samples FROM units WHERE state='queued'"
                " ORDER BY job_seq, seq LIMIT ?",
                (max(1, int(max_units)),),
            ).fetchall()
            grants = []
            for job_id, unit_id, n in rows:
                lease_id = secrets.token_hex(8)
                db.execute(
                    "UPDATE units SET state='leased', lease_id=?, worker_id=?, deadline=?,"
                    " attempts=attempts+1 WHERE job_id=? AND unit_id=?",
                    (lease_id, worker_id, deadline, job_id, unit_id),
                )
                db.execute(
                    "INSERT INTO attempts (lease_id, job_id, unit_id, worker_id, started)"
                    " VALUES (?, ?, ?, ?, ?)",
                    (lease_id, job_id, unit_id, worker_id, now),
                )
                grants.append(Granted(lease_id, job_id, unit_id, int(n), deadline))
            self._commit()
            return grants
        except BaseException:
            self._rollback()
            raise

    def renew(
        self, worker_id: str, lease_ids: Iterable[str], *, now: float | None = None
    ) -> tuple[list[str], list[str]]:
        """Extend live leases held by ``worker_id``; returns (valid, revoked)."""
        now = time.time() if now is None else now
        valid, revoked = [], []
        db = self._tx()
        try:
            for lease_id in lease_ids:
                cur = db.execute(
                    "UPDATE units SET deadline=? WHERE lease_id=? AND worker_id=?"
                    " AND state='leased'",
                    (now + self.lease_seconds, lease_id, worker_id),
                )
                (valid if cur.rowcount else revoked).append(lease_id)
            self._commit()
        except BaseException:
            self._rollback()
            raise
        return valid, revoked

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
        db = self._tx()
        try:
            row = db.execute(
                "SELECT job_id, unit_id FROM units WHERE lease_id=? AND worker_id=?"
                " AND state='leased'",
                (lease_id, worker_id),
            ).fetchone()
            if row is None:
                self._commit()
                return None
            job_id, unit_id = row
            if error is None:
                self._end_attempt(lease_id, now, "released", None)
                db.execute(
                    "UPDATE units SET state='queued', lease_id=NULL, worker_id=NULL,"
                    " deadline=NULL WHERE job_id=? AND unit_id=?",
                    (job_id, unit_id),
                )
                out = Requeued(job_id, unit_id, "released", False)
            else:
                out = self._failure(job_id, unit_id, lease_id, now, "error", error)
            self._commit()
            return out
        except BaseException:
            self._rollback()
            raise

    def expire(self, *, now: float | None = None) -> list[Requeued]:
        """Re-queue (or fail) every unit whose lease deadline has passed."""
        now = time.time() if now is None else now
        rows = self.db.execute(
            "SELECT job_id, unit_id, lease_id FROM units WHERE state='leased' AND deadline<?",
            (now,),
        ).fetchall()
        return self._fail_leases(rows, now, "expired", "lease expired")

    def worker_lost(
        self, worker_id: str, *, now: float | None = None, count: bool = True
    ) -> list[Requeued]:
        """A worker's liveliness token vanished: its leases are re-queued at once.

        With ``count=False`` no failure is recorded yet: the caller decides later (with
        :meth:`charge`) whether the worker really died or only lost its router for a
        moment and came back.
        """
        now = time.time() if now is None else now
        rows = self.db.execute(
            "SELECT job_id, unit_id, lease_id FROM units WHERE state='leased' AND worker_id=?",
            (worker_id,),
        ).fetchall()
        if count:
            return self._fail_leases(rows, now, "lost", f"worker {worker_id} lost")
        self._tx()
        try:
            for job_id, unit_id, lease_id in rows:
                self._end_attempt(lease_id, now, "lost", None)
                self.db.execute(
                    "UPDATE units SET state='queued', lease_id=NULL, worker_id=NULL,"
                    " deadline=NULL WHERE job_id=? AND unit_id=?",
                    (job_id, unit_id),
                )
            self._commit()
        except BaseException:
            self._rollback()
            raise
        return [Requeued(j, u, f"worker {worker_id} lost", False) for j, u, _ in rows]

    def charge(
        self, job_id: str, unit_id: str, why: str, *, now: float | None = None
    ) -> Requeued | None:
        """Count one failure against a unit after the fact (its worker never came back).

        The unit keeps its current state unless the failure reaches the limit, which
        fails it and its job. Nothing happens to a unit that is already finished.
        """
        now = time.time() if now is None else now
        self._tx()
        try:
            row = self.db.execute(
                "SELECT u.state, u.failures + 1, j.max_attempts, j.state FROM units u"
                " JOIN jobs j USING (job_id) WHERE u.job_id=? AND u.unit_id=?",
                (job_id, unit_id),
            ).fetchone()
            if row is None or row[0] not in ("queued", "leased") or row[3] != "running":
                self._commit()
                return None
            _, failures, limit, _ = row
            self.db.execute(
                "UPDATE units SET failures=?, last_error=? WHERE job_id=? AND unit_id=?",
                (failures, why, job_id, unit_id),
            )
            failed = failures >= limit
            if failed:
                self.db.execute(
                    "UPDATE units SET state='failed', lease_id=NULL, worker_id=NULL,"
                    " deadline=NULL WHERE job_id=? AND unit_id=?",
                    (job_id, unit_id),
                )
                reason = f"unit {unit_id} failed {failures} times (limit {limit}); last: {why}"
                self._stop_job(job_id, "failed", reason, now)
            self._commit()
            return Requeued(job_id, unit_id, why, failed)
        except BaseException:
            self._rollback()
            raise

    def recover(self, *, now: float | None = None) -> int:
        """After a coordinator restart: every outstanding lease is void (not a failure)."""
        now = time.time() if now is None else now
        db = self._tx()
        try:
            db.execute(
                "UPDATE attempts SET ended=?, outcome='coordinator-restart' WHERE ended IS NULL",
                (now,),
            )
            cur = db.execute(
                "UPDATE units SET state='queued', lease_id=NULL, worker_id=NULL, deadline=NULL"
                " WHERE state='leased'"
            )
            self._commit()
            return cur.rowcount
        except BaseException:
            self._rollback()
            raise

    def unit_done(
        self, job_id: str, unit_id: str, *, lease_id: str | None = None, now: float | None = None
    ) -> tuple[str, bool, bool]:
        """The aggregator has persisted a unit's result: returns (job state, duplicate, complete).

        Idempotent: a second report of the same unit is a duplicate and changes nothing.
        ``complete`` is true while the job waits for its certificate (state ``merging``), so
        a restarted aggregator that re-announces learns it must still merge.
        """
        now = time.time() if now is None else now
        db = self._tx()
        try:
            jstate = self._job_state(job_id)
            row = db.execute(
                "SELECT state, lease_id FROM units WHERE job_id=? AND unit_id=?",
                (job_id, unit_id),
            ).fetchone()
            if row is None:
                raise LedgerError(f"unit_id: job {job_id} has no unit {unit_id!r}")
            ustate, current_lease = row
            duplicate = ustate == "done"
            if not duplicate and jstate == "running":
                if current_lease is not None:
                    self._end_attempt(current_lease, now, "done", None)
                if lease_id is not None and lease_id != current_lease:
                    self._end_attempt(lease_id, now, "done-late", None)
                db.execute(
                    "UPDATE units SET state='done', lease_id=NULL, deadline=NULL"
                    " WHERE job_id=? AND unit_id=?",
                    (job_id, unit_id),
                )
                left = db.execute(
                    "SELECT COUNT(*) FROM units WHERE job_id=? AND state!='done'", (job_id,)
                ).fetchone()[0]
                if left == 0:
                    db.execute("UPDATE jobs SET state='merging' WHERE job_id=?", (job_id,))
                    jstate = "merging"
            self._commit()
            return jstate, duplicate, jstate == "merging"
        except BaseException:
            self._rollback()
            raise

    def job_done(self, job_id: str, certificate: str, *, now: float | None = None) -> str:
        """The certificate is written; idempotent. Returns the job state."""
        now = time.time() if now is None else now
        db = self._tx()
        try:
            jstate = self._job_state(job_id)
            if jstate == "merging":
                db.execute(
                    "UPDATE jobs SET state='done', certificate=?, finished=? WHERE job_id=?",
                    (certificate, now, job_id),
                )
                jstate = "done"
            elif jstate == "running":
                raise LedgerError(f"job_id: {job_id} still has units to compute")
            self._commit()
            return jstate
        except BaseException:
            self._rollback()
            raise

    def fail_job(self, job_id: str, reason: str, *, now: float | None = None) -> str:
        """The certificate cannot be produced (merge failed): the job fails with ``reason``."""
        now = time.time() if now is None else now
        self._tx()
        try:
            jstate = self._job_state(job_id)
            if jstate in ("running", "merging"):
                self._stop_job(job_id, "failed", reason, now)
                jstate = "failed"
            self._commit()
            return jstate
        except BaseException:
            self._rollback()
            raise

    def cancel(self, job_id: str, *, now: float | None = None) -> str:
        """Stop a job: its queued and leased units will never be handed out again."""
        now = time.time() if now is None else now
        self._tx()
        try:
            jstate = self._job_state(job_id)
            if jstate in ("running", "merging"):
                self._stop_job(job_id, "canceled", "canceled by operator", now)
                jstate = "canceled"
            self._commit()
            return jstate
        except BaseException:
            self._rollback()
            raise

    # -- queries -------------------------------------------------------------------------
    def spec(self, job_id: str) -> str:
        row = self.db.execute("SELECT spec_text FROM jobs WHERE job_id=?", (job_id,)).fetchone()
        if row is None:
            raise LedgerError(f"job_id: unknown job {job_id!r}")
        return str(row[0])

    def jobs(self, job_id: str | None = None) -> list[JobRow]:
        where, args = ("WHERE j.job_id=?", (job_id,)) if job_id else ("", ())
        rows = self.db.execute(
            "SELECT j.job_id, j.name, j.state, j.reason, j.certificate, j.created,"
            " COUNT(u.unit_id), SUM(u.state='done'), SUM(u.n_samples),"
            " SUM(CASE WHEN u.state='done' THEN u.n_samples ELSE 0 END), SUM(u.state='leased')"
            f" FROM jobs j JOIN units u USING (job_id) {where} GROUP BY j.job_id ORDER BY j.seq",
            args,
        ).fetchall()
        if job_id and not rows:
            raise LedgerError(f"job_id: unknown job {job_id!r}")
        return [
            JobRow(
                r[0],
                r[1],
                r[2],
                r[3],
                r[4],
                r[5],
                r[6],
                r[7] or 0,
                r[8] or 0,
                r[9] or 0,
                r[10] or 0,
            )
            for r in rows
        ]

    def unit(self, job_id: str, unit_id: str) -> dict[str, Any]:
        cur = self.db.execute("SELECT * FROM units WHERE job_id=? AND unit_id=?", (job_id, unit_id))
        row = cur.fetchone()
        if row is None:
            raise LedgerError(f"unit_id: job {job_id} has no unit {unit_id!r}")
        return dict(zip([d[0] for d in cur.description], row, strict=True))

    def attempts(self, job_id: str) -> list[dict[str, Any]]:
        cur = self.db.execute("SELECT * FROM attempts WHERE job_id=? ORDER BY started", (job_id,))
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]

    # -- internals -----------------------------------------------------------------------
    def _end_attempt(self, lease_id: str, now: float, outcome: str, error: str | None) -> None:
        self.db.execute(
            "UPDATE attempts SET ended=?, outcome=?, error=? WHERE lease_id=? AND ended IS NULL",
            (now, outcome, error, lease_id),
        )

    def _fail_leases(self, rows: list[Any], now: float, outcome: str, why: str) -> list[Requeued]:
        if not rows:
            return []
        out = []
        self._tx()
        try:
            for job_id, unit_id, lease_id in rows:
                out.append(self._failure(job_id, unit_id, lease_id, now, outcome, why))
            self._commit()
        except BaseException:
            self._rollback()
            raise
        return out

    def _failure(
        self, job_id: str, unit_id: str, lease_id: str, now: float, outcome: str, why: str
    ) -> Requeued:
        db = self.db
        self._end_attempt(lease_id, now, outcome, why if outcome == "error" else None)
        failures, limit = db.execute(
            "SELECT u.failures + 1, j.max_attempts FROM units u JOIN jobs j USING (job_id)"
            " WHERE u.job_id=? AND u.unit_id=?",
            (job_id, unit_id),
        ).fetchone()
        if failures >= limit:
            db.execute(
                "UPDATE units SET state='failed', failures=?, last_error=?, lease_id=NULL,"
                " worker_id=NULL, deadline=NULL WHERE job_id=? AND unit_id=?",
                (failures, why, job_id, unit_id),
            )
            reason = f"unit {unit_id} failed {failures} times (limit {limit}); last: {why}"
            self._stop_job(job_id, "failed", reason, now)
            return Requeued(job_id, unit_id, why, True)
        db.execute(
            "UPDATE units SET state='queued', failures=?, last_error=?, lease_id=NULL,"
            " worker_id=NULL, deadline=NULL WHERE job_id=? AND unit_id=?",
            (failures, why, job_id, unit_id),
        )
        return Requeued(job_id, unit_id, why, False)

    def _stop_job(self, job_id: str, state: str, reason: str, now: float) -> None:
        self.db.execute(
            "UPDATE jobs SET state=?, reason=?, finished=? WHERE job_id=?",
            (state, reason, now, job_id),
        )
        self.db.execute(
            "UPDATE attempts SET ended=?, outcome=? WHERE ended IS NULL AND job_id=?",
            (now, state, job_id),
        )
        self.db.execute(
            "UPDATE units SET state='canceled', lease_id=NULL, worker_id=NULL, deadline=NULL"
            " WHERE job_id=? AND state IN ('queued', 'leased')",
            (job_id,),
        )
