"""The dashboard's only window on the cluster: Zenoh in, :class:`ClusterView` updates out.

Everything the dashboard reads from the wire is read here, so a new coordinator event
schema (docs/service.md) is followed by changing this module alone (docs/report.md §5):

- ``events/<job_id>`` — the coordinator's progress events (pub/sub, docs/service.md
  §3.3): counts, re-queues, holdings, failed attempts, now and then the spec. Schemas
  1 and 2 are read; the fields known here are validated as the coordinator's own
  decoder would and anything further (a newer schema) is ignored, so a coordinator that
  publishes more never breaks the dashboard.
- ``events/<job_id>/cells`` — the aggregator's per-cell samples and failures (§3.4),
  merged cell by cell into the view (each event carries some cells, cumulatively).
- ``coord/status`` — polled every ``poll`` seconds (events are advisory and dropped under
  congestion; status is the truth).
- liveliness ``workers/*`` and ``alive/*/*`` — workers and services present, with
  history, so the ones already up when the dashboard starts are seen too.

Threading: Zenoh calls the callbacks on its own threads; they only copy the payload
and hand it to the asyncio loop with ``call_soon_threadsafe`` (nothing blocks, nothing
is undeclared there). The session is opened, polled, and closed — subscribers
undeclared first — on one thread of this module's own, so the web server starts at
once and keeps serving (showing "connecting") while no router answers.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Callable
from typing import Any

from bpicert.services import messages as m
from bpicert.services.config import Settings
from bpicert.services.web.view import CellProgress, ClusterView, FailedUnit, JobUpdate

__all__ = ["Feed", "cells_update", "progress_update", "status_update"]

#: a progress event larger than this is dropped unread (per-cell lists included)
MAX_EVENT_BYTES = m.MAX_CONTROL_BYTES


def status_update(s: m.JobStatus) -> JobUpdate:
    """A job of a status reply, as the view's record."""
    return JobUpdate(
        job_id=s.job_id,
        name=s.name,
        state=s.state,
        reason=s.reason,
        units_total=s.units_total,
        units_done=s.units_done,
        samples_total=s.samples_total,
        samples_done=s.samples_done,
        leased=s.units_leased,
        units_queued=s.units_queued,
        units_failed=s.units_failed,
        created=s.created,
        certificate=s.certificate,
    )


def _load(data: bytes, kind: type[m.Message]) -> dict[str, Any]:
    """The JSON object of an event of ``kind``, its envelope checked."""
    if len(data) > MAX_EVENT_BYTES:
        raise m.MessageError("message", f"{len(data)} bytes exceeds {MAX_EVENT_BYTES}")
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise m.MessageError("message", f"not JSON ({str(exc)[:80]})") from None
    if not isinstance(obj, dict) or obj.get("type") != kind.TYPE:
        raise m.MessageError("type", f"not a {kind.TYPE} event")
    if obj.get("v") != m.VERSION:
        raise m.MessageError("v", f"version {obj.get('v')!r}, this dashboard reads {m.VERSION}")
    return obj


def _decode_known(obj: dict[str, Any], kind: type[m.Message], newest: int) -> Any:
    """Validate the fields this dashboard knows as the publisher's own decoder would; a
    newer schema keeps their names and meaning (docs/service.md §3.3), so its further
    fields are ignored and it is read as the newest schema known here."""
    known = set(kind.__dataclass_fields__) | {"v", "type"}
    pruned = {k: v for k, v in obj.items() if k in known}
    schema = pruned.get("schema")
    if isinstance(schema, int) and not isinstance(schema, bool) and schema > newest:
        pruned["schema"] = newest
    return m.decode(json.dumps(pruned).encode(), kind)


def progress_update(data: bytes) -> JobUpdate:
    """A coordinator's progress event (schema 1 or 2; newer read as 2) as the view's record.

    Raises
    ------
    MessageError
        When the event is not a progress event of this wire version or a known field is
        malformed.
    """
    ev: m.Progress = _decode_known(_load(data, m.Progress), m.Progress, m.PROGRESS_SCHEMA)
    return JobUpdate(
        job_id=ev.job_id,
        state=ev.state,
        units_total=ev.units_total,
        units_done=ev.units_done,
        samples_total=ev.samples_total,
        samples_done=ev.samples_done,
        reason=ev.reason,
        name=ev.name or None,
        leased=ev.units_leased,
        units_queued=ev.units_queued,
        units_failed=ev.units_failed,
        requeued=ev.requeued,
        holdings=None
        if ev.holdings is None
        else {h.worker_id: (h.units, h.listed) for h in ev.holdings},
        holders_more=ev.holders_more,
        failed_units=None
        if ev.failed_units is None
        else tuple(
            FailedUnit(f.unit_id, f.error, f.attempts, f.failures, f.final) for f in ev.failed_units
        ),
        spec=ev.spec,
    )


def cells_update(data: bytes) -> tuple[str, str, tuple[CellProgress, ...]]:
    """An aggregator's per-cell event: (job id, aggregator id, the cells it carries)."""
    ev: m.CellsProgress = _decode_known(
        _load(data, m.CellsProgress), m.CellsProgress, m.CELLS_SCHEMA
    )
    cells = tuple(
        CellProgress(c.cell, c.fidelity, c.controller, c.n, c.failures, c.cell_id) for c in ev.cells
    )
    return ev.job_id, ev.aggregator, cells


class Feed:
    """Subscribes and polls on its own thread; every result lands on ``loop`` in ``view``."""

    def __init__(
        self,
        settings: Settings,
        view: ClusterView,
        loop: asyncio.AbstractEventLoop,
        *,
        poll: float = 1.0,
    ) -> None:
        self.settings = settings
        self.keys = settings.keys
        self.view = view
        self.loop = loop
        self.poll = poll
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="dashboard-feed", daemon=True)
        self.errors = 0

    # -- on the loop's thread ------------------------------------------------------------------
    def _hand(self, fn: Callable[..., None], *args: Any) -> None:
        """From any thread: run ``fn(*args)`` on the loop (dropped once it is closed)."""
        try:
            self.loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:
            pass  # loop closed: the dashboard is shutting down

    def _event(self, key: str, data: bytes) -> None:
        kind = m.CellsProgress.TYPE if key.endswith("/cells") else m.Progress.TYPE
        try:
            if kind == m.CellsProgress.TYPE:
                self.view.apply_cells(*cells_update(data))
            else:
                self.view.apply(progress_update(data), from_status=False)
        except m.MessageError as exc:
            self.errors += 1
            self.view.status_failed(f"bad {kind} event ({exc})")

    def _token(self, key: str, present: bool) -> None:
        rest = key.removeprefix(self.keys.prefix + "/").split("/")
        if rest[0] == "workers" and len(rest) == 2:
            (self.view.worker_seen if present else self.view.worker_gone)(rest[1])
        elif rest[0] == "alive" and len(rest) == 3:
            self.view.service_seen(rest[1], present)

    def _status(self, jobs: tuple[m.JobStatus, ...], t: float) -> None:
        for s in jobs:
            self.view.apply(status_update(s), from_status=True)
        self.view.status_ok(t)

    def _connected(self, yes: bool) -> None:
        self.view.connected = yes

    # -- Zenoh callbacks (Zenoh's threads): copy and hand over, nothing else ------------------
    def _on_sample(self, sample: Any) -> None:
        payload = sample.payload
        if len(payload) > MAX_EVENT_BYTES:
            return
        self._hand(self._event, str(sample.key_expr), payload.to_bytes())

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        self._hand(self._token, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    # -- the feed's own thread -------------------------------------------------------------------
    def _run(self) -> None:
        from bpicert.services import client
        from bpicert.services.config import open_session
        from bpicert.shared.errors import TransportError

        try:
            session = open_session(self.settings, should_stop=self.stop.is_set)
        except TransportError as exc:
            self._hand(self.view.status_failed, f"cannot connect: {exc}")
            return
        decls: list[Any] = []
        try:
            decls.append(session.declare_subscriber(self.keys.events("**"), self._on_sample))
            live = session.liveliness()
            for key in (self.keys.worker_token("*"), self.keys.service_token("*", "*")):
                decls.append(live.declare_subscriber(key, self._on_liveliness, history=True))
            self._hand(self._connected, True)
            while not self.stop.is_set():
                t0 = time.monotonic()
                try:
                    jobs = client.status(session, self.keys, None, timeout=min(5.0, 2 + self.poll))
                    self._hand(self._status, jobs, time.time())
                except TransportError as exc:
                    self._hand(self.view.status_failed, str(exc)[:300])
                self.stop.wait(max(0.0, self.poll - (time.monotonic() - t0)))
        finally:
            self._hand(self._connected, False)
            for d in decls:
                try:
                    d.undeclare()
                except Exception:  # the session may already be gone; closing still frees it
                    pass
            session.close()

    def start(self) -> None:
        self.thread.start()

    def close(self, timeout: float = 10.0) -> None:
        """Stop polling, undeclare, close the session (from the caller's thread)."""
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(timeout)
