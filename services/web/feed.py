"""The dashboard's only window on the cluster: Zenoh in, :class:`ClusterView` updates out.

Everything the dashboard reads from the wire is read here, so a new coordinator event
schema (docs/service.md) is followed by changing this module alone (docs/report.md §5):

- ``events/**`` — the coordinator's progress events (pub/sub). Decoded leniently: the
  fields of today's :class:`~bpicert.services.messages.Progress` are validated as the
  coordinator's own decoder would, further fields are read when they are known (the
  ones docs/report.md §5 asks for) and ignored otherwise, so a coordinator that
  publishes more never breaks the dashboard.
- ``coord/status`` — polled every ``poll`` seconds (events are advisory and dropped under
  congestion; status is the truth, and the only source of the leased count today).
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

__all__ = ["Feed", "progress_update", "status_update"]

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
        leased=s.leased,
        created=s.created,
        certificate=s.certificate,
    )


def _int(obj: dict[str, Any], name: str) -> int | None:
    v = obj.get(name)
    return v if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 1 << 53 else None


def _holdings(v: Any) -> dict[str, tuple[str, ...]] | None:
    if not isinstance(v, dict) or len(v) > 10_000:
        return None
    out = {}
    for w, units in v.items():
        m.worker_id("workers key", w)
        if not isinstance(units, list) or len(units) > 1024:
            return None
        out[w] = tuple(m.unit_id("workers[]", u) for u in units)
    return out


def _failed(v: Any) -> tuple[FailedUnit, ...] | None:
    if not isinstance(v, list) or len(v) > 1024:
        return None
    out = []
    for f in v:
        if not isinstance(f, dict):
            return None
        err = f.get("error")
        out.append(
            FailedUnit(
                unit_id=m.unit_id("failed_units[].unit_id", f.get("unit_id")),
                error=str(err)[: m.MAX_ERROR_CHARS] if err is not None else "",
                attempts=_int(f, "attempts"),
                failures=_int(f, "failures"),
                final=f.get("final") if isinstance(f.get("final"), bool) else None,
            )
        )
    return tuple(out)


def _cells(v: Any) -> tuple[CellProgress, ...] | None:
    if not isinstance(v, list) or len(v) > 200_000:
        return None
    out = []
    for c in v:
        if not isinstance(c, dict):
            return None
        cell, n, k = _int(c, "cell"), _int(c, "n"), _int(c, "failures")
        fid, ctrl = c.get("fidelity"), c.get("controller")
        if cell is None or n is None or k is None or k > n:
            return None
        if not isinstance(fid, str) or not isinstance(ctrl, str):
            return None
        out.append(CellProgress(cell, fid[:16], ctrl[:16], n, k))
    return tuple(out)


def progress_update(data: bytes) -> JobUpdate:
    """A progress event as the view's record.

    Raises
    ------
    MessageError
        When the event is not a version-1 progress event or a known field is malformed.
    """
    if len(data) > MAX_EVENT_BYTES:
        raise m.MessageError("message", f"{len(data)} bytes exceeds {MAX_EVENT_BYTES}")
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise m.MessageError("message", f"not JSON ({str(exc)[:80]})") from None
    if not isinstance(obj, dict) or obj.get("type") != m.Progress.TYPE:
        raise m.MessageError("type", "not a progress event")
    if obj.get("v") != m.VERSION:
        raise m.MessageError("v", f"version {obj.get('v')!r}, this dashboard reads {m.VERSION}")
    known = {f for f in m.Progress.__dataclass_fields__}
    base = m.decode(
        json.dumps({k: v for k, v in obj.items() if k in known or k in ("v", "type")}).encode(),
        m.Progress,
    )
    spec = obj.get("spec")
    return JobUpdate(
        job_id=base.job_id,
        state=base.state,
        units_total=base.units_total,
        units_done=base.units_done,
        samples_total=base.samples_total,
        samples_done=base.samples_done,
        reason=base.reason,
        name=obj["name"][:256] if isinstance(obj.get("name"), str) else None,
        leased=_int(obj, "units_leased"),
        units_queued=_int(obj, "units_queued"),
        units_failed=_int(obj, "units_failed"),
        requeued=_int(obj, "requeued"),
        holdings=_holdings(obj["workers"]) if "workers" in obj else None,
        failed_units=_failed(obj["failed_units"]) if "failed_units" in obj else None,
        cells=_cells(obj["cells"]) if "cells" in obj else None,
        spec=spec if isinstance(spec, str) and len(spec) <= m.MAX_SPEC_BYTES else None,
    )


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

    def _event(self, data: bytes) -> None:
        try:
            self.view.apply(progress_update(data), from_status=False)
        except m.MessageError as exc:
            self.errors += 1
            self.view.status_failed(f"bad progress event ({exc})")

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
        self._hand(self._event, payload.to_bytes())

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
