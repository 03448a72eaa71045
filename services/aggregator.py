"""The aggregator daemon: persist unit results, acknowledge, and write certificates.

Results arrive in messages of one or more units (a worker batches what it computed
while its previous message was in flight). The serving thread takes every message
waiting, appends their results to their jobs' segment logs
(:mod:`~bpicert.services.segments`), fsyncs each touched log once and only then
acknowledges them all: an acknowledged result survives a crash, and a thousand results
cost one fsync. The first result per (job, unit) wins; later ones — a worker stopped
past its lease, a retry after a lost acknowledgement — are counted and dropped. A
notifier thread reports the persisted units to the coordinator in batches
(``units-done``, retried while it is away); when the coordinator answers that a job is
complete, the merge thread merges every unit with the pipeline, writes the certificate
atomically to ``ROOT/<job-id>/`` and reports ``job-done``. On restart every job's log is
checked and re-announced (idempotent on the coordinator's side), so no persisted
result is lost.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import secrets
import shutil
import threading
import time
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bpicert.services import messages as m
from bpicert.services.cell_tally import CellTally
from bpicert.services.config import Settings
from bpicert.services.daemon import daemon_session, start_daemon, undeclare_quietly
from bpicert.services.ledger_schema import RangePlan
from bpicert.services.logs import Log
from bpicert.services.rpc import Inbox, Rejected, Unavailable, payload_bytes, request_retry
from bpicert.services.segments import SegmentLog
from bpicert.services.states import FINAL_JOB_STATES
from bpicert.shared.errors import BpicertError

if TYPE_CHECKING:
    import zenoh

    from bpicert.services.growth import JobGrowth

__all__ = ["AggregatorOptions", "Aggregator", "run_aggregator"]

#: result messages persisted (and fsynced) together, and their bytes
BATCH_MESSAGES = 64
BATCH_BYTES = 128 << 20
#: how long a completion may wait for others before it goes to the coordinator
NOTICE_DELAY = 0.02


class _Notices:
    """What the notifier tells the coordinator, in order; consecutive completions of one
    job come out as one list."""

    def __init__(self) -> None:
        self.items: deque[tuple[str, list[str]] | m.Message | None] = deque()
        self.cond = threading.Condition()

    def put(self, item: tuple[str, list[str]] | m.Message | None) -> None:
        with self.cond:
            self.items.append(item)
            self.cond.notify()

    def get(self, limit: int, gather: float = 0.0) -> tuple[str, list[str]] | m.Message | None:
        """The next item; completions wait up to ``gather`` s for more to join them."""
        with self.cond:
            while not self.items:
                self.cond.wait()
            if isinstance(self.items[0], tuple):
                deadline = time.monotonic() + gather
                while len(self.items) < 64 and (left := deadline - time.monotonic()) > 0:
                    self.cond.wait(left)
            item = self.items.popleft()
            if not isinstance(item, tuple):
                return item
            job_id, units = item[0], list(item[1])
            while self.items and len(units) < limit:
                nxt = self.items[0]
                if not isinstance(nxt, tuple) or nxt[0] != job_id:
                    break
                self.items.popleft()
                units.extend(nxt[1])
            if len(units) > limit:
                self.items.appendleft((job_id, units[limit:]))
                units = units[:limit]
            return job_id, units


@dataclass(frozen=True)
class AggregatorOptions:
    out: Path


def _nice_this_thread() -> None:
    """Lower this thread's CPU priority (Linux: niceness is per thread): warming up for a
    merge minutes away must not slow the results arriving now."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):
        pass


def _warm_imports() -> None:
    """Import what a merge needs (the pipeline, scipy.special's Beta⁻¹, parquet, and
    pandas, which pyarrow's ``to_numpy`` imports) ahead of the first job's completion:
    otherwise paid between the last result and the certificate of every fresh daemon's
    first job (``bpicert run`` has only that one). The serving thread needs none of it.
    """
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    import bpicert.shared.mc.pipeline  # noqa: F401
    from bpicert.shared.mc.verdict import clopper_pearson

    clopper_pearson(1, 2, 0.05)


class Aggregator:
    """Result sink of one output root."""

    def __init__(
        self, settings: Settings, options: AggregatorOptions, session: zenoh.Session, log: Log
    ) -> None:
        self.keys = settings.keys
        self.root = options.out.resolve()
        self.partial = self.root / ".partial"
        self.partial.mkdir(parents=True, exist_ok=True)
        self.session = session
        self.log = log
        self.inbox = Inbox(session, log)
        self.notices = _Notices()
        self.merges: queue.Queue[tuple[str, str] | None] = queue.Queue()
        self.lock = threading.Lock()
        # guarded by the lock: the serving thread appends, the others close and merge
        self.logs: dict[str, SegmentLog] = {}
        self.seen: dict[str, set[str]] = {}  # units persisted per job: the first one wins
        self.closed_jobs: set[str] = set()  # done/failed/canceled: further results dropped
        self.merging: set[str] = set()
        # refinement (notifier thread; "growth" is read under the lock by the serving
        # thread): each job's JobGrowth, None for a fixed plan; the pass/fail of
        # persisted sim units not fed yet (only while the job may be refined)
        self.growth: dict[str, JobGrowth | None] = {}
        self.rows: dict[str, dict[str, Any]] = {}
        self.reannounced: set[str] = set()
        self.stop = threading.Event()
        self.stats = {"messages": 0, "persisted": 0, "duplicates": 0, "rejected": 0}
        self.ident = secrets.token_hex(4)
        self.cells = CellTally(self.ident)

    # -- results (serving thread) -------------------------------------------------------
    def _accept(self, query: Any) -> tuple[m.ResultAck, dict[str, list[str]], set[str]]:
        """Validate one result message and append its new results to their logs (not yet
        durable). Returns the acknowledgement, the new units per job and the jobs touched.
        A bad message raises :class:`MessageError` and changes nothing."""
        self.stats["messages"] += 1
        try:
            header = m.decode(
                payload_bytes(query.attachment, m.MAX_HEADER_BYTES),
                m.ResultHeader,
                max_bytes=m.MAX_HEADER_BYTES,
            )
        except m.MessageError as exc:
            self.stats["rejected"] += 1
            raise m.MessageError(f"header.{exc.field}", exc.what) from exc
        data = payload_bytes(query.payload, m.MAX_RESULT_BYTES)
        if sum(p.size for p in header.parts) != len(data):
            self.stats["rejected"] += 1
            raise m.MessageError("header.parts", f"sizes do not add up to {len(data)} bytes")
        if sum(len(p.units) for p in header.parts) > m.MAX_UNITS_PER_MESSAGE:
            self.stats["rejected"] += 1
            raise m.MessageError("header.parts", f"more than {m.MAX_UNITS_PER_MESSAGE} units")
        decoded = []
        at = 0
        for i, part in enumerate(header.parts):
            chunk = memoryview(data)[at : at + part.size]
            at += part.size
            try:
                table = m.decode_table(chunk)
            except m.MessageError as exc:
                self.stats["rejected"] += 1
                raise m.MessageError(f"parts[{i}].{exc.field}", exc.what) from exc
            rows = sum(u.rows for u in part.units)
            if rows != table.num_rows:
                self.stats["rejected"] += 1
                raise m.MessageError(
                    f"parts[{i}].units", f"{rows} rows listed, the table has {table.num_rows}"
                )
            decoded.append((part, chunk, table))
        new: dict[str, list[str]] = {}
        touched: set[str] = set()
        duplicates = 0
        for part, chunk, table in decoded:
            job_id = part.job_id
            with self.lock:
                closed = job_id in self.closed_jobs or (self.root / job_id).exists()
                seen = (
                    self.seen.get(job_id, set()) if closed else self.seen.setdefault(job_id, set())
                )
                fresh = [u for u in part.units if not closed and u.unit_id not in seen]
                for u in part.units:
                    if closed or u.unit_id in seen:
                        duplicates += 1
                        self.log.info(
                            "result-duplicate",
                            job_id=job_id,
                            unit_id=u.unit_id,
                            lease_id=u.lease_id,
                            worker_id=header.worker_id,
                        )
                if not fresh:
                    continue
                units = [(u.unit_id, u.rows) for u in part.units]
                log = self.logs.get(job_id)
                if log is None:
                    log = self.logs[job_id] = SegmentLog(self.partial / job_id)
                log.append(units, chunk)
                seen.update(u.unit_id for u in fresh)
                if self.growth.get(job_id, self) is not None:  # unknown yet, or refined
                    self._keep_rows(job_id, part.units, table, {u.unit_id for u in fresh})
            self._count_cells(job_id, units, table, {u.unit_id for u in fresh})
            touched.add(job_id)
            new.setdefault(job_id, []).extend(u.unit_id for u in fresh)
        persisted = sum(len(v) for v in new.values())
        self.stats["persisted"] += persisted
        self.stats["duplicates"] += duplicates
        return m.ResultAck(persisted=persisted, duplicates=duplicates), new, touched

    # -- per-cell progress (serving thread) ---------------------------------------------
    def _count_cells(
        self, job_id: str, units: list[tuple[str, int]], table: Any, fresh: set[str]
    ) -> None:
        """Tally the fresh results' samples and failures per cell (docs/service.md §3.4)."""
        if "passed" in table.column_names:
            from bpicert.shared.mc.arrow import bools  # to_numpy would import pandas

            self.cells.add(job_id, units, bools(table.column("passed")), fresh)

    def _recount_cells(self, job_id: str) -> None:
        """After a restart: the persisted results' counts, first result per unit (once)."""
        seen: set[str] = set()
        for units, payload in SegmentLog(self.partial / job_id).records():
            fresh = {u for u, _ in units if u not in seen}
            seen |= fresh
            if fresh:
                self._count_cells(job_id, units, m.decode_table(payload), fresh)

    def _publish_cells(self) -> None:
        """Publish the per-cell events that are due (advisory: congestion control DROP)."""
        import zenoh

        for event in self.cells.due(time.monotonic(), time.time()):
            try:
                self.session.put(
                    self.keys.cell_events(event.job_id),
                    event.to_bytes(),
                    congestion_control=zenoh.CongestionControl.DROP,
                )
            except Exception as exc:  # progress is advisory; the certificate is the truth
                self.log.warning("event-failed", job_id=event.job_id, error=repr(exc)[:300])

    def _serve_batch(self, first: tuple[str, Any]) -> None:
        """Persist every result message waiting (with ``first``), one fsync per job log,
        then acknowledge them and queue their completions."""
        batch = [first]
        size = len(first[1].payload or b"")
        while len(batch) < BATCH_MESSAGES and size < BATCH_BYTES:
            item = self.inbox.next_nowait()
            if item is None:
                break
            batch.append(item)
            size += len(item[1].payload or b"")
        accepted: list[tuple[Any, m.ResultAck, dict[str, list[str]]]] = []
        touched: set[str] = set()
        for _name, query in batch:
            try:
                ack, new, jobs = self._accept(query)
            except OSError as exc:
                # the disk refused an append: what this process holds in memory and what
                # is on disk may now differ, so stop; the restart cuts any torn record
                # and re-announces what is intact, the workers re-send the rest
                self.log.error("log-write-failed", error=repr(exc)[:500])
                raise SystemExit(f"aggregator: cannot persist results: {exc}") from None
            except (m.MessageError, BpicertError) as exc:
                self.log.warning("rejected", kind="result", error=str(exc)[:500])
                self.inbox.reply_error(query, exc)
                continue
            except Exception as exc:  # a bug must cost one reply, not the daemon
                self.log.error("handler-crash", kind="result", error=repr(exc)[:500])
                self.inbox.reply_error(query, f"internal error: {exc!r}"[:500])
                continue
            accepted.append((query, ack, new))
            touched |= jobs
        t0 = time.perf_counter()
        with self.lock:
            for job_id in touched:
                log = self.logs.get(job_id)
                if log is not None:
                    log.sync()
        synced = time.perf_counter() - t0
        n = 0
        for query, ack, new in accepted:
            self.inbox.reply(query, ack.to_bytes())
            for job_id, units in new.items():
                if units:
                    self.notices.put((job_id, units))
                    n += len(units)
        if accepted:
            self.log.info(
                "results-persisted",
                messages=len(accepted),
                units=n,
                jobs=sorted(touched),
                fsync_ms=round(synced * 1e3, 2),
            )

    def _keep_rows(self, job_id: str, units: Any, table: Any, fresh: set[str]) -> None:
        """Keep the pass/fail of the fresh sim units of one part (the lock is held)."""
        if "passed" not in table.column_names:
            return
        from bpicert.shared.mc.arrow import bools  # to_numpy would import pandas

        passed = bools(table.column("passed"))
        rows = self.rows.setdefault(job_id, {})
        at = 0
        for u in units:
            if u.unit_id in fresh:
                rows.setdefault(u.unit_id, passed[at : at + u.rows])
            at += u.rows

    # -- coordinator notices (notifier thread) ------------------------------------------
    def _next_notice(self) -> list[m.Message] | None:
        """The next messages for the coordinator: waiting completions of one job merged
        into one ``units-done`` (up to the message limit), with what they refine. When
        the refinement asks for more units than one message holds, the first messages
        carry only units to add, the last the completions (docs/service.md §4.4)."""
        item = self.notices.get(m.MAX_HELD, gather=NOTICE_DELAY)
        if not isinstance(item, tuple):
            return None if item is None else [item]
        job_id, units = item
        try:
            add, skip = self._refine(job_id, units)
        except Unavailable:
            raise
        except Exception as exc:  # a bug in the refinement must fail its job, not stall it
            text = f"refinement failed: {type(exc).__name__}: {exc}"
            self.log.error("refine-failed", job_id=job_id, error=text[:500])
            return [m.JobFailed(job_id=job_id, error=text[: m.MAX_ERROR_CHARS])]
        a, k = m.MAX_UNITS_PER_MESSAGE, m.MAX_HELD
        adds = [tuple(add[i : i + a]) for i in range(0, len(add), a)] or [()]
        skips = [tuple(skip[i : i + k]) for i in range(0, len(skip), k)] or [()]
        return [
            *(m.UnitsDone(job_id=job_id, add=x) for x in adds[:-1]),
            *(m.UnitsDone(job_id=job_id, skip=x) for x in skips[:-1]),
            m.UnitsDone(job_id=job_id, units=tuple(units), add=adds[-1], skip=skips[-1]),
        ]

    def _refine(self, job_id: str, units: list[str]) -> tuple[list[m.UnitRange], list[str]]:
        """Units to add to the job, and planned units to skip, now that ``units`` are
        persisted (adaptive refinement, docs/service.md §4.4): a pure function of the
        persisted results, computed by the job's :class:`JobGrowth`. A fixed plan asks
        for neither. Whatever is returned reaches the coordinator with the completions,
        which it applies in one transaction, so the job cannot be seen complete in
        between; a restart feeds the log again and asks again (adding known units and
        skipping finished ones are no-ops)."""
        growth = self._growth_of(job_id)
        with self.lock:
            if growth is None:
                self.rows.pop(job_id, None)
                return [], []
            kept = self.rows.get(job_id, {})
            rows = [kept.pop(u, None) for u in units]
        for unit_id, passed in zip(units, rows, strict=True):
            if passed is None and growth.needs_rows(unit_id):
                raise ValueError(f"unit {unit_id}: its pass/fail was not kept")
            growth.feed(unit_id, passed)
        add, skip = growth.drain()
        if add or skip:
            self.log.info(
                "units-refined",
                job_id=job_id,
                added=len(add),
                skipped=len(skip),
                lmi=sum(u.kind == "lmi" for u in add),
                cells=growth.cells,
                done=growth.done,
            )
        ranges = [RangePlan.of_unit(u.kind, u.unit_id, u.n_samples) for u in add]
        return [m.UnitRange(**dataclasses.asdict(r)) for r in ranges], skip

    def _growth_of(self, job_id: str) -> JobGrowth | None:
        """The job's refinement, made on its first results: the spec is asked of the
        coordinator (once per job and process); None for a fixed plan or a job the
        coordinator does not know."""
        if job_id in self.growth:
            return self.growth[job_id]
        from bpicert.services.growth import JobGrowth
        from bpicert.shared.mc.spec import parse_spec

        try:
            reply = request_retry(
                self.session,
                self.keys.done,
                m.UnitsDone(job_id=job_id, spec_wanted=True),
                m.DoneReply,
                timeout=5.0,
                give_up_after=None,
                should_stop=self.stop.is_set,
            )
        except Rejected as exc:
            self.log.error("spec-refused", job_id=job_id, error=str(exc)[:300])
            return None  # the completions will be refused too, and the job closed
        growth = None
        if reply.spec is not None:
            spec = parse_spec(reply.spec, source=f"job {job_id}")
            if spec.refine.levels:
                growth = JobGrowth(spec)
        with self.lock:
            self.growth[job_id] = growth
            again = growth is not None and job_id in self.reannounced
        if again:
            self._rows_from_log(job_id)
        return growth

    def _rows_from_log(self, job_id: str) -> None:
        """After a restart: the pass/fail of every unit in the job's log (the re-announced
        units, fed next), read once."""
        for units, payload in SegmentLog(self.partial / job_id).records():
            table = m.decode_table(payload)
            listed = [_Row(u, n) for u, n in units]
            with self.lock:
                self._keep_rows(job_id, listed, table, {u for u, _ in units})

    def _notify_loop(self, stop: threading.Event) -> None:
        try:
            while (batch := self._next_notice()) is not None:
                for msg in batch:
                    if not self._notify(msg, stop):
                        break
        except Unavailable:
            return  # stopping; the restart re-announces from disk

    def _notify(self, msg: m.Message, stop: threading.Event) -> bool:
        """Send one message to the coordinator (retried while it is away) and act on the
        reply; False when the rest of its batch is moot (refused, or the job stopped)."""
        job_id = msg.job_id  # type: ignore[attr-defined]
        try:
            reply = request_retry(
                self.session,
                self.keys.done,
                msg,
                m.DoneReply,
                timeout=5.0,
                give_up_after=None,
                should_stop=stop.is_set,
            )
        except Rejected as exc:
            self.log.error("done-rejected", job_id=job_id, error=str(exc)[:300])
            if str(exc).startswith("job_id: unknown job"):
                # the coordinator does not know this job: it can never count, so its
                # results must not sit in .partial forever
                self._close_job(job_id, "unknown")
            return False
        if reply.unknown:
            self.log.error("units-unknown", job_id=job_id, units=list(reply.unknown[:20]))
        if isinstance(msg, m.JobDone | m.JobFailed) or reply.state in FINAL_JOB_STATES:
            self._close_job(job_id, reply.state)
            return False
        if reply.complete and reply.spec is not None:
            with self.lock:
                start = job_id not in self.merging
                self.merging.add(job_id)
            if start:
                self.merges.put((job_id, reply.spec))
        return True

    def _close_job(self, job_id: str, state: str) -> None:
        with self.lock:
            self.closed_jobs.add(job_id)
            log = self.logs.pop(job_id, None)
            if log is not None:
                log.close()
            self.seen.pop(job_id, None)
            self.growth[job_id] = None  # results still arriving are not kept
            self.rows.pop(job_id, None)
        self.cells.drop(job_id)
        shutil.rmtree(self.partial / job_id, ignore_errors=True)
        self.log.info("job-closed", job_id=job_id, state=state)

    # -- merging (merge thread) ---------------------------------------------------------
    def _merge_loop(self, ready: threading.Event) -> None:
        ready.wait()  # not beside the start-up, which needs the GIL and the cores
        try:
            _nice_this_thread()
            _warm_imports()
        except Exception as exc:  # the first merge will then fail with the reason
            self.log.warning("warm-imports-failed", error=repr(exc)[:300])
        while True:
            item = self.merges.get()
            if item is None:
                return
            job_id, spec_text = item
            try:
                path = self._merge(job_id, spec_text)
            except Exception as exc:
                # merging is deterministic: the same inputs fail again, so the job fails
                # with the reason instead of waiting in "merging" forever
                text = f"certificate merge failed: {type(exc).__name__}: {exc}"
                self.log.error("merge-failed", job_id=job_id, error=text)
                self.notices.put(m.JobFailed(job_id=job_id, error=text[: m.MAX_ERROR_CHARS]))
                continue
            self.notices.put(m.JobDone(job_id=job_id, certificate=str(path)))

    def _records(self, job_id: str) -> list[tuple[list[tuple[str, int]], Any]]:
        """The job's results as (units, table) in arrival order, read from its log.

        Nothing is kept in memory while a job runs (a million units would be gigabytes
        of Arrow objects); the log is mapped, so its tables are views of the page cache.
        """
        with self.lock:
            log = self.logs.get(job_id)
            if log is not None:
                log.sync()
        return [
            (units, m.decode_table(payload))
            for units, payload in SegmentLog(self.partial / job_id).records()
        ]

    def _merge(self, job_id: str, spec_text: str) -> Path:
        from bpicert.shared.mc.certificate import write_certificate
        from bpicert.shared.mc.merge import merge_units
        from bpicert.shared.mc.spec import parse_spec

        final = self.root / job_id
        if final.exists():
            return final
        t0 = time.perf_counter()
        spec = parse_spec(spec_text, source=f"job {job_id}")
        results = _UnitTables(self._records(job_id))
        t1 = time.perf_counter()
        # streamed: the samples go from the mapped log to Parquet one cell at a time
        cert = merge_units(spec, results, stream=True)
        t2 = time.perf_counter()
        path = Path(write_certificate(cert, final, job_id=job_id))
        t3 = time.perf_counter()
        self.log.info(
            "certificate-written",
            job_id=job_id,
            path=str(path),
            units=len(results),
            samples=cert.samples.num_rows,
            read_s=round(t1 - t0, 3),
            merge_s=round(t2 - t1, 3),
            write_s=round(t3 - t2, 3),
        )
        return path

    # -- loop ----------------------------------------------------------------------------
    def _reannounce(self) -> int:
        n = 0
        for job_dir in sorted(p for p in self.partial.iterdir() if p.is_dir()):
            job_id = job_dir.name
            if not m.JOB_ID_RE.match(job_id):
                continue
            if (self.root / job_id).exists():
                self.notices.put(m.JobDone(job_id=job_id, certificate=str(self.root / job_id)))
                n += 1
                continue
            log = SegmentLog(job_dir)
            try:
                records = log.open()
            except OSError as exc:
                self.log.error("log-damaged", job_id=job_id, error=str(exc)[:300])
                continue
            seen: set[str] = set()
            for units in records:
                fresh = [u for u, _ in units if u not in seen]
                seen.update(fresh)
                if fresh:
                    self.notices.put((job_id, fresh))
                    n += len(fresh)
            with self.lock:
                self.logs[job_id] = log
                self.seen[job_id] = seen
                self.reannounced.add(job_id)
            self._recount_cells(job_id)
        return n

    def serve(self, stop: threading.Event) -> None:
        self.stop = stop
        notifier = threading.Thread(target=self._notify_loop, args=(stop,), name="notify")
        ready = threading.Event()
        merger = threading.Thread(target=self._merge_loop, args=(ready,), name="merge")
        announced = self._reannounce()
        notifier.start()
        merger.start()
        self.inbox.serve("result", self.keys.result, lambda d, q: b"", limit=m.MAX_RESULT_BYTES)
        token = self.session.liveliness().declare_token(
            self.keys.service_token("aggregator", self.ident)
        )
        self.log.info("ready", out=str(self.root), reannounced=announced)
        ready.set()
        try:
            while not stop.is_set():
                item = self.inbox.next(timeout=0.1)
                if item is not None:
                    self._serve_batch(item)
                self._publish_cells()
        finally:
            self.inbox.close()
            undeclare_quietly(token)
            self.notices.put(None)
            self.merges.put(None)
            notifier.join(timeout=10)
            merger.join(timeout=60)
            with self.lock:
                for log in self.logs.values():
                    try:
                        log.close()
                    except OSError as exc:  # the restart will find what is intact
                        self.log.error("log-close-failed", error=repr(exc)[:300])
            self.log.info("stopped", **self.stats)


@dataclass(frozen=True)
class _Row:
    """A unit of a log record, as :meth:`Aggregator._keep_rows` reads one."""

    unit_id: str
    rows: int


class _UnitTables(Mapping[str, Any]):
    """unit id → its rows, over the records of a job's log (arrival order, a unit
    possibly in several records: the first one wins, results are deterministic).

    Holds one small index entry per unit; a table is a slice of its record's table
    (a view of the mapped log) made when asked for, so the merge may read the results
    twice (aggregates, then the streamed samples) without copying them.
    """

    def __init__(self, records: list[tuple[list[tuple[str, int]], Any]]) -> None:
        self._tables = [table for _, table in records]
        self._at: dict[str, tuple[int, int, int]] = {}
        for i, (units, _) in enumerate(records):
            offset = 0
            for unit_id, rows in units:
                self._at.setdefault(unit_id, (i, offset, rows))
                offset += rows

    def __getitem__(self, unit_id: str) -> Any:
        i, offset, rows = self._at[unit_id]
        return self._tables[i].slice(offset, rows)

    def __iter__(self) -> Iterator[str]:
        return iter(self._at)

    def __contains__(self, unit_id: object) -> bool:
        return unit_id in self._at  # without slicing a table (Mapping's default does)

    def __len__(self) -> int:
        return len(self._at)

    def concat(self, unit_ids: list[str]) -> Any:
        """The units' rows in this order as one table: units that follow each other in
        one record are one slice (the merge's way through a million one-row units)."""
        import pyarrow as pa

        pieces: list[list[int]] = []
        for unit_id in unit_ids:
            i, offset, rows = self._at[unit_id]
            last = pieces[-1] if pieces else None
            if last is not None and last[0] == i and last[1] + last[2] == offset:
                last[2] += rows
            else:
                pieces.append([i, offset, rows])
        return pa.concat_tables([self._tables[i].slice(o, n) for i, o, n in pieces])


def run_aggregator(settings: Settings, options: AggregatorOptions) -> int:
    """Entry point of ``bpicert aggregator``: serve until SIGTERM/SIGINT."""
    log, stop = start_daemon("aggregator")
    with daemon_session(settings, log, stop) as session:
        Aggregator(settings, options, session, log).serve(stop)
    return 0
