"""The worker daemon: lease units, compute them with bpicert.shared, deliver the results.

Each worker process opens its own session and declares a liveliness token
``workers/<worker_id>`` — the coordinator re-queues its units the moment the token goes.
A worker never waits on the network between units. The main thread only computes;
around it:

- the **leaser** keeps a queue of leased units ahead of the computation: at least the
  next unit, and about ``batch_seconds`` of work when units are short (several per
  request, up to ``max_units``), so the lease round trip overlaps the computation
  (units longer than ``ahead_max_s`` are leased one at a time: beside them the round
  trip is nothing, and one held ahead would idle at a job's end);
- the **sender** delivers results while the next unit is computed: everything computed
  while its previous message was in flight goes in the next one (one Arrow IPC stream
  per job, the JSON header as attachment), and a unit's lease is let go only when the
  aggregator has acknowledged its result — which it does after persisting it;
- the **renewer** keeps every held lease alive: the one being computed, the ones
  leased ahead and the ones whose result is in flight.

With ``--concurrency N`` the parent starts N such processes with the ``spawn`` start
method (fork is unsafe with Zenoh's threads) and forwards SIGTERM to them.

SIGTERM drains: the unit being computed is finished and delivered, units leased ahead
are handed back (``release`` without error, no failure counted), results in flight are
delivered, then exit 0. The coordinator being absent is normal (restart, not started
yet): leasing backs off exponentially up to 2 s. With nothing to lease a worker waits
0.2 s, doubling up to 2 s, unless the coordinator's wake-up on ``work`` (published on
submit and on every re-queue) ends the wait at once.

``--compute MODULE:FUNC`` is the extension point for custom unit kinds: a function
``(spec: JobSpec, unit_id: str) -> pyarrow.Table``; the default is the pipeline's
``compute_unit``.
"""

from __future__ import annotations

import importlib
import multiprocessing
import os
import re
import secrets
import signal
import socket
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from bpicert.services import messages as m
from bpicert.services.config import PDEATHSIG_ENV, Settings, die_with_parent
from bpicert.services.daemon import (
    daemon_session,
    single_threaded_numerics,
    start_daemon,
    undeclare_quietly,
)
from bpicert.services.logs import Log
from bpicert.services.pool import Computed, PoolClient, PoolLost, UnitError
from bpicert.services.rpc import Rejected, Unavailable, request
from bpicert.shared.errors import SpecError

if TYPE_CHECKING:
    import zenoh

__all__ = ["WorkerOptions", "Worker", "run_workers", "load_compute", "DEFAULT_COMPUTE"]

#: the unit computation alone (the pipeline module would also import the merge and the
#: certificate writer, which a worker never uses)
DEFAULT_COMPUTE = "bpicert.shared.mc.work:compute_unit"


@dataclass(frozen=True)
class WorkerOptions:
    concurrency: int = 1
    compute: str = DEFAULT_COMPUTE
    #: most units leased ahead (tiny units); at least one is always held ahead
    max_units: int = 256
    #: with nothing to lease, wait this long, doubling up to idle_max; the coordinator's
    #: wake-up on ``work`` (submit, re-queue) ends the wait at once
    idle_poll: float = 0.2
    idle_max: float = 2.0
    result_timeout: float = 60.0
    #: how much work to hold leased ahead when units are short: enough that the lease
    #: round trip is hidden, little enough that a job's last units are not hoarded by one
    #: worker while others idle
    batch_seconds: float = 0.2
    #: units longer than this are not leased ahead: a lease round trip (milliseconds) is
    #: nothing beside them, and a long unit held ahead would sit idle at a job's end while
    #: another worker has nothing to do
    ahead_max_s: float = 2.0
    #: results waiting for delivery before the computation waits for the sender
    max_outbox: int = 2048
    #: how long a computed result may wait for others to travel with it
    send_delay: float = 0.02
    #: this worker's end of a socket pair to a warm compute pool (services/pool.py): the
    #: embedded cluster's workers compute there; None computes in this process
    pool_fd: int | None = None


#: results that go out at once without waiting for send_delay
SEND_BATCH = 256
#: the Arrow bytes of one result message, at most (half the aggregator's limit: what a
#: backlog of large units after an outage is cut into, with room for the IPC framing)
SEND_BYTES = m.MAX_RESULT_BYTES // 2
#: units of a job asked of the pool's servant at once: about this much work (tiny units
#: would otherwise pay a round trip to the servant each), at most POOL_BATCH_MAX units
POOL_BATCH_S = 0.01
POOL_BATCH_MAX = 64


def load_compute(target: str) -> Callable[[Any, str], Any]:
    """Resolve ``MODULE:FUNC``; a bad target is a SpecError naming ``--compute``."""
    module, sep, attr = target.partition(":")
    if not sep or not module or not attr:
        raise SpecError("--compute", target, "MODULE:FUNC, e.g. " + DEFAULT_COMPUTE)
    try:
        fn = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise SpecError("--compute", target, f"an importable function ({exc})") from exc
    if not callable(fn):
        raise SpecError("--compute", target, "a callable")
    return fn  # type: ignore[no-any-return]


def _worker_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:32].strip("-.") or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(2)}"


@dataclass
class _Result:
    """Computed units on their way to the aggregator: a unit's table computed in this
    process, or the units of one part from the pool's servant, as its Arrow IPC stream."""

    grants: tuple[m.Grant, ...]
    rows: tuple[int, ...]
    table: Any = None
    data: bytes | None = None

    @property
    def size(self) -> int:
        return len(self.data) if self.data is not None else int(self.table.nbytes)


def _grants(results: list[_Result]) -> list[m.Grant]:
    return [g for r in results for g in r.grants]


class Worker:
    """One worker process's threads over one session."""

    def __init__(
        self,
        settings: Settings,
        options: WorkerOptions,
        session: zenoh.Session,
        stop: threading.Event,
        log: Log,
        load: Callable[[], Callable[[Any, str], Any]] | None = None,
    ) -> None:
        self.keys = settings.keys
        self.options = options
        self.session = session
        self.stop = stop
        self.worker_id = _worker_id()
        self.log = log.bind(worker_id=self.worker_id)
        # the compute function, or how to get it (an import still running: see _Importer)
        self._load: Callable[[], Any] = load or (lambda: load_compute(options.compute))
        self.compute: Callable[[Any, str], Any] | PoolClient | None = None
        # one lock; a condition per waiter, so that each event wakes only the thread it
        # concerns (waking every thread per unit cost tiny units a GIL hand-off each)
        self.cond = threading.Lock()
        self.lease_cv = threading.Condition(self.cond)  # the leaser: room ahead
        self.unit_cv = threading.Condition(self.cond)  # the computation: units, outbox room
        self.send_cv = threading.Condition(self.cond)  # the sender: results
        # all guarded by cond: leases held (ahead, computing, in flight), the units leased
        # ahead in order, revoked leases, results waiting for the sender
        self.held: dict[str, m.Grant] = {}
        self.ahead: deque[m.Grant] = deque()
        self.revoked: set[str] = set()
        self.outbox: deque[_Result] = deque()
        self.sending = False
        self.lease_seconds = 30.0
        self.spec_texts: OrderedDict[str, str] = OrderedDict()  # the last 64 jobs' specs
        self.specs: OrderedDict[str, Any] = OrderedDict()
        # seconds per unit, smoothed, of the job being computed (per job: one job's units
        # may last 1 ms and the next one's 100 ms; 0 before a job's first unit)
        self.per_unit_of: OrderedDict[str, float] = OrderedDict()
        #: the process's first unit also pays for whatever no warm-up loaded (a --compute
        #: target's imports and compiled kernels): not a measure of the job's units
        self.cold = True
        self.current_job = ""
        self.done = 0
        self.idle_polls = 0
        self.wakes = 0
        self.wake = threading.Event()
        self.leasing_done = threading.Event()
        self.sender_done = threading.Event()
        self.finished = threading.Event()
        self.computing_done = False
        self.busy = False  # the main thread is computing a unit

    # -- leases ahead (leaser thread) -----------------------------------------------------
    def _want(self) -> int:
        """Units to ask for now: enough ahead for ``batch_seconds`` (at least one), asked
        for once half of it is used, so that tiny units come in a few large leases."""
        per_unit = self.per_unit_of.get(self.current_job, 0.0)
        if per_unit <= 0:
            target = 1
        elif per_unit >= self.options.ahead_max_s:
            target = 0 if self.busy else 1
        else:
            ahead = self.options.batch_seconds / per_unit
            target = int(min(max(ahead, 1), self.options.max_units))
        have = len(self.ahead)
        return target - have if have <= target // 2 else 0

    def _lease_loop(self) -> None:
        backoff = 0.05
        idle = self.options.idle_poll
        absent_logged = False
        try:
            while not self.stop.is_set():
                with self.cond:
                    while not self.stop.is_set() and self._want() <= 0:
                        self.lease_cv.wait(0.5)
                    want = self._want()
                if self.stop.is_set():
                    return
                self.wake.clear()  # before asking: a wake-up after the answer is not lost
                lease = m.Lease(
                    worker_id=self.worker_id,
                    max_units=min(max(want, 1), m.MAX_UNITS_PER_MESSAGE),
                    have=tuple(self.spec_texts)[-64:],
                )
                try:
                    reply = request(self.session, self.keys.lease, lease, m.LeaseReply, timeout=2.0)
                except (Unavailable, Rejected) as exc:
                    if not absent_logged:
                        self.log.warning("coordinator-unreachable", error=str(exc)[:200])
                        absent_logged = True
                    self.stop.wait(backoff * (0.5 + secrets.randbelow(1000) / 1000))
                    backoff = min(backoff * 2, 2.0)
                    continue
                backoff, absent_logged = 0.05, False
                if not reply.leases:
                    self.idle_polls += 1
                    self._idle(idle)
                    idle = min(idle * 2, self.options.idle_max)
                    continue
                idle = self.options.idle_poll
                with self.cond:
                    self.lease_seconds = reply.lease_seconds
                    self.spec_texts.update(reply.specs)
                    for g in reply.leases:
                        self.spec_texts.move_to_end(g.job_id)
                    while len(self.spec_texts) > 64:
                        self.spec_texts.popitem(last=False)
                    for g in reply.leases:
                        self.held[g.lease_id] = g
                        self.ahead.append(g)
                    self.unit_cv.notify()
        finally:
            self.leasing_done.set()
            self._wake_all()

    def _woken(self, _sample: Any) -> None:  # a Zenoh callback: set a flag, nothing more
        self.wakes += 1
        self.wake.set()

    def _idle(self, seconds: float) -> None:
        """Wait up to ``seconds`` for a wake-up (or a stop) before leasing again."""
        deadline = time.monotonic() + seconds
        while not self.stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0 or self.wake.wait(min(left, 0.1)):
                return

    def _renew_loop(self) -> None:
        # runs until everything else has finished, so a draining worker keeps its leases;
        # ticks often so a lease granted just now (its length known only from the grant)
        # is renewed at a quarter of its duration, never a stale longer period
        last = 0.0
        while not self.finished.wait(0.05):
            with self.cond:
                ids = tuple(self.held)[: m.MAX_HELD]
                period = self.lease_seconds / 4
            now = time.monotonic()
            if not ids or now - last < period:
                continue
            last = now
            try:
                reply = request(
                    self.session,
                    self.keys.renew,
                    m.Renew(worker_id=self.worker_id, lease_ids=ids),
                    m.RenewReply,
                    timeout=2.0,
                )
            except (Unavailable, Rejected) as exc:
                self.log.warning("renew-failed", error=str(exc)[:200])
                continue
            with self.cond:
                # a lease whose result was acknowledged meanwhile is not ours any more:
                # its unit is done, which is why it was "revoked"
                revoked = [lid for lid in reply.revoked if lid in self.held]
                self.revoked.update(revoked)
            if revoked:
                self.log.warning("lease-revoked", lease_ids=revoked)

    def _release(self, g: m.Grant, error: str | None) -> bool:
        """Tell the coordinator the lease is given up (``error``: the unit failed); False
        if it did not answer (the lease's deadline returns the unit then)."""
        with self.cond:
            self.held.pop(g.lease_id, None)
            self.revoked.discard(g.lease_id)
        msg = m.Release(
            worker_id=self.worker_id,
            lease_id=g.lease_id,
            job_id=g.job_id,
            unit_id=g.unit_id,
            error=error,
        )
        for _ in range(5):
            try:
                request(self.session, self.keys.release, msg, m.Ack, timeout=2.0)
                return True
            except Unavailable:
                time.sleep(0.2)
            except Rejected as exc:
                self.log.warning(
                    "release-rejected", job_id=g.job_id, unit_id=g.unit_id, error=str(exc)
                )
                return True
        # the lease deadline will return the unit anyway
        self.log.warning("release-undelivered", job_id=g.job_id, unit_id=g.unit_id)
        return False

    # -- results (sender thread) ---------------------------------------------------------
    def _wake_all(self) -> None:
        with self.cond:
            for cv in (self.lease_cv, self.unit_cv, self.send_cv):
                cv.notify_all()

    def _take_batch(self) -> list[_Result] | None:
        with self.cond:
            while not self.outbox:
                if self.leasing_done.is_set() and self.computing_done:
                    return None
                self.send_cv.wait(0.5)
            # gather for a moment more (Nagle): tiny units then travel by the hundred,
            # which is what keeps the aggregator's and coordinator's cost per unit low
            deadline = time.monotonic() + self.options.send_delay
            while len(self.outbox) < SEND_BATCH and not self.stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.send_cv.wait(left)
            batch: list[_Result] = []
            units = size = 0
            while self.outbox:
                r = self.outbox[0]
                if batch and (
                    units + len(r.grants) > m.MAX_UNITS_PER_MESSAGE or size + r.size > SEND_BYTES
                ):
                    break
                batch.append(self.outbox.popleft())
                units, size = units + len(r.grants), size + r.size
            self.sending = True
            self.unit_cv.notify()  # room in the outbox
            return batch

    def _send_loop(self) -> None:
        try:
            while True:
                batch = self._take_batch()
                if batch is None:
                    return
                try:
                    self._deliver(batch)
                finally:
                    with self.cond:
                        self.sending = False
                        for g in _grants(batch):  # whatever happened, not ours now
                            self.held.pop(g.lease_id, None)
                            self.revoked.discard(g.lease_id)
        finally:
            self.sender_done.set()

    def _encode(self, batch: list[_Result]) -> tuple[bytes, bytes, list[_Result]]:
        """Payload and header: consecutive tables of one job with one schema share an
        Arrow IPC stream, a part from the pool goes as it came. Results that cannot be
        encoded are released with the error."""
        parts: list[tuple[str, list[_Result]]] = []
        for r in batch:
            job_id = r.grants[0].job_id
            last = parts[-1] if parts else None
            if (
                r.table is not None
                and last is not None
                and last[0] == job_id
                and last[1][0].table is not None
                and last[1][0].table.schema.equals(r.table.schema)
            ):
                last[1].append(r)
            else:
                parts.append((job_id, [r]))
        payloads, headers, sent = [], [], []
        for job_id, results in parts:
            data = results[0].data
            if data is None:
                try:
                    data = m.encode_tables([r.table for r in results])
                except Exception as exc:  # the units' own failure: reported, never fatal
                    for g in _grants(results):
                        self._release(g, f"result not encodable: {type(exc).__name__}: {exc}")
                    continue
            payloads.append(data)
            units = [(g, n) for r in results for g, n in zip(r.grants, r.rows, strict=True)]
            headers.append(
                m.ResultPart(
                    job_id=job_id,
                    size=len(data),
                    units=tuple(
                        m.ResultUnit(unit_id=g.unit_id, lease_id=g.lease_id, rows=n)
                        for g, n in units
                    ),
                )
            )
            sent.extend(results)
        header = m.ResultHeader(worker_id=self.worker_id, parts=tuple(headers))
        return b"".join(payloads), header.to_bytes(), sent

    def _deliver(self, batch: list[_Result]) -> None:
        payload, header, sent = self._encode(batch)
        if not sent:
            return
        delay = 0.05
        t_send = time.monotonic()
        while True:
            try:
                ack = request(
                    self.session,
                    self.keys.result,
                    None,
                    m.ResultAck,
                    payload=payload,
                    attachment=header,
                    timeout=self.options.result_timeout,
                )
                self.done += len(_grants(sent))
                self.log.info(
                    "results-acked",
                    units=[[g.unit_id, g.lease_id] for g in _grants(sent)],
                    duplicates=ack.duplicates,
                    bytes=len(payload),
                )
                return
            except Rejected as exc:
                self.log.error("result-rejected", error=str(exc)[:500])
                for g in _grants(sent):
                    self._release(g, f"aggregator rejected the result: {exc}")
                return
            except Unavailable:
                with self.cond:
                    live = [g for g in _grants(sent) if g.lease_id not in self.revoked]
                waited = time.monotonic() - t_send
                if not live or (self.stop.is_set() and waited > 5.0) or waited > 600.0:
                    # someone else has (or will get) these units; results are deterministic
                    n = len(_grants(sent))
                    self.log.warning("result-abandoned", units=n, waited_s=round(waited, 1))
                    for g in live:
                        self._release(g, None)
                    return
                self.log.warning("aggregator-unreachable", retry_s=round(delay, 2))
                time.sleep(delay)
                delay = min(delay * 2, 2.0)

    # -- computing (main thread) ---------------------------------------------------------
    def _spec(self, job_id: str) -> Any:
        from bpicert.shared.mc.spec import parse_spec

        spec = self.specs.get(job_id)
        if spec is None:
            text = self.spec_texts.get(job_id)
            if text is None:
                raise SpecError("job_id", job_id, "a job whose spec came with the lease")
            spec = parse_spec(text, source=f"job {job_id}")
            self.specs[job_id] = spec
            while len(self.specs) > 32:
                self.specs.popitem(last=False)
        return spec

    def _next_unit(self) -> m.Grant | None:
        """The next unit leased ahead that is still ours; None once draining or done."""
        with self.cond:
            while True:
                if self.stop.is_set():
                    return None
                while self.ahead:
                    g = self.ahead.popleft()
                    if g.lease_id in self.revoked:  # reassigned before we started it
                        self.held.pop(g.lease_id, None)
                        self.revoked.discard(g.lease_id)
                        continue
                    self.busy = True
                    self.current_job = g.job_id
                    if self._want() > 0:
                        self.lease_cv.notify()  # time to top up
                    return g
                if self.leasing_done.is_set():
                    return None
                if self.busy:
                    self.busy = False
                    self.lease_cv.notify()  # long units: lease now, not ahead
                self.unit_cv.wait(0.5)

    def _compute_next(self, g: m.Grant) -> None:
        """Compute ``g`` — in this process, or in the pool's servant with the units of its
        job leased right behind it when they are tiny (one request for about
        ``POOL_BATCH_S`` of them)."""
        if self.compute is None:
            try:
                self.compute = self._load()
            except BaseException:
                self._release(g, None)  # not the unit's fault: hand it back and stop
                self.stop.set()
                raise
        if isinstance(self.compute, PoolClient):
            self._compute_in_pool([g, *self._more_of(g)])
        else:
            self._compute_here(g)

    def _compute_here(self, g: m.Grant) -> None:
        assert self.compute is not None and not isinstance(self.compute, PoolClient)
        t0 = time.monotonic()
        try:
            table = self.compute(self._spec(g.job_id), g.unit_id)
        except Exception as exc:  # the unit's own failure: reported, counted, never fatal
            self._failed(g, f"{type(exc).__name__}: {exc}")
            return
        self._computed(g, table, time.monotonic() - t0)

    def _more_of(self, g: m.Grant) -> list[m.Grant]:
        """Units of g's job leased ahead right behind it, to go with it to the pool."""
        per_unit = self.per_unit_of.get(g.job_id, 0.0)
        if per_unit <= 0 or per_unit * 2 > POOL_BATCH_S:
            return []
        room = min(POOL_BATCH_MAX, int(POOL_BATCH_S / per_unit)) - 1
        more: list[m.Grant] = []
        with self.cond:
            while self.ahead and len(more) < room and self.ahead[0].job_id == g.job_id:
                x = self.ahead.popleft()
                if x.lease_id in self.revoked:  # reassigned before we started it
                    self.held.pop(x.lease_id, None)
                    self.revoked.discard(x.lease_id)
                    continue
                more.append(x)
            if more and self._want() > 0:
                self.lease_cv.notify()
        return more

    def _compute_in_pool(self, grants: list[m.Grant]) -> None:
        assert isinstance(self.compute, PoolClient)
        job_id = grants[0].job_id
        text = self.spec_texts.get(job_id)
        if text is None:
            err = SpecError("job_id", job_id, "a job whose spec came with the lease")
            for g in grants:
                self._failed(g, f"{type(err).__name__}: {err}")
            return
        lost: PoolLost | None = None
        try:
            answer = self.compute.compute_many(job_id, text, [g.unit_id for g in grants])
            outs, parts = answer.outs, answer.parts
        except PoolLost as exc:
            outs, parts, lost = exc.partial, [], exc
        members: list[list[tuple[m.Grant, Computed]]] = [[] for _ in parts]
        for g, out in zip(grants, outs, strict=False):  # outs: those answered
            if isinstance(out, UnitError):
                self._failed(g, str(out))
            elif lost is None:
                self._note(g, out.rows, out.seconds)
                members[out.part].append((g, out))
            else:  # computed, but its table never came: not the unit's fault
                self._give_back(g)
        for data, units in zip(parts, members, strict=True):
            held, rows = zip(*((g, c.rows) for g, c in units), strict=True)
            self._queue(_Result(held, rows, data=data))
        if lost is not None:
            rest = grants[len(outs) :]
            self._pool_lost(rest[0] if rest else None, lost)  # the one it was computing
            for g in rest[1:]:  # not started: handed back, no failure counted
                self._give_back(g)

    def _failed(self, g: m.Grant, text: str) -> None:
        self.log.error("unit-failed", job_id=g.job_id, unit_id=g.unit_id, error=text[:500])
        self._release(g, text)

    def _computed(self, g: m.Grant, table: Any, seconds: float) -> None:
        self._note(g, table.num_rows, seconds)
        self._queue(_Result((g,), (table.num_rows,), table=table))

    def _note(self, g: m.Grant, rows: int, seconds: float) -> None:
        """A unit computed: its time in the job's estimate, and the log's line."""
        with self.cond:
            if self.cold:  # seeded with it, the estimate stopped leasing ahead for units
                self.cold = False
            else:
                last = self.per_unit_of.pop(g.job_id, 0.0)
                self.per_unit_of[g.job_id] = seconds if last <= 0 else 0.8 * last + 0.2 * seconds
                while len(self.per_unit_of) > 64:
                    self.per_unit_of.popitem(last=False)
        self.log.info(
            "unit-computed",
            job_id=g.job_id,
            unit_id=g.unit_id,
            lease_id=g.lease_id,
            rows=rows,
            seconds=round(seconds, 4),
        )

    def _queue(self, r: _Result) -> None:
        with self.cond:
            while len(self.outbox) >= self.options.max_outbox:
                self.unit_cv.wait(0.5)  # the sender is behind: wait instead of piling up
            self.outbox.append(r)
            # the sender sleeps until its first result, then gathers for send_delay
            if len(self.outbox) == 1 or len(self.outbox) >= SEND_BATCH:
                self.send_cv.notify()

    def _pool_lost(self, g: m.Grant | None, exc: PoolLost) -> None:
        """The servant died under unit ``g`` (the unit may have killed it; ``None``: it
        had answered every unit, and died sending their tables) or the pool was stopped:
        a failed attempt, unless this worker is stopping too; later units are computed
        here, in this process. A pool that never answered (it refused to fork, say) is
        not the unit's fault: the unit is handed back."""
        assert isinstance(self.compute, PoolClient)
        answered = self.compute.answered
        self.compute.close()
        self.compute = None
        self._load = lambda: _load_here(self.options.compute, self.log)
        if g is None or self.stop.is_set() or not answered:  # stopping, or never served
            self.log.warning("pool-gone", unit_id=g and g.unit_id, error=str(exc)[:300])
            if g is not None:
                self._release(g, None)
            return
        self._failed(g, f"the compute pool's process ended during the unit ({exc})")

    def _give_back(self, g: m.Grant) -> bool:
        """A unit leased and not computed here: back to the queue, no failure counted
        (False: the coordinator did not answer)."""
        self.log.info("handing-back", job_id=g.job_id, unit_id=g.unit_id, lease_id=g.lease_id)
        return self._release(g, None)

    def _hand_back(self) -> None:
        """Draining: every unit leased ahead goes back to the queue, no failure counted.
        Once the coordinator does not answer, the rest are left to their lease deadline:
        a second each would keep a worker holding 256 tiny units for minutes."""
        with self.cond:
            back = list(self.ahead)
            self.ahead.clear()
        for i, g in enumerate(back):
            if not self._give_back(g):
                rest = back[i + 1 :]
                with self.cond:
                    for x in rest:
                        self.held.pop(x.lease_id, None)
                if rest:
                    self.log.warning("hand-back-abandoned", units=len(rest))
                return

    def run(self) -> None:
        token = self.session.liveliness().declare_token(self.keys.worker_token(self.worker_id))
        wake_sub = self.session.declare_subscriber(self.keys.work, self._woken)
        threads = [
            threading.Thread(target=self._renew_loop, name="renew", daemon=True),
            threading.Thread(target=self._lease_loop, name="lease", daemon=True),
            threading.Thread(target=self._send_loop, name="send", daemon=True),
        ]
        for t in threads:
            t.start()
        self.log.info("ready", compute=self.options.compute)
        try:
            while True:
                g = self._next_unit()
                if g is None:
                    break
                self._compute_next(g)
        finally:
            threads[1].join(timeout=5)  # no more leases once stopping
            self._hand_back()
            with self.cond:
                self.computing_done = True
            self._wake_all()
            self.sender_done.wait(timeout=self.options.result_timeout + 10)
            self.finished.set()
            threads[0].join(timeout=5)
            undeclare_quietly(wake_sub)
            undeclare_quietly(token)
            self.log.info("stopped", units=self.done, idle_polls=self.idle_polls, wakes=self.wakes)


#: one sample per controller of the default LFM (saturated), 20 minutes: computed once at
#: start-up so that the compiled kernels are loaded before the first unit arrives
_WARM_UP = """
name = "warm-up"
seed = 1
fidelity = ["lfm"]
controller = ["bpi", "pi"]
[scenario]
horizon = "20 min"
[envelope]
rop = { uniform = ["50 ft/h", "300 ft/h"] }
[certify]
samples_per_cell = 1
chunk = 1
[lmi]
notions = []
"""


def _warm_up_spec() -> Any:
    from bpicert.shared.mc.spec import parse_spec

    return parse_spec(_WARM_UP, source="worker warm-up")


def warm_up(fn: Callable[[Any, str], Any], log: Log) -> None:
    """Load the simulators' compiled kernels now, not in the first unit."""
    try:
        spec = _warm_up_spec()
        for unit in ("sim/c000/lfm/bpi/k00", "sim/c000/lfm/pi/k00"):
            fn(spec, unit)
    except Exception as exc:  # a warm-up only: the first unit will fail if it must
        log.warning("warm-up-failed", error=f"{type(exc).__name__}: {exc}"[:300])


def _load_here(target: str, log: Log) -> Callable[[Any, str], Any]:
    """The compute target in this process, warmed up (a worker whose pool is gone)."""
    fn = load_compute(target)
    if target == DEFAULT_COMPUTE:
        warm_up(fn, log)
    return fn


class _Importer(threading.Thread):
    """Imports the compute target while the session opens: a fresh worker's numerical
    stack takes longer to import than reaching the router and the first lease. With a
    pool there is nothing to import: the servant's parts go on as they came."""

    def __init__(self, target: str, log: Log, pool_fd: int | None = None) -> None:
        super().__init__(name="import", daemon=True)
        self.target = target
        self.log = log
        self.pool_fd = pool_fd
        self.fn: Callable[[Any, str], Any] | PoolClient | None = None
        self.error: BaseException | None = None
        self.start()

    def run(self) -> None:
        try:
            if self.pool_fd is not None:
                self.fn = PoolClient(self.pool_fd)
                return
            self.fn = _load_here(self.target, self.log)
        except BaseException as exc:
            self.error = exc

    def result(self) -> Callable[[Any, str], Any] | PoolClient:
        """The compute function, once imported (raises the import's error)."""
        self.join()
        if self.error is not None:
            raise self.error
        assert self.fn is not None
        return self.fn

    def failed(self) -> bool:
        return not self.is_alive() and self.error is not None


def _one_process(settings_json: dict[str, Any], options_json: dict[str, Any]) -> int:
    single_threaded_numerics()  # before numpy is first imported (by the compute target)
    log, stop = start_daemon("worker")
    settings = Settings.from_json(settings_json)
    options = WorkerOptions(**options_json)
    importer = _Importer(options.compute, log, options.pool_fd)
    with daemon_session(settings, log, stop) as session:
        if importer.failed():  # a wrong target fails before the worker declares itself
            importer.result()
        # leasing starts while a slow import finishes; the first unit waits for it
        Worker(settings, options, session, stop, log, load=importer.result).run()
    return 0


def _child(settings_json: dict[str, Any], options_json: dict[str, Any]) -> None:
    raise SystemExit(_one_process(settings_json, options_json))


def run_workers(settings: Settings, options: WorkerOptions) -> int:
    """Entry point of ``bpicert worker``: one process per ``--concurrency``."""
    if options.concurrency <= 1:
        return _one_process(settings.to_json(), asdict(options))
    die_with_parent()
    single_threaded_numerics()  # inherited by the spawned children
    ctx = multiprocessing.get_context("spawn")
    os.environ[PDEATHSIG_ENV] = str(os.getpid())
    child_opts = asdict(options) | {"concurrency": 1}
    procs = [
        ctx.Process(target=_child, args=(settings.to_json(), child_opts), name=f"worker-{i}")
        for i in range(options.concurrency)
    ]
    stopping: list[int] = []  # appended to by the handler: no lock in a signal handler

    def forward(signum: int, _frame: Any) -> None:
        stopping.append(signum)
        for p in procs:
            if p.pid is not None and p.exitcode is None:
                os.kill(p.pid, signal.SIGTERM)

    signal.signal(signal.SIGTERM, forward)
    signal.signal(signal.SIGINT, forward)
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    codes = [p.exitcode or 0 for p in procs]
    return (
        0
        if stopping and all(c in (0, -signal.SIGTERM) for c in codes)
        else max((abs(c) for c in codes), default=0)
    )
