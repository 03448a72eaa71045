"""A warm compute process shared by the workers of one host: warm once, fork a servant each.

A worker's numerical stack and compiled kernels take about a second of CPU to load, and
each worker process loaded them again; on a machine with as many cores as workers that
second of every worker but one came out of the job (docs/service.md §6). The pool loads
them once, then forks one *servant* per worker. A worker keeps its own session, leases,
renewals and results, exactly as before; only the unit's computation happens in its
servant, over a socket pair the embedded cluster made for the two of them:

- request: one frame of versioned JSON, ``{"v": 2, "job_id", "units": [...], "spec"}`` —
  up to 256 units of one job, and the spec's TOML text with a job's first request only
  (``null`` after; a servant that no longer has it answers ``need-spec``, once);
- answers: one frame of JSON per unit, in order, as each is computed —
  ``{"v": 2, "ok": true, "s": seconds, "rows": n, "part": k}``, or ``"ok": false`` with
  the unit's error text — then, after the last, the computed units' tables as Arrow IPC
  streams: one stream (part) per run of consecutive units with one schema, ``part``
  counting from 0 (one part, nearly always).

The worker forwards each part to the aggregator as it came, one result part of the
message it sends: it never decodes a table nor imports pyarrow (a quarter of a second
of CPU at its start, and a concatenation and an encoding per unit, saved). A request's
tiny units thus travel as one stream, as the worker's own batches did.

Frames are an 8-byte big-endian length and the bytes, size-limited on both ends; nothing
is pickled. The fork is safe because the pool never imports zenoh and runs no thread
but its main one and pyarrow's jemalloc purger when it forks (checked; otherwise it
refuses, and the workers compute themselves: see :class:`PoolLost`).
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
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, BinaryIO

from bpicert.services.config import die_with_parent
from bpicert.services.logs import Log
from bpicert.services.messages import (
    MAX_ERROR_CHARS,
    MAX_RESULT_BYTES,
    MAX_SPEC_BYTES,
    encode_tables,
)
from bpicert.shared.errors import SpecError

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = ["Answer", "Computed", "PoolClient", "PoolLost", "UnitError", "run_pool"]

VERSION = 2
_LEN = struct.Struct(">Q")
#: a request: ids and a spec text, as JSON
MAX_REQUEST_BYTES = 2 * MAX_SPEC_BYTES + (256 << 10)
#: the JSON answer before a table: an error text of MAX_ERROR_CHARS characters, each
#: escaped by json.dumps into at most 6 bytes (\uXXXX), and the rest
MAX_ANSWER_BYTES = 6 * MAX_ERROR_CHARS + 1024
#: specs a servant keeps parsed (a worker's jobs at once: one, rarely a few)
SPECS_KEPT = 32
#: units in one request (a worker asks for about 10 ms of tiny units at once)
MAX_UNITS_PER_REQUEST = 256


class PoolLost(Exception):
    """The servant is gone (killed, crashed, or the pool stopped) or spoke out of turn.

    ``partial`` holds the units it answered, in order, before it went: the unit after
    them is the one it was computing (none if it answered every unit). Their tables
    never came: a computed unit there is to be handed back, not charged."""

    def __init__(self, text: str, partial: list[Computed | UnitError] | None = None) -> None:
        super().__init__(text)
        self.partial: list[Computed | UnitError] = partial or []


class UnitError(Exception):
    """The unit's computation raised in the servant; the text is the servant's."""


@dataclass(frozen=True)
class Computed:
    #: the unit's rows in its part
    rows: int
    #: the servant's compute time of the unit
    seconds: float
    #: which of the request's parts holds its rows (after the rows of the units before it)
    part: int


@dataclass(frozen=True)
class Answer:
    """A request's answer: each unit's outcome in order, and the parts, the computed
    units' rows as Arrow IPC streams (bytes, as the servant encoded them)."""

    outs: list[Computed | UnitError]
    parts: list[bytes]

    def tables(self) -> list[pa.Table]:
        """The parts decoded, validated as the aggregator does (tests, :meth:`compute`)."""
        from bpicert.services.messages import decode_table

        return [decode_table(data) for data in self.parts]


def _frame(payload: bytes) -> bytes:
    return _LEN.pack(len(payload)) + payload


def _read_exact(rfile: BinaryIO, n: int) -> bytes:
    data = rfile.read(n)
    if data is None or len(data) < n:
        raise EOFError
    return data


def _recv(rfile: BinaryIO, limit: int) -> bytes:
    """One frame from a buffered reader of the socket (a frame is then one system call
    or two, not four: what a one-sample unit's round trip is made of)."""
    (n,) = _LEN.unpack(_read_exact(rfile, _LEN.size))
    if n > limit:
        raise ValueError(f"frame of {n} bytes, over the limit of {limit}")
    return _read_exact(rfile, n)


# -- the worker's side ---------------------------------------------------------------------
class PoolClient:
    """A worker's end of its socket pair: ``compute_many(job_id, spec_text, unit_ids)``.

    Several units of one job go in one request (one-sample units would otherwise pay a
    round trip each, about as much as their computation): each comes back in order, as
    a :class:`Computed` or as the :class:`UnitError` of a unit that raised (the worker
    reports it as any unit's failure). :class:`PoolLost` when there is no servant to
    answer (the worker then computes the units itself)."""

    def __init__(self, fd: int) -> None:
        self.sock = socket.socket(fileno=fd)
        self.rfile = self.sock.makefile("rb")
        self.has_spec: OrderedDict[str, None] = OrderedDict()
        #: answers received: 0 means the servant never served (a pool that refused)
        self.answered = 0

    def compute(self, job_id: str, spec_text: str, unit_id: str) -> pa.Table:
        """One unit's table (raises its :class:`UnitError`)."""
        answer = self.compute_many(job_id, spec_text, [unit_id])
        (out,) = answer.outs
        if isinstance(out, UnitError):
            raise out
        (table,) = answer.tables()
        return table

    def compute_many(self, job_id: str, spec_text: str, unit_ids: list[str]) -> Answer:
        spec = None if job_id in self.has_spec else spec_text
        self._ask(job_id, unit_ids, spec)
        answer = self._answer(unit_ids[0], [])
        if answer.get("error") == "need-spec":  # the servant had let the spec go
            self._ask(job_id, unit_ids, spec_text)
            answer = self._answer(unit_ids[0], [])
        self.has_spec[job_id] = None
        self.has_spec.move_to_end(job_id)
        while len(self.has_spec) > SPECS_KEPT:
            self.has_spec.popitem(last=False)
        out: list[Computed | UnitError] = []
        last = -1  # the part of the last unit computed
        for k, unit_id in enumerate(unit_ids):
            if k:
                answer = self._answer(unit_id, out)
            if answer.get("ok") is True:
                computed = self._computed(unit_id, answer, last, out)
                last = computed.part
                out.append(computed)
            else:
                text = str(answer.get("error", "the servant gave no reason"))
                out.append(UnitError(text[:MAX_ERROR_CHARS]))
        parts = []
        for _ in range(last + 1):
            try:  # the servant is this worker's own computation in a forked process: its
                # parts go on as they came, validated (as every result) by the aggregator
                parts.append(_recv(self.rfile, MAX_RESULT_BYTES))
            except (OSError, EOFError, ValueError) as exc:
                text = f"the tables of {unit_ids[0]}...: {exc or type(exc).__name__}"
                raise PoolLost(text, out) from exc
        return Answer(out, parts)

    @staticmethod
    def _computed(
        unit_id: str, answer: dict[str, Any], last: int, partial: list[Computed | UnitError]
    ) -> Computed:
        """A unit's ok answer, checked: its part is the last unit's or the next one."""
        rows, part, s = answer.get("rows"), answer.get("part"), answer.get("s", 0.0)
        if not (
            type(rows) is int
            and rows >= 0
            and type(part) is int
            and max(last, 0) <= part <= last + 1
            and isinstance(s, (int, float))
        ):
            raise PoolLost(f"an answer for {unit_id} the worker does not read: {answer}", partial)
        return Computed(rows, float(s), part)

    def _ask(self, job_id: str, unit_ids: list[str], spec: str | None) -> None:
        req = {"v": VERSION, "job_id": job_id, "units": unit_ids, "spec": spec}
        try:
            self.sock.sendall(_frame(json.dumps(req).encode()))
        except OSError as exc:
            raise PoolLost(f"no servant to ask for {unit_ids[0]}: {exc}") from exc

    def _answer(self, unit_id: str, partial: list[Computed | UnitError]) -> dict[str, Any]:
        try:
            answer = json.loads(_recv(self.rfile, MAX_ANSWER_BYTES))
        except (OSError, EOFError, ValueError) as exc:
            text = f"no answer for {unit_id}: {exc or type(exc).__name__}"
            raise PoolLost(text, partial) from exc
        if not isinstance(answer, dict) or answer.get("v") != VERSION:
            raise PoolLost(f"an answer the worker does not read: {str(answer)[:200]}", partial)
        self.answered += 1
        return answer

    def close(self) -> None:
        self.rfile.close()
        self.sock.close()


def check_socket_fd(flag: str, fd: int) -> None:
    """Refuse (SpecError naming ``flag``) a descriptor that is not an inherited socket."""
    try:
        is_socket = stat.S_ISSOCK(os.fstat(fd).st_mode)
    except OSError:
        is_socket = False
    if not is_socket:
        raise SpecError(flag, fd, "a socket descriptor this process inherited")


# -- the pool's side -----------------------------------------------------------------------
def _serve(sock: socket.socket, fn: Any, parse: Any) -> int:
    """A servant: answer requests until the worker closes its end (0), or until it sends
    something that is not a request (1: the worker sees the pool lost)."""
    specs: OrderedDict[str, Any] = OrderedDict()
    rfile = sock.makefile("rb")
    while True:
        try:
            req = json.loads(_recv(rfile, MAX_REQUEST_BYTES))
        except EOFError:
            return 0
        except ValueError:
            return 1
        units = req.get("units") if isinstance(req, dict) else None
        if not (
            isinstance(req, dict)
            and req.get("v") == VERSION
            and isinstance(req.get("job_id"), str)
            and isinstance(units, list)
            and 1 <= len(units) <= MAX_UNITS_PER_REQUEST
            and all(isinstance(u, str) for u in units)
            and (req.get("spec") is None or isinstance(req.get("spec"), str))
        ):
            return 1
        job_id, text = req["job_id"], req["spec"]
        try:
            if text is not None:
                specs[job_id] = parse(text, source=f"job {job_id}")
        except Exception as exc:  # every unit of the request fails as the spec did
            error = _answer(False, f"{type(exc).__name__}: {exc}"[:MAX_ERROR_CHARS])
            sock.sendall(b"".join(_frame(error) for _ in units))
            continue
        spec = specs.get(job_id)
        if spec is None:
            sock.sendall(_frame(_answer(False, "need-spec")))
            continue
        specs.move_to_end(job_id)
        while len(specs) > SPECS_KEPT:
            specs.popitem(last=False)
        parts: list[list[Any]] = []  # the computed units' tables, a list per part
        for unit_id in units:
            t0 = time.monotonic()
            try:
                table = fn(spec, unit_id)
                rows = table.num_rows
            except Exception as exc:  # the unit's own failure, reported as the worker would
                error = f"{type(exc).__name__}: {exc}"[:MAX_ERROR_CHARS]
                sock.sendall(_frame(_answer(False, error)))
                continue
            if parts and parts[-1][-1].schema.equals(table.schema):
                parts[-1].append(table)
            else:  # a part per run of one schema (a job's sim and LMI units differ)
                parts.append([table])
            s = round(time.monotonic() - t0, 6)
            ok = {"v": VERSION, "ok": True, "s": s, "rows": rows, "part": len(parts) - 1}
            sock.sendall(_frame(json.dumps(ok).encode()))
        try:
            frames = [_frame(encode_tables(tables)) for tables in parts]
        except Exception:  # answered ok, not encodable: the worker sees the pool lost, hands
            return 1  # the units back, computes them itself and reports what it meets
        for frame in frames:
            sock.sendall(frame)


def _answer(ok: bool, error: str) -> bytes:
    return json.dumps({"v": VERSION, "ok": ok, "error": error}).encode()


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
        check_socket_fd("--fd", fd)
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
    for pid in children:  # (a signal does not interrupt the wait: PEP 475)
        try:
            _, status = os.waitpid(pid, 0)
        except ChildProcessError:  # already reaped
            status = 0
        codes.append(os.waitstatus_to_exitcode(status))
    log.info("stopped", codes=codes)
    bad = [c for c in codes if c not in (0, -signal.SIGTERM, -signal.SIGKILL)]
    code = 0 if stopping or not bad else max(abs(c) for c in bad)
    # nothing here needs finalizing (the servants are gone, the log is written): tearing
    # the numerical stack down would cost 0.2 s of CPU on `bpicert run`'s way out
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
