"""The aggregator daemon: persist unit results, acknowledge, and write certificates.

A result is persisted under ``ROOT/.partial/<job-id>/<unit-id>.arrow`` (temp file, fsync,
rename, fsync of the directory) *before* it is acknowledged, so an acknowledged result
survives a crash. The first result per (job, unit) wins; later ones — a worker that was
stopped past its lease, a retry after a lost ack — are counted and dropped. After
persisting, a notifier thread reports ``unit-done`` to the coordinator (retrying while
it is away); when the coordinator answers that the job is complete, the merge thread
merges every unit with the pipeline, writes the certificate atomically to
``ROOT/<job-id>/`` and reports ``job-done``. On restart everything under ``.partial`` is
re-announced (idempotent on the coordinator's side), so no persisted result is lost.
"""

from __future__ import annotations

import os
import queue
import secrets
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote, unquote

from bpicert.services import messages as m
from bpicert.services.config import Settings
from bpicert.services.daemon import daemon_session, start_daemon, undeclare_quietly
from bpicert.services.logs import Log
from bpicert.services.rpc import Inbox, Rejected, Unavailable, payload_bytes, request_retry
from bpicert.shared.mc.certificate import fsync_path

if TYPE_CHECKING:
    import zenoh

__all__ = ["AggregatorOptions", "Aggregator", "run_aggregator"]


#: decoded results held in memory for their job's merge, over all jobs
MAX_HELD_BYTES = 1 << 30


class _Held:
    """Decoded results kept for their job's merge, within a byte budget (not locked:
    the aggregator calls it under its own lock)."""

    def __init__(self, budget: int) -> None:
        self.budget = budget
        self.bytes = 0
        self.jobs: dict[str, dict[str, tuple[Any, int]]] = {}

    def put(self, job_id: str, unit_id: str, table: Any, size: int) -> None:
        if self.bytes + size <= self.budget:
            self.jobs.setdefault(job_id, {})[unit_id] = (table, size)
            self.bytes += size

    def drop(self, job_id: str, unit_id: str) -> None:
        _, size = self.jobs.get(job_id, {}).pop(unit_id, (None, 0))
        self.bytes -= size

    def take(self, job_id: str) -> dict[str, Any]:
        held = self.jobs.pop(job_id, {})
        self.bytes -= sum(size for _, size in held.values())
        return {unit_id: table for unit_id, (table, _) in held.items()}


@dataclass(frozen=True)
class AggregatorOptions:
    out: Path


def _unit_file(job_dir: Path, unit_id: str) -> Path:
    """One flat file per unit: the path-like unit id, percent-encoded (reversible)."""
    return job_dir / f"{quote(unit_id, safe='')}.arrow"


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{secrets.token_hex(4)}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent)


def _warm_imports() -> None:
    """Import what a merge needs (scipy.stats, the LMI cell code, parquet) ahead of the
    first job's completion: 0.8 s measured, otherwise paid between the last result and
    the certificate of every fresh daemon's first job (``bpicert run`` has only that one).
    """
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
        self.notices: queue.Queue[m.Message | None] = queue.Queue()
        self.merges: queue.Queue[tuple[str, str] | None] = queue.Queue()
        self.closed_jobs: set[str] = set()  # done/failed/canceled: further results dropped
        self.merging: set[str] = set()
        # decoded results kept for the merge (zero-copy views of the received bytes), so
        # completing a job does not read back and decode what was just written; bounded,
        # and after a restart the merge reads the files instead
        self.held = _Held(MAX_HELD_BYTES)
        self.lock = threading.Lock()
        self.stats = {"received": 0, "persisted": 0, "duplicates": 0, "rejected": 0}
        self.ident = secrets.token_hex(4)

    # -- results (serving thread) -------------------------------------------------------
    def _result(self, data: bytes, query: Any) -> bytes:
        self.stats["received"] += 1
        try:
            header = m.decode(
                payload_bytes(query.attachment, m.MAX_HEADER_BYTES),
                m.ResultHeader,
                max_bytes=m.MAX_HEADER_BYTES,
            )
        except m.MessageError as exc:
            self.stats["rejected"] += 1
            raise m.MessageError(f"header.{exc.field}", exc.what) from exc
        log = self.log.bind(
            job_id=header.job_id,
            unit_id=header.unit_id,
            lease_id=header.lease_id,
            worker_id=header.worker_id,
        )
        job_dir = self.partial / header.job_id
        path = _unit_file(job_dir, header.unit_id)
        with self.lock:
            closed = header.job_id in self.closed_jobs
        if closed or path.exists() or (self.root / header.job_id).exists():
            self.stats["duplicates"] += 1
            log.info("result-duplicate", duplicates=self.stats["duplicates"])
            return m.Ack(duplicate=True).to_bytes()
        try:
            table = m.decode_table(data)
        except m.MessageError:
            self.stats["rejected"] += 1
            raise
        job_dir.mkdir(exist_ok=True)
        _write_atomic(path, data)
        self.stats["persisted"] += 1
        with self.lock:
            if header.job_id not in self.closed_jobs:
                self.held.put(header.job_id, header.unit_id, table, len(data))
        log.info("result-persisted", rows=table.num_rows, bytes=len(data))
        self.notices.put(
            m.UnitDone(
                job_id=header.job_id,
                unit_id=header.unit_id,
                rows=table.num_rows,
                lease_id=header.lease_id,
                worker_id=header.worker_id,
            )
        )
        return m.Ack(duplicate=False).to_bytes()

    # -- coordinator notices (notifier thread) ------------------------------------------
    def _notify_loop(self, stop: threading.Event) -> None:
        while True:
            msg = self.notices.get()
            if msg is None:
                return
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
            except Unavailable:
                return  # stopping; the restart re-announces from disk
            except Rejected as exc:
                self.log.error("done-rejected", job_id=job_id, error=str(exc)[:300])
                unknown = str(exc).startswith(("job_id: unknown job", "unit_id: job"))
                if isinstance(msg, m.UnitDone) and unknown:
                    # the coordinator does not know this job/unit: it can never count,
                    # so it must not sit in .partial forever
                    _unit_file(self.partial / job_id, msg.unit_id).unlink(missing_ok=True)
                    with self.lock:
                        self.held.drop(job_id, msg.unit_id)
                continue
            if isinstance(msg, m.JobDone | m.JobFailed) or reply.state in (
                "done",
                "failed",
                "canceled",
            ):
                self._close_job(job_id, reply.state)
            elif reply.complete and reply.spec is not None:
                with self.lock:
                    start = job_id not in self.merging
                    self.merging.add(job_id)
                if start:
                    self.merges.put((job_id, reply.spec))

    def _release_held(self, job_id: str) -> dict[str, Any]:
        with self.lock:
            return self.held.take(job_id)

    def _close_job(self, job_id: str, state: str) -> None:
        with self.lock:
            self.closed_jobs.add(job_id)
        self._release_held(job_id)
        shutil.rmtree(self.partial / job_id, ignore_errors=True)
        self.log.info("job-closed", job_id=job_id, state=state)

    # -- merging (merge thread) ---------------------------------------------------------
    def _merge_loop(self) -> None:
        try:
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

    def _merge(self, job_id: str, spec_text: str) -> Path:
        import pyarrow as pa

        from bpicert.shared.mc.pipeline import (
            merge_units,
            parse_spec,
            plan_units,
            write_certificate,
        )

        final = self.root / job_id
        if final.exists():
            return final
        t0 = time.perf_counter()
        spec = parse_spec(spec_text, source=f"job {job_id}")
        wanted = [u.unit_id for u in plan_units(spec)]
        held = self._release_held(job_id)
        results: dict[str, pa.Table] = {}
        for unit_id in wanted:
            if unit_id in held:
                results[unit_id] = held[unit_id]
            else:
                data = _unit_file(self.partial / job_id, unit_id).read_bytes()
                results[unit_id] = m.decode_table(data)
        t1 = time.perf_counter()
        cert = merge_units(spec, results)
        t2 = time.perf_counter()
        path = Path(write_certificate(cert, final, job_id=job_id))
        t3 = time.perf_counter()
        self.log.info(
            "certificate-written",
            job_id=job_id,
            path=str(path),
            units=len(results),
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
            for stale in job_dir.glob(".*.tmp-*"):
                stale.unlink(missing_ok=True)
            if (self.root / job_id).exists():
                self.notices.put(m.JobDone(job_id=job_id, certificate=str(self.root / job_id)))
                n += 1
                continue
            for f in sorted(job_dir.glob("*.arrow")):
                self.notices.put(m.UnitDone(job_id=job_id, unit_id=unquote(f.stem)))
                n += 1
        return n

    def serve(self, stop: threading.Event) -> None:
        notifier = threading.Thread(target=self._notify_loop, args=(stop,), name="notify")
        merger = threading.Thread(target=self._merge_loop, name="merge")
        notifier.start()
        merger.start()
        self.inbox.serve("result", self.keys.result, self._result, limit=m.MAX_RESULT_BYTES)
        token = self.session.liveliness().declare_token(
            self.keys.service_token("aggregator", self.ident)
        )
        announced = self._reannounce()
        self.log.info("ready", out=str(self.root), reannounced=announced)
        try:
            while not stop.is_set():
                item = self.inbox.next(timeout=0.1)
                if item is not None:
                    self.inbox.answer(*item)
        finally:
            self.inbox.close()
            undeclare_quietly(token)
            self.notices.put(None)
            self.merges.put(None)
            notifier.join(timeout=10)
            merger.join(timeout=60)
            self.log.info("stopped", **self.stats)


def run_aggregator(settings: Settings, options: AggregatorOptions) -> int:
    """Entry point of ``bpicert aggregator``: serve until SIGTERM/SIGINT."""
    log, stop = start_daemon("aggregator")
    with daemon_session(settings, log, stop) as session:
        Aggregator(settings, options, session, log).serve(stop)
    return 0
