"""A warm compute process shared by the workers of one host: warm once, fork a servant each.

A worker's numerical stack and compiled kernels take about a second of CPU to load, and
each worker process loaded them again; on a machine with as many cores as workers that
second of every worker but one came out of the job (docs/service.md §6). The pool loads
them once, then forks one *servant* per worker. A worker keeps its own session, leases,
renewals and results, exactly as before; only the unit's computation happens in its
servant, over a socket pair the embedded cluster made for the two of them:

- request: one frame of versioned JSON, ``{"v": 1, "job_id", "unit_id", "spec"}`` — the
  spec's TOML text, sent with a job's first unit only (``null`` after; a servant that no
  longer has it answers ``need-spec``);
- answer: one frame of JSON (``{"v": 1, "ok": true}``, or ``"ok": false`` with the unit's
  error text), then, when ok, one frame of the unit's table as an Arrow IPC stream.

Frames are an 8-byte big-endian length and the bytes, size-limited on both ends; nothing
is pickled. The fork is safe because the pool never imports zenoh and runs no thread
other than its main one when it forks (checked; otherwise it refuses and the workers
compute themselves, see :class:`PoolLost`).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import stat
import struct
import sys
import threading
from collections import OrderedDict
from typing import TYPE_CHECKING, Any

from bpicert.services.config import die_with_parent
from bpicert.services.logs import Log
from bpicert.services.messages import MAX_ERROR_CHARS, MAX_RESULT_BYTES, MAX_SPEC_BYTES
from bpicert.shared.errors import SpecError

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = ["PoolClient", "PoolLost", "UnitError", "run_pool"]

VERSION = 1
_LEN = struct.Struct(">Q")
#: a request: ids and a spec text, as JSON
MAX_REQUEST_BYTES = 2 * MAX_SPEC_BYTES + (64 << 10)
#: the JSON answer before a table
MAX_ANSWER_BYTES = 4 * MAX_ERROR_CHARS + 1024
#: specs a servant keeps parsed (a worker's jobs at once: one, rarely a few)
SPECS_KEPT = 32


class PoolLost(Exception):
    """The servant is gone (killed, crashed, or the pool stopped) or spoke out of turn."""


class UnitError(Exception):
    """The unit's computation raised in the servant; the text is the servant's."""


def _send(sock: socket.socket, payload: bytes) -> None:
    sock.sendall(_LEN.pack(len(payload)) + payload)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise EOFError
        got += k
    return bytes(buf)


def _recv(sock: socket.socket, limit: int) -> bytes:
    (n,) = _LEN.unpack(_recv_exact(sock, _LEN.size))
    if n > limit:
        raise ValueError(f"frame of {n} bytes, over the limit of {limit}")
    return _recv_exact(sock, n)


# -- the worker's side ---------------------------------------------------------------------
class PoolClient:
    """A worker's end of its socket pair: ``compute(job_id, spec_text, unit_id)``.

    Raises :class:`UnitError` when the unit failed (the worker reports it as any unit's
    failure) and :class:`PoolLost` when there is no servant to answer (the worker then
    computes the units itself)."""

    def __init__(self, fd: int) -> None:
        self.sock = socket.socket(fileno=fd)
        self.has_spec: OrderedDict[str, None] = OrderedDict()

    def compute(self, job_id: str, spec_text: str, unit_id: str) -> pa.Table:
        answer = self._ask(job_id, unit_id, None if job_id in self.has_spec else spec_text)
        if answer.get("error") == "need-spec":
            answer = self._ask(job_id, unit_id, spec_text)
        if answer.get("ok") is not True:
            raise UnitError(
                str(answer.get("error", "the servant gave no reason"))[:MAX_ERROR_CHARS]
            )
        self.has_spec[job_id] = None
        self.has_spec.move_to_end(job_id)
        while len(self.has_spec) > SPECS_KEPT:
            self.has_spec.popitem(last=False)
        import pyarrow as pa

        try:
            data = _recv(self.sock, MAX_RESULT_BYTES)
            return pa.ipc.open_stream(pa.py_buffer(data)).read_all()
        except (OSError, EOFError, ValueError, pa.ArrowInvalid) as exc:
            raise PoolLost(f"the table of {unit_id}: {exc or type(exc).__name__}") from exc

    def _ask(self, job_id: str, unit_id: str, spec: str | None) -> dict[str, Any]:
        req = {"v": VERSION, "job_id": job_id, "unit_id": unit_id, "spec": spec}
        try:
            _send(self.sock, json.dumps(req).encode())
            answer = json.loads(_recv(self.sock, MAX_ANSWER_BYTES))
        except (OSError, EOFError, ValueError) as exc:
            raise PoolLost(f"no answer for {unit_id}: {exc or type(exc).__name__}") from exc
        if not isinstance(answer, dict) or answer.get("v") != VERSION:
            raise PoolLost(f"an answer the worker does not read: {str(answer)[:200]}")
        return answer

    def close(self) -> None:
        self.sock.close()


# -- the pool's side -----------------------------------------------------------------------
def _serve(sock: socket.socket, fn: Any, parse: Any) -> int:
    """A servant: answer requests until the worker closes its end (0), or until it sends
    something that is not a request (1: the worker sees the pool lost)."""
    specs: OrderedDict[str, Any] = OrderedDict()
    while True:
        try:
            req = json.loads(_recv(sock, MAX_REQUEST_BYTES))
        except EOFError:
            return 0
        except ValueError:
            return 1
        if not (
            isinstance(req, dict)
            and req.get("v") == VERSION
            and isinstance(req.get("job_id"), str)
            and isinstance(req.get("unit_id"), str)
            and (req.get("spec") is None or isinstance(req.get("spec"), str))
        ):
            return 1
        job_id, text = req["job_id"], req["spec"]
        try:
            if text is not None:
                specs[job_id] = parse(text, source=f"job {job_id}")
            spec = specs.get(job_id)
            if spec is None:
                _send(sock, json.dumps({"v": VERSION, "ok": False, "error": "need-spec"}).encode())
                continue
            specs.move_to_end(job_id)
            while len(specs) > SPECS_KEPT:
                specs.popitem(last=False)
            table = fn(spec, req["unit_id"])
            import pyarrow as pa

            sink = pa.BufferOutputStream()
            with pa.ipc.new_stream(sink, table.schema) as w:
                w.write_table(table)
            data = sink.getvalue().to_pybytes()
        except Exception as exc:  # the unit's own failure, reported as the worker would
            text = f"{type(exc).__name__}: {exc}"[:MAX_ERROR_CHARS]
            _send(sock, json.dumps({"v": VERSION, "ok": False, "error": text}).encode())
            continue
        _send(sock, json.dumps({"v": VERSION, "ok": True}).encode())
        _send(sock, data)


def _servant(fd: int, others: list[int], fn: Any, parse: Any) -> int:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the terminal's ^C is the worker's to handle
    for other in others:
        os.close(other)
    _die_with_zygote()
    with socket.socket(fileno=fd) as sock:
        try:
            return _serve(sock, fn, parse)
        except OSError:  # the worker went away mid-answer
            return 0


def _die_with_zygote() -> None:
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


#: native threads known to survive a fork: pyarrow's jemalloc purger (it has fork handlers)
_FORK_SAFE_THREADS = {"jemalloc_bg_thd"}


def _fork_hazards() -> str:
    """Why forking this process now would not be safe ('' if it is): zenoh imported, or
    a thread other than the main one and jemalloc's (a lock it holds would stay locked
    in every servant)."""
    if "zenoh" in sys.modules:
        return "the compute target imported zenoh"
    if threading.active_count() != 1:
        return f"the compute target started {threading.active_count() - 1} Python thread(s)"
    me = os.getpid()
    others = []
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return "this system does not list a process's threads (/proc/self/task)"
    for tid in tids:
        if int(tid) == me:
            continue
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
        except OSError:  # ended meanwhile
            continue
        if name not in _FORK_SAFE_THREADS:
            others.append(name)
    return f"native threads running: {', '.join(sorted(others))}" if others else ""


def run_pool(fds: list[int], compute: str) -> int:
    """Entry point of ``bpicert pool`` (started by the embedded cluster, not by hand)."""
    from bpicert.services.daemon import single_threaded_numerics
    from bpicert.services.worker import DEFAULT_COMPUTE, load_compute, warm_up

    single_threaded_numerics()  # before numpy is imported: no BLAS threads to fork
    from bpicert.shared.mc.spec import parse_spec

    for fd in fds:
        try:
            is_socket = stat.S_ISSOCK(os.fstat(fd).st_mode)
        except OSError:
            is_socket = False
        if not is_socket:
            raise SpecError("--fd", fd, "a socket descriptor this process inherited")
    die_with_parent()
    log = Log("pool")
    stopping: list[int] = []
    children: list[int] = []

    def stop(signum: int, _frame: Any) -> None:
        stopping.append(signum)
        for pid in children:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    fn = load_compute(compute)
    import pyarrow  # noqa: F401  (the servants encode their tables)

    if compute == DEFAULT_COMPUTE:
        warm_up(fn, log)
    unsafe = _fork_hazards()
    if unsafe:  # the workers find their socket closed and compute themselves
        log.error("pool-refused", reason=unsafe)
        return 2
    for i, fd in enumerate(fds):
        if stopping:
            break
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                code = _servant(fd, [f for f in fds[i + 1 :]], fn, parse_spec)
            finally:
                os._exit(code)
        children.append(pid)
        os.close(fd)
    log.info("ready", servants=len(children), compute=compute)
    codes = []
    for pid in children:
        while True:
            try:
                _, status = os.waitpid(pid, 0)
                break
            except ChildProcessError:
                status = 0
                break
            except InterruptedError:
                continue
        codes.append(os.waitstatus_to_exitcode(status))
    log.info("stopped", codes=codes)
    bad = [c for c in codes if c not in (0, -signal.SIGTERM, -signal.SIGKILL)]
    return 0 if stopping or not bad else max(abs(c) for c in bad)
