"""The coordinator daemon: the job queue, served over Zenoh from a durable ledger.

One thread owns the :class:`~bpicert.services.ledger.Ledger`; Zenoh callbacks only queue
queries and liveliness changes (:class:`~bpicert.services.rpc.Inbox`), operators' first.
Between requests the loop expires overdue leases. Worker presence comes from liveliness
tokens: when a worker's token disappears its leases are re-queued at once instead of
waiting for the deadline; the failure is counted against those units only if the worker
has not come back within a grace period (``max(10 s, lease)``), so a router restart —
which drops every token for a moment — costs no attempts, while a worker that crashed on
a unit does. On start the ledger is reloaded and every outstanding lease is voided
(without counting a failure — see the ledger's docstring).

Every request costs the same whatever the size of the job it touches (the ledger keeps
counters and stores jobs as unit ranges), so status and cancel answer at once even while
a million-unit job is being served.
"""

from __future__ import annotations

import dataclasses
import math
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from bpicert.services import messages as m
from bpicert.services.config import Settings
from bpicert.services.daemon import daemon_session, start_daemon, undeclare_quietly
from bpicert.services.ledger import JobRow, Ledger, LedgerError, RangePlan, Requeued
from bpicert.services.logs import Log
from bpicert.services.rpc import OPERATOR, Inbox
from bpicert.services.states import FINAL_JOB_STATES, JobState

if TYPE_CHECKING:
    import zenoh

__all__ = ["CoordinatorOptions", "Coordinator", "run_coordinator"]


@dataclass(frozen=True)
class CoordinatorOptions:
    state_dir: Path
    lease_seconds: float = 30.0
    max_attempts: int = 3
    max_work: float | None = None
    #: how long a vanished worker may take to come back before its units are charged
    lost_grace: float | None = None


M = TypeVar("M", bound=m.Message)

#: how often the loop expires overdue leases, flushes throttled progress events and charges
#: vanished workers: leases last tens of seconds, so 0.25 s late is nothing, and an idle
#: coordinator wakes 4 times a second instead of 20 (1.5 % of a core, measured)
HOUSEKEEPING_S = 0.25

#: published on ``work`` when units become available; idle workers back off to seconds
#: between lease requests and come back at once on it (the payload is not read)
WAKE = b'{"v": 2, "type": "work"}'

#: a job's spec rides in its first progress event and then at most this often, so a
#: dashboard that starts mid-job can draw the cell map within that time
SPEC_EVERY_S = 10.0
#: an error as listed in a progress event (the ledger and the log keep it whole)
EVENT_ERROR_CHARS = 2000


def _from_row(cls: type[M], row: JobRow, **extra: Any) -> M:
    """A job's status or progress message: their fields are named as the ledger's columns."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{n: getattr(row, n) for n in names if hasattr(row, n)}, **extra)


def _warm_imports() -> None:
    """What the first submit needs (the spec parser, the planner): imported while the
    coordinator connects, not while the first ``bpicert run`` waits for its job id."""
    import bpicert.services.limits
    import bpicert.shared.mc.spec
    import bpicert.shared.mc.work  # noqa: F401


class Coordinator:
    """Serves submit, lease, renew, release, done, status and cancel on one session."""

    def __init__(
        self, settings: Settings, options: CoordinatorOptions, session: zenoh.Session, log: Log
    ) -> None:
        self.keys = settings.keys
        self.options = options
        self.session = session
        self.log = log
        options.state_dir.mkdir(parents=True, exist_ok=True)
        self.ledger = Ledger(
            options.state_dir / "ledger.sqlite3",
            lease_seconds=options.lease_seconds,
            max_attempts=options.max_attempts,
        )
        self.inbox = Inbox(session, log)
        self.ident = secrets.token_hex(4)
        self._last_event: dict[str, float] = {}
        self._event_seq: dict[str, int] = {}
        self._pending_events: set[str] = set()
        # per open job: its last failed attempts (unit, error, final) and when its spec
        # was last published; both dropped with the job's final event
        self._failed: dict[str, deque[tuple[str, str, bool]]] = {}
        self._spec_sent: dict[str, float] = {}
        # worker id -> (when to count the failures, its re-queued units)
        self._suspects: dict[str, tuple[float, list[tuple[str, str]]]] = {}
        self.workers: set[str] = set()
        self.grace = (
            options.lost_grace
            if options.lost_grace is not None
            else max(10.0, options.lease_seconds)
        )

    # -- operators ----------------------------------------------------------------------
    def _submit(self, data: bytes, query: Any) -> bytes:
        from bpicert.services.limits import check_job
        from bpicert.shared.mc.spec import parse_spec

        msg = m.decode(data, m.Submit)
        spec = parse_spec(msg.spec, source=msg.source, max_work=self.options.max_work)
        ranges = check_job(spec)  # a refined job: its first units, one range each
        for r in ranges:  # the wire and the aggregator's files need this form
            m.unit_id("unit_id", r.unit_id(r.first + r.count - 1))
        job_id = m.make_job_id(spec.name, spec.sha256, secrets.token_hex(3))
        self.ledger.submit(
            job_id, name=spec.name, spec_text=msg.spec, sha256=spec.sha256, ranges=ranges
        )
        n_units = sum(r.count for r in ranges)
        n_samples = sum(r.samples for r in ranges)
        self.log.info(
            "job-submitted", job_id=job_id, name=spec.name, units=n_units, samples=n_samples
        )
        self._progress(job_id)
        self._wake_workers()
        return m.SubmitReply(
            job_id=job_id, name=spec.name, n_units=n_units, n_samples=n_samples
        ).to_bytes()

    def _status(self, data: bytes, query: Any) -> bytes:
        msg = m.decode(data, m.StatusRequest) if data else m.StatusRequest()
        rows = self.ledger.jobs(msg.job_id)
        return m.StatusReply(
            jobs=tuple(_from_row(m.JobStatus, r) for r in rows), workers=len(self.workers)
        ).to_bytes()

    def _cancel(self, data: bytes, query: Any) -> bytes:
        msg = m.decode(data, m.Cancel)
        before = self.ledger.jobs(msg.job_id)[0].state
        state = self.ledger.cancel(msg.job_id)
        changed = state != before
        self.log.info("job-canceled", job_id=msg.job_id, state=state, changed=changed)
        if changed:
            self._progress(msg.job_id)
        return m.CancelReply(job_id=msg.job_id, state=state, changed=changed).to_bytes()

    # -- workers -------------------------------------------------------------------------
    def _lease(self, data: bytes, query: Any) -> bytes:
        msg = m.decode(data, m.Lease)
        grants = self.ledger.lease(msg.worker_id, msg.max_units, share=len(self.workers))
        have = set(msg.have)
        specs = {g.job_id: "" for g in grants if g.job_id not in have}
        for job_id in specs:
            specs[job_id] = self.ledger.spec(job_id)
        if grants:
            # one line per request, not per unit: a million-unit job is a million units
            self.log.info(
                "units-leased",
                worker_id=msg.worker_id,
                units=[[g.job_id, g.unit_id, g.lease_id] for g in grants],
            )
        for job_id in {g.job_id for g in grants}:
            self._progress(job_id, force=False)
        return m.LeaseReply(
            leases=tuple(
                m.Grant(
                    lease_id=g.lease_id, job_id=g.job_id, unit_id=g.unit_id, n_samples=g.n_samples
                )
                for g in grants
            ),
            specs=specs,
            lease_seconds=self.options.lease_seconds,
        ).to_bytes()

    def _renew(self, data: bytes, query: Any) -> bytes:
        msg = m.decode(data, m.Renew)
        valid, revoked = self.ledger.renew(msg.worker_id, msg.lease_ids)
        if revoked:
            self.log.info("renew-revoked", worker_id=msg.worker_id, lease_ids=revoked)
        return m.RenewReply(valid=tuple(valid), revoked=tuple(revoked)).to_bytes()

    def _release(self, data: bytes, query: Any) -> bytes:
        msg = m.decode(data, m.Release)
        out = self.ledger.release(msg.worker_id, msg.lease_id, error=msg.error)
        if out is not None:
            self._requeued([out], worker_id=msg.worker_id)
        return m.Ack(duplicate=out is None).to_bytes()

    # -- the aggregator ------------------------------------------------------------------
    def _done(self, data: bytes, query: Any) -> bytes:
        msg = m.decode_any(data, (m.UnitsDone, m.JobDone, m.JobFailed))
        if isinstance(msg, m.JobFailed):
            state = self.ledger.fail_job(msg.job_id, msg.error)
            self.log.error("job-failed", job_id=msg.job_id, why=msg.error[:500])
            self._progress(msg.job_id)
            return m.DoneReply(job_id=msg.job_id, state=state).to_bytes()
        if isinstance(msg, m.JobDone):
            state = self.ledger.job_done(msg.job_id, msg.certificate)
            self.log.info("job-done", job_id=msg.job_id, certificate=msg.certificate)
            self._progress(msg.job_id)
            return m.DoneReply(job_id=msg.job_id, state=state).to_bytes()
        assert isinstance(msg, m.UnitsDone)
        add = [
            RangePlan(r.kind, r.id_prefix, r.id_width, r.count, r.samples, r.per_unit, r.first)
            for r in msg.add
        ]
        try:
            out = self.ledger.units_done(msg.job_id, msg.units, add=add, skip=msg.skip)
        except LedgerError as exc:
            if not (msg.add or msg.skip) or str(exc).startswith("job_id: unknown job"):
                raise
            # units the results asked to add or skip that the job cannot take: a bug in
            # the refinement, which would otherwise stall the job for ever
            why = f"refinement of {msg.job_id} rejected: {exc}"
            self.ledger.fail_job(msg.job_id, why)
            self.log.error("job-failed", job_id=msg.job_id, why=why[:500])
            self._progress(msg.job_id)
            return m.DoneReply(job_id=msg.job_id, state=JobState.FAILED).to_bytes()
        self.log.info(
            "units-done",
            job_id=msg.job_id,
            units=list(msg.units),
            ignored=len(out.ignored),
            unknown=list(out.unknown[:20]),
            added=out.added or None,
            skipped=out.skipped or None,
            state=out.state,
        )
        if len(out.ignored) < len(msg.units) or out.added or out.skipped:
            self._progress(msg.job_id, force=out.complete)
        if out.added:
            self._wake_workers()
        return m.DoneReply(
            job_id=msg.job_id,
            state=out.state,
            ignored=len(out.ignored),
            unknown=out.unknown,
            complete=out.complete,
            spec=self.ledger.spec(msg.job_id) if out.complete or msg.spec_wanted else None,
        ).to_bytes()

    # -- helpers -------------------------------------------------------------------------
    def _progress(self, job_id: str, *, force: bool = True) -> None:
        """Publish the job's progress event (from the job row's counters); unit-by-unit
        updates at most every 0.25 s per job, state changes at once."""
        import zenoh

        now = time.monotonic()
        if not force and now - self._last_event.get(job_id, 0.0) < 0.25:
            self._pending_events.add(job_id)
            return
        self._pending_events.discard(job_id)
        self._last_event[job_id] = now
        try:
            (row,) = self.ledger.jobs(job_id)
        except LedgerError:
            return
        seq = self._event_seq[job_id] = self._event_seq.get(job_id, 0) + 1
        event = _from_row(
            m.Progress,
            row,
            workers=len(self.workers),
            seq=seq,
            ts=time.time(),
            **self._event_details(row, now),
        )
        if row.state in FINAL_JOB_STATES:  # no more events for this job
            self._last_event.pop(job_id, None)
            self._event_seq.pop(job_id, None)
            self._failed.pop(job_id, None)
            self._spec_sent.pop(job_id, None)
        try:
            self.session.put(
                self.keys.events(job_id),
                event.to_bytes(),
                congestion_control=zenoh.CongestionControl.DROP,
            )
        except Exception as exc:  # progress is advisory; status is the truth
            self.log.warning("event-failed", job_id=job_id, error=repr(exc))

    def _event_details(self, row: JobRow, now: float) -> dict[str, Any]:
        """Schema 2's fields of a progress event, each bounded whatever the job's size:
        the busiest :data:`~bpicert.services.messages.MAX_HOLDERS` workers' holdings
        (read from the live leases), the last failed attempts (kept here as they
        happen) and, now and then, the spec."""
        job_id = row.job_id
        held = self.ledger.holdings(job_id, m.MAX_HELD_LISTED) if row.units_leased else {}
        busiest = sorted(held.items(), key=lambda kv: (-kv[1][0], kv[0]))[: m.MAX_HOLDERS]
        failed = []
        for unit_id, error, final in self._failed.get(job_id, ()):
            unit = self.ledger.unit(job_id, unit_id)
            failed.append(
                m.FailedAttempt(
                    unit_id=unit_id,
                    error=error[:EVENT_ERROR_CHARS],
                    attempts=int(unit["attempts"]),
                    failures=int(unit["failures"]),
                    final=final,
                )
            )
        spec = None
        if (
            row.state not in FINAL_JOB_STATES
            and now - self._spec_sent.get(job_id, -math.inf) >= SPEC_EVERY_S
        ):
            spec = self.ledger.spec(job_id)
            self._spec_sent[job_id] = now
        return {
            "holdings": tuple(
                m.Holding(worker_id=w, units=n, listed=tuple(units)) for w, (n, units) in busiest
            ),
            "holders_more": max(0, len(held) - m.MAX_HOLDERS),
            "failed_units": tuple(failed),
            "spec": spec,
        }

    def _wake_workers(self) -> None:
        import zenoh

        try:
            self.session.put(self.keys.work, WAKE, congestion_control=zenoh.CongestionControl.DROP)
        except Exception as exc:  # a lost wake-up costs an idle worker one poll period
            self.log.warning("wake-failed", error=repr(exc))

    def _requeued(self, items: list[Requeued], **fields: Any) -> None:
        if any(not it.job_failed for it in items):
            self._wake_workers()
        for it in items:
            if it.why != "released":  # a hand-back is no failure
                self._failed.setdefault(it.job_id, deque(maxlen=m.MAX_FAILED_LISTED)).append(
                    (it.unit_id, it.why, it.job_failed)
                )
            if it.job_failed:
                self.log.error(
                    "job-failed", job_id=it.job_id, unit_id=it.unit_id, why=it.why, **fields
                )
            else:
                self.log.warning(
                    "unit-requeued", job_id=it.job_id, unit_id=it.unit_id, why=it.why, **fields
                )
        for job_id in {it.job_id for it in items}:
            self._progress(job_id)

    def _liveliness(self, sample: Any) -> None:
        import zenoh

        key = str(sample.key_expr)
        worker = key.rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self.workers.discard(worker)
            # re-queue at once, but count the failure only if the worker stays gone: a
            # router restart drops every token for a moment, a crash drops one for good
            lost = self.ledger.worker_lost(worker, count=False)
            self.log.info("worker-gone", worker_id=worker, requeued=len(lost))
            self._requeued(lost, worker_id=worker)
            if lost:
                _, units = self._suspects.get(worker, (0.0, []))
                units = units + [(r.job_id, r.unit_id) for r in lost]
                self._suspects[worker] = (time.monotonic() + self.grace, units)
        else:
            self.workers.add(worker)
            if self._suspects.pop(worker, None) is not None:
                self.log.info("worker-back", worker_id=worker)
            else:
                self.log.info("worker-seen", worker_id=worker)

    def _charge_lost(self) -> None:
        now = time.monotonic()
        for worker, (due, units) in list(self._suspects.items()):
            if now < due:
                continue
            del self._suspects[worker]
            why = f"worker {worker} lost"
            charged = [self.ledger.charge(j, u, why) for j, u in units]
            self._requeued([c for c in charged if c is not None and c.job_failed])
            self.log.info("worker-charged", worker_id=worker, units=len(units))

    # -- loop ----------------------------------------------------------------------------
    def serve(self, stop: threading.Event) -> None:
        k = self.keys
        recovered = self.ledger.recover()
        inbox = self.inbox
        limit = m.MAX_SPEC_BYTES + (64 << 10)
        inbox.serve("submit", k.submit, self._submit, limit=limit, priority=OPERATOR)
        inbox.serve("status", k.status, self._status, priority=OPERATOR)
        inbox.serve("cancel", k.cancel, self._cancel, priority=OPERATOR)
        inbox.serve("lease", k.lease, self._lease)
        inbox.serve("renew", k.renew, self._renew)
        inbox.serve("release", k.release, self._release)
        inbox.serve("done", k.done, self._done)
        inbox.subscribe_liveliness("live", k.worker_token("*"))
        token = self.session.liveliness().declare_token(k.service_token("coordinator", self.ident))
        self.log.info(
            "ready",
            recovered_leases=recovered,
            state=str(self.options.state_dir),
            lease_seconds=self.options.lease_seconds,
            max_attempts=self.options.max_attempts,
        )
        self._wake_workers()  # units a restart left queued
        next_expiry = 0.0
        try:
            while not stop.is_set():
                # requests wake the loop at once; the timeout only paces the housekeeping
                item = inbox.next(timeout=min(HOUSEKEEPING_S, next_expiry - time.time()))
                if item is not None:
                    name, obj = item
                    if name == "live":
                        self._liveliness(obj)
                    else:
                        inbox.answer(name, obj)
                now = time.time()
                if now >= next_expiry:
                    self._requeued(self.ledger.expire(now=now))
                    next_expiry = now + HOUSEKEEPING_S
                    for job_id in list(self._pending_events):
                        self._progress(job_id, force=False)
                    if self._suspects:
                        self._charge_lost()
        finally:
            inbox.close()
            undeclare_quietly(token)
            self.ledger.close()


def run_coordinator(settings: Settings, options: CoordinatorOptions) -> int:
    """Entry point of ``bpicert coordinator``: serve until SIGTERM/SIGINT."""
    log, stop = start_daemon("coordinator")
    # the first submit parses a spec (numpy, pyarrow: 0.3 s): imported while connecting
    threading.Thread(target=_warm_imports, name="warm-imports", daemon=True).start()
    session = daemon_session(settings, log, stop)
    try:
        Coordinator(settings, options, session, log).serve(stop)
    finally:
        session.close()
        log.info("stopped")
    return 0
