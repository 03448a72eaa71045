"""The worker daemon: lease units, compute them with bpicert.shared, deliver the results.

Each worker process opens its own session and declares a liveliness token
``workers/<worker_id>`` — the coordinator re-queues its units the moment the token goes.
The main thread leases and computes; a renewal thread keeps the held leases alive. A
result is an Arrow IPC stream sent to the aggregator with the JSON header as attachment,
and the worker waits for the acknowledgement before it leases again. With
``--concurrency N`` the parent starts N such processes with the ``spawn`` start method
(fork is unsafe with Zenoh's threads) and forwards SIGTERM to them.

SIGTERM drains: the unit being computed is finished and delivered, units leased but not
started are handed back (``release`` without error, no failure counted), then exit 0.
The coordinator being absent is normal (restart, not started yet): leasing backs off
exponentially up to 2 s. With nothing to lease a worker waits 0.2 s, doubling up to 2 s,
unless the coordinator's wake-up on ``work`` (published on submit and on every re-queue)
ends the wait at once — so an idle fleet costs the coordinator little and a new job
still starts within milliseconds.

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
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from bpicert.services import messages as m
from bpicert.services.config import PDEATHSIG_ENV, Settings, die_with_parent
from bpicert.services.daemon import daemon_session, start_daemon, undeclare_quietly
from bpicert.services.logs import Log
from bpicert.services.rpc import Rejected, Unavailable, request
from bpicert.shared.errors import SpecError

if TYPE_CHECKING:
    import zenoh

__all__ = ["WorkerOptions", "Worker", "run_workers", "load_compute", "DEFAULT_COMPUTE"]

DEFAULT_COMPUTE = "bpicert.shared.mc.pipeline:compute_unit"


@dataclass(frozen=True)
class WorkerOptions:
    concurrency: int = 1
    compute: str = DEFAULT_COMPUTE
    max_units: int = 16
    #: with nothing to lease, wait this long, doubling up to idle_max; the coordinator's
    #: wake-up on ``work`` (submit, re-queue) ends the wait at once
    idle_poll: float = 0.2
    idle_max: float = 2.0
    result_timeout: float = 60.0
    #: how much work one lease request should fetch when units are short: enough to make
    #: the lease round trip negligible, little enough that the last units of a job are
    #: not hoarded by one worker while others idle
    batch_seconds: float = 0.2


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


class Worker:
    """One worker process's loop over one session."""

    def __init__(
        self,
        settings: Settings,
        options: WorkerOptions,
        session: zenoh.Session,
        stop: threading.Event,
        log: Log,
    ) -> None:
        self.keys = settings.keys
        self.options = options
        self.session = session
        self.stop = stop
        self.worker_id = _worker_id()
        self.log = log.bind(worker_id=self.worker_id)
        self.compute = load_compute(options.compute)
        self.lock = threading.Lock()
        self.held: dict[str, m.Grant] = {}
        self.revoked: set[str] = set()
        self.lease_seconds = 30.0
        self.specs: OrderedDict[str, Any] = OrderedDict()
        self.done = 0
        self.idle_polls = 0
        self.wakes = 0
        self.wake = threading.Event()
        self.finished = threading.Event()

    # -- leases --------------------------------------------------------------------------
    def _renew_loop(self) -> None:
        # runs until the main loop has finished, so a draining worker keeps its lease;
        # ticks often so a lease granted just now (its length known only from the grant)
        # is renewed at a quarter of its duration, never a stale longer period
        last = 0.0
        while not self.finished.wait(0.05):
            with self.lock:
                ids = tuple(self.held)
            now = time.monotonic()
            if not ids or now - last < self.lease_seconds / 4:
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
            if reply.revoked:
                with self.lock:
                    self.revoked.update(reply.revoked)
                self.log.warning("lease-revoked", lease_ids=list(reply.revoked))

    def _release(self, g: m.Grant, error: str | None) -> None:
        with self.lock:
            self.held.pop(g.lease_id, None)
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
                return
            except Unavailable:
                time.sleep(0.2)
            except Rejected as exc:
                self.log.warning(
                    "release-rejected", job_id=g.job_id, unit_id=g.unit_id, error=str(exc)
                )
                return
        # the lease deadline will return the unit anyway
        self.log.warning("release-undelivered", job_id=g.job_id, unit_id=g.unit_id)

    def _spec(self, job_id: str, text: str | None) -> Any:
        from bpicert.shared.mc.pipeline import parse_spec

        spec = self.specs.get(job_id)
        if spec is None:
            if text is None:
                raise SpecError("job_id", job_id, "a job whose spec came with the lease")
            spec = parse_spec(text, source=f"job {job_id}")
            self.specs[job_id] = spec
            while len(self.specs) > 32:
                self.specs.popitem(last=False)
        return spec

    # -- one unit ------------------------------------------------------------------------
    def _run_unit(self, g: m.Grant, spec_text: str | None) -> None:
        try:
            self._compute_and_deliver(g, spec_text)
        finally:
            with self.lock:  # whatever happened, this lease is no longer ours to renew
                self.held.pop(g.lease_id, None)
                self.revoked.discard(g.lease_id)

    def _compute_and_deliver(self, g: m.Grant, spec_text: str | None) -> None:
        log = self.log.bind(job_id=g.job_id, unit_id=g.unit_id, lease_id=g.lease_id)
        t0 = time.monotonic()
        try:
            spec = self._spec(g.job_id, spec_text)
            table = self.compute(spec, g.unit_id)
            payload = m.encode_table(table)
        except Exception as exc:  # the unit's own failure: reported, counted, never fatal
            text = f"{type(exc).__name__}: {exc}"
            log.error("unit-failed", error=text[:500])
            self._release(g, text)
            return
        log.info(
            "unit-computed",
            rows=table.num_rows,
            seconds=round(time.monotonic() - t0, 3),
            bytes=len(payload),
        )
        header = m.ResultHeader(
            job_id=g.job_id, unit_id=g.unit_id, lease_id=g.lease_id, worker_id=self.worker_id
        ).to_bytes()
        delay = 0.05
        t_send = time.monotonic()
        while True:
            try:
                ack = request(
                    self.session,
                    self.keys.result,
                    None,
                    m.Ack,
                    payload=payload,
                    attachment=header,
                    timeout=self.options.result_timeout,
                )
                log.info("result-acked", duplicate=ack.duplicate)
                self.done += 1
                break
            except Rejected as exc:
                log.error("result-rejected", error=str(exc)[:500])
                self._release(g, f"aggregator rejected the result: {exc}")
                return
            except Unavailable:
                with self.lock:
                    revoked = g.lease_id in self.revoked
                waited = time.monotonic() - t_send
                if revoked or (self.stop.is_set() and waited > 5.0) or waited > 600.0:
                    # someone else has (or will get) this unit; results are deterministic
                    log.warning("result-abandoned", revoked=revoked, waited_s=round(waited, 1))
                    if not revoked:
                        self._release(g, None)
                    return
                log.warning("aggregator-unreachable", retry_s=round(delay, 2))
                time.sleep(delay)
                delay = min(delay * 2, 2.0)

    # -- loop ----------------------------------------------------------------------------
    def _woken(self, _sample: Any) -> None:  # a Zenoh callback: set a flag, nothing more
        self.wakes += 1
        self.wake.set()

    def _idle(self, seconds: float) -> None:
        """Wait up to ``seconds`` for a wake-up (or a stop) before leasing again."""
        deadline = time.monotonic() + seconds
        while not self.stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return
            if self.wake.wait(min(left, 0.1)):
                return

    def run(self) -> None:
        token = self.session.liveliness().declare_token(self.keys.worker_token(self.worker_id))
        wake_sub = self.session.declare_subscriber(self.keys.work, self._woken)
        renewer = threading.Thread(target=self._renew_loop, name="renew", daemon=True)
        renewer.start()
        self.log.info("ready", compute=self.options.compute)
        batch = 1
        backoff = 0.05
        idle = self.options.idle_poll
        absent_logged = False
        try:
            while not self.stop.is_set():
                self.wake.clear()  # before asking: a wake-up after the answer is not lost
                lease = m.Lease(
                    worker_id=self.worker_id, max_units=batch, have=tuple(self.specs)[-64:]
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
                self.lease_seconds = reply.lease_seconds
                with self.lock:
                    for g in reply.leases:
                        self.held[g.lease_id] = g
                t0 = time.monotonic()
                ran = 0
                for g in reply.leases:
                    with self.lock:
                        revoked = g.lease_id in self.revoked
                        if revoked:  # reassigned before we started it: skip
                            self.held.pop(g.lease_id, None)
                            self.revoked.discard(g.lease_id)
                    if revoked:
                        continue
                    if self.stop.is_set():
                        self.log.info("handing-back", job_id=g.job_id, unit_id=g.unit_id)
                        self._release(g, None)
                        continue
                    self._run_unit(g, reply.specs.get(g.job_id))
                    ran += 1
                if ran:
                    per_unit = (time.monotonic() - t0) / ran
                    target = self.options.batch_seconds / max(per_unit, 1e-4)
                    batch = int(min(max(target, 1), self.options.max_units))
        finally:
            self.finished.set()
            renewer.join(timeout=5)
            undeclare_quietly(wake_sub)
            undeclare_quietly(token)
            self.log.info("stopped", units=self.done, idle_polls=self.idle_polls, wakes=self.wakes)


#: one worker process per core: numeric libraries must not start their own thread pools
#: on top (oversubscription halves throughput on a 2-core machine). setdefault, so an
#: operator can still choose otherwise.
_SINGLE_THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
)


def _single_threaded_numerics() -> None:
    for var in _SINGLE_THREAD_ENV:
        os.environ.setdefault(var, "1")


def _one_process(settings_json: dict[str, Any], options_json: dict[str, Any]) -> int:
    _single_threaded_numerics()  # before numpy is first imported (by the compute target)
    log, stop = start_daemon("worker")
    settings = Settings.from_json(settings_json)
    options = WorkerOptions(**options_json)
    load_compute(options.compute)  # fail before connecting if the target is wrong
    with daemon_session(settings, log, stop) as session:
        Worker(settings, options, session, stop, log).run()
    return 0


def _child(settings_json: dict[str, Any], options_json: dict[str, Any]) -> None:
    raise SystemExit(_one_process(settings_json, options_json))


def run_workers(settings: Settings, options: WorkerOptions) -> int:
    """Entry point of ``bpicert worker``: one process per ``--concurrency``."""
    if options.concurrency <= 1:
        return _one_process(settings.to_json(), asdict(options))
    die_with_parent()
    _single_threaded_numerics()  # inherited by the spawned children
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
