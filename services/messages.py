"""Wire messages: frozen, versioned JSON control messages and Arrow IPC result tables.

Every control message is a JSON object ``{"v": 2, "type": "<kind>", ...}``. On receipt it
is checked field by field (types, ranges, id formats, no unknown fields) and against size
limits *before* anything else looks at it; a bad one raises :class:`MessageError`, which a
daemon turns into an error reply ``{"v": 2, "type": "error", "error": "<field>: <what>"}``
and one log line — never a crash. Results are Arrow IPC streams with a small JSON header
sent as the Zenoh attachment. Nothing is ever pickled.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

from bpicert.services.states import JobState
from bpicert.shared.errors import TransportError

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = [
    "VERSION",
    "MAX_CONTROL_BYTES",
    "MAX_SPEC_BYTES",
    "MAX_RESULT_BYTES",
    "MAX_HEADER_BYTES",
    "MessageError",
    "Message",
    "Submit",
    "SubmitReply",
    "StatusRequest",
    "StatusReply",
    "Cancel",
    "CancelReply",
    "Lease",
    "LeaseReply",
    "Renew",
    "RenewReply",
    "Release",
    "UnitRange",
    "UnitsDone",
    "JobDone",
    "JobFailed",
    "DoneReply",
    "Ack",
    "ErrorReply",
    "ResultUnit",
    "ResultPart",
    "ResultHeader",
    "ResultAck",
    "Progress",
    "Holding",
    "FailedAttempt",
    "CellCount",
    "CellsProgress",
    "decode",
    "decode_any",
    "decode_reply",
    "error_bytes",
    "encode_table",
    "encode_tables",
    "decode_table",
    "make_job_id",
    "JOB_ID_RE",
]

#: the wire protocol: 2 batches leases, results and completions (docs/service.md §3)
VERSION = 2
#: the progress event's own schema, stable for dashboards (docs/service.md §3.3): 2 adds
#: re-queues, holdings, failed units and the spec; a schema-1 event still decodes
PROGRESS_SCHEMA = 2
#: the aggregator's per-cell event (docs/service.md §3.4)
CELLS_SCHEMA = 1
#: bounds of what one progress event lists (a job may have a million units)
MAX_HOLDERS = 64  # workers listed in ``holdings``
MAX_HELD_LISTED = 8  # units listed per worker
MAX_FAILED_LISTED = 8  # failed attempts listed
MAX_CELLS_PER_EVENT = 2048
MAX_CONTROL_BYTES = 1 << 20  # 1 MiB: any JSON control message
MAX_SPEC_BYTES = 256 << 10  # a job spec's TOML text
MAX_RESULT_BYTES = 64 << 20  # one result message's Arrow IPC payload
MAX_HEADER_BYTES = 256 << 10  # the JSON header attached to a result
MAX_ERROR_CHARS = 8 << 10  # an exception text reported by a worker
MAX_LIST = 1024
MAX_UNITS_PER_MESSAGE = 1024  # units leased, or results sent, in one message
MAX_HELD = 4096  # leases one worker renews at once; units in one completion message

JOB_ID_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,47}-[0-9a-f]{8}-[0-9a-f]{6}$")
# unit ids are path-like ("sim/c003/lfm/bpi/k00"); ".." never appears in a valid one
UNIT_ID_RE = re.compile(r"^(?!.*\.\.)[A-Za-z0-9][A-Za-z0-9_.:=+/-]{0,127}$")
WORKER_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
LEASE_ID_RE = re.compile(r"^[0-9a-f]{16}$")


class MessageError(TransportError):
    """A message that failed validation: which field, and what was wrong with it."""

    def __init__(self, field_name: str, what: str) -> None:
        self.field = field_name
        self.what = what
        super().__init__(f"{field_name}: {what}")


Check = Callable[[str, Any], Any]


def _fail(name: str, what: str) -> None:
    raise MessageError(name, what)


def _str(max_len: int, pattern: re.Pattern[str] | None = None, what: str = "") -> Check:
    def check(name: str, value: Any) -> str:
        if not isinstance(value, str):
            _fail(name, f"expected a string, got {type(value).__name__}")
        if len(value) > max_len:
            _fail(name, f"longer than {max_len} characters")
        if pattern is not None and not pattern.match(value):
            _fail(name, f"{value[:80]!r} is not {what or 'well formed'}")
        return value

    return check


def _int(lo: int, hi: int) -> Check:
    def check(name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(name, f"expected an integer, got {type(value).__name__}")
        if not lo <= value <= hi:
            _fail(name, f"{value} outside [{lo}, {hi}]")
        return value

    return check


def _float(lo: float, hi: float) -> Check:
    def check(name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(name, f"expected a number, got {type(value).__name__}")
        if not math.isfinite(value) or not lo <= value <= hi:
            _fail(name, f"{value} outside [{lo}, {hi}]")
        return float(value)

    return check


def _bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        _fail(name, f"expected true/false, got {type(value).__name__}")
    return value


def _opt(inner: Check) -> Check:
    def check(name: str, value: Any) -> Any:
        return None if value is None else inner(name, value)

    return check


def _list(inner: Check, max_items: int = MAX_LIST) -> Check:
    def check(name: str, value: Any) -> tuple[Any, ...]:
        if not isinstance(value, list | tuple):
            _fail(name, f"expected a list, got {type(value).__name__}")
        if len(value) > max_items:
            _fail(name, f"more than {max_items} items")
        return tuple(inner(f"{name}[{i}]", v) for i, v in enumerate(value))

    return check


def _record(cls: type[Message]) -> Check:
    def check(name: str, value: Any) -> Any:
        return _from_obj(cls, value, prefix=f"{name}.")

    return check


def _mapping(key: Check, val: Check, max_items: int = 64) -> Check:
    def check(name: str, value: Any) -> dict[str, Any]:
        if not isinstance(value, dict):
            _fail(name, f"expected an object, got {type(value).__name__}")
        if len(value) > max_items:
            _fail(name, f"more than {max_items} entries")
        return {key(f"{name} key", k): val(f"{name}[{k}]", v) for k, v in value.items()}

    return check


job_id = _str(64, JOB_ID_RE, "a job id (<name>-<8 hex>-<6 hex>)")
unit_id = _str(128, UNIT_ID_RE, "a unit id")
worker_id = _str(64, WORKER_ID_RE, "a worker id")
lease_id = _str(16, LEASE_ID_RE, "a lease id (16 hex digits)")
state = _str(16, re.compile("^(" + "|".join(sorted(JobState)) + ")$"), "a job state")
count = _int(0, 1 << 53)


def _f(check: Check, default: Any = dataclasses.MISSING) -> Any:
    return field(default=default, metadata={"check": check})


T = TypeVar("T", bound="Message")


@dataclass(frozen=True)
class Message:
    """Base of every control message; subclasses set ``TYPE`` and annotate checked fields."""

    TYPE: ClassVar[str] = ""

    def to_obj(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": VERSION, "type": self.TYPE}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = _plain(value)
        return out

    def to_bytes(self) -> bytes:
        data = json.dumps(self.to_obj(), separators=(",", ":"), allow_nan=False).encode()
        return data


def _plain(value: Any) -> Any:
    if isinstance(value, Message):
        obj = value.to_obj()
        del obj["v"], obj["type"]
        return obj
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class Submit(Message):
    TYPE: ClassVar[str] = "submit"
    spec: str = _f(_str(MAX_SPEC_BYTES))
    source: str = _f(_str(256), "<spec>")


@dataclass(frozen=True)
class SubmitReply(Message):
    TYPE: ClassVar[str] = "submitted"
    job_id: str = _f(job_id)
    name: str = _f(_str(256))
    n_units: int = _f(count)
    n_samples: int = _f(count)


@dataclass(frozen=True)
class StatusRequest(Message):
    TYPE: ClassVar[str] = "status"
    job_id: str | None = _f(_opt(job_id), None)


@dataclass(frozen=True)
class JobStatus(Message):
    """A job's row in the ledger: its state and its units counted by state."""

    TYPE: ClassVar[str] = "job"
    job_id: str = _f(job_id)
    name: str = _f(_str(256))
    state: str = _f(state)
    reason: str | None = _f(_opt(_str(MAX_ERROR_CHARS)), None)
    units_total: int = _f(count, 0)
    units_queued: int = _f(count, 0)
    units_leased: int = _f(count, 0)
    units_done: int = _f(count, 0)
    units_failed: int = _f(count, 0)
    units_canceled: int = _f(count, 0)
    units_skipped: int = _f(count, 0)
    samples_total: int = _f(count, 0)
    samples_done: int = _f(count, 0)
    created: float = _f(_float(0, 1e12), 0.0)
    finished: float | None = _f(_opt(_float(0, 1e12)), None)
    certificate: str | None = _f(_opt(_str(4096)), None)


@dataclass(frozen=True)
class StatusReply(Message):
    """Jobs (one, or the open ones and the latest others) and the workers connected."""

    TYPE: ClassVar[str] = "status-reply"
    jobs: tuple[JobStatus, ...] = _f(_list(_record(JobStatus), 10_000), ())
    workers: int = _f(count, 0)


@dataclass(frozen=True)
class Cancel(Message):
    TYPE: ClassVar[str] = "cancel"
    job_id: str = _f(job_id)


@dataclass(frozen=True)
class CancelReply(Message):
    """``state`` after the request; ``changed`` is false when the job had already
    ended (a repeated cancel, or a job that finished first)."""

    TYPE: ClassVar[str] = "canceled"
    job_id: str = _f(job_id)
    state: str = _f(state)
    changed: bool = _f(_bool, True)


@dataclass(frozen=True)
class Lease(Message):
    TYPE: ClassVar[str] = "lease"
    worker_id: str = _f(worker_id)
    max_units: int = _f(_int(1, MAX_UNITS_PER_MESSAGE), 1)
    have: tuple[str, ...] = _f(_list(job_id, 64), ())


@dataclass(frozen=True)
class Grant(Message):
    TYPE: ClassVar[str] = "grant"
    lease_id: str = _f(lease_id)
    job_id: str = _f(job_id)
    unit_id: str = _f(unit_id)
    n_samples: int = _f(count, 0)


@dataclass(frozen=True)
class LeaseReply(Message):
    TYPE: ClassVar[str] = "leased"
    leases: tuple[Grant, ...] = _f(_list(_record(Grant), MAX_UNITS_PER_MESSAGE), ())
    specs: dict[str, str] = field(
        default_factory=dict, metadata={"check": _mapping(job_id, _str(MAX_SPEC_BYTES), 64)}
    )
    lease_seconds: float = _f(_float(0.01, 86400.0), 30.0)


@dataclass(frozen=True)
class Renew(Message):
    TYPE: ClassVar[str] = "renew"
    worker_id: str = _f(worker_id)
    lease_ids: tuple[str, ...] = _f(_list(lease_id, MAX_HELD), ())


@dataclass(frozen=True)
class RenewReply(Message):
    TYPE: ClassVar[str] = "renewed"
    valid: tuple[str, ...] = _f(_list(lease_id, MAX_HELD), ())
    revoked: tuple[str, ...] = _f(_list(lease_id, MAX_HELD), ())


@dataclass(frozen=True)
class Release(Message):
    """A worker hands a unit back: ``error`` set means the computation raised."""

    TYPE: ClassVar[str] = "release"
    worker_id: str = _f(worker_id)
    lease_id: str = _f(lease_id)
    job_id: str = _f(job_id)
    unit_id: str = _f(unit_id)
    error: str | None = _f(_opt(_str(MAX_ERROR_CHARS)), None)


@dataclass(frozen=True)
class UnitRange(Message):
    """Units ``first .. first+count-1`` with ids ``<id_prefix><k, id_width digits>``
    holding ``samples`` in order, ``per_unit`` each (the ledger's range of units); id
    width 0: one unit whose id is the prefix (docs/service.md §4.4)."""

    TYPE: ClassVar[str] = "range"
    kind: str = _f(_str(16, re.compile(r"^[a-z][a-z0-9_-]*$"), "a unit kind"))
    id_prefix: str = _f(_str(128, UNIT_ID_RE, "a unit id prefix"))
    id_width: int = _f(_int(0, 12))
    first: int = _f(_int(0, 1 << 40), 0)
    samples: int = _f(_int(0, 1 << 53), 0)
    per_unit: int = _f(_int(0, 1 << 53), 0)
    count: int = _f(_int(1, 1 << 40), 1)  # last: the name shadows the module's check


@dataclass(frozen=True)
class UnitsDone(Message):
    """The aggregator has persisted these units' results (one job).

    ``add`` and ``skip`` are for adaptive refinement: units the persisted results call
    for and planned units they make unnecessary, applied by the coordinator in the same
    transaction as the completions (docs/service.md §4). ``spec_wanted``: the reply
    carries the job's spec (the aggregator needs it to refine).
    """

    TYPE: ClassVar[str] = "units-done"
    job_id: str = _f(job_id)
    units: tuple[str, ...] = _f(_list(unit_id, MAX_HELD), ())
    add: tuple[UnitRange, ...] = _f(_list(_record(UnitRange), MAX_UNITS_PER_MESSAGE), ())
    skip: tuple[str, ...] = _f(_list(unit_id, MAX_HELD), ())
    spec_wanted: bool = _f(_bool, False)


@dataclass(frozen=True)
class JobDone(Message):
    TYPE: ClassVar[str] = "job-done"
    job_id: str = _f(job_id)
    certificate: str = _f(_str(4096))


@dataclass(frozen=True)
class JobFailed(Message):
    """The aggregator could not merge or write the certificate (deterministic: fail)."""

    TYPE: ClassVar[str] = "job-failed"
    job_id: str = _f(job_id)
    error: str = _f(_str(MAX_ERROR_CHARS))


@dataclass(frozen=True)
class DoneReply(Message):
    """Coordinator's answer to units-done / job-done / job-failed: the job's state, how
    many reported units changed nothing (already done, or the job stopped), the ids the
    job does not have, and — with ``complete``, or when asked — the spec."""

    TYPE: ClassVar[str] = "done-reply"
    job_id: str = _f(job_id)
    state: str = _f(state)
    ignored: int = _f(count, 0)
    unknown: tuple[str, ...] = _f(_list(unit_id, MAX_HELD), ())
    complete: bool = _f(_bool, False)
    spec: str | None = _f(_opt(_str(MAX_SPEC_BYTES)), None)


@dataclass(frozen=True)
class Ack(Message):
    TYPE: ClassVar[str] = "ack"
    duplicate: bool = _f(_bool, False)


@dataclass(frozen=True)
class ErrorReply(Message):
    TYPE: ClassVar[str] = "error"
    error: str = _f(_str(MAX_ERROR_CHARS))


@dataclass(frozen=True)
class ResultUnit(Message):
    """One unit of a result part: its rows are the next ``rows`` of the part's table."""

    TYPE: ClassVar[str] = "result-unit"
    unit_id: str = _f(unit_id)
    lease_id: str = _f(lease_id)
    rows: int = _f(count)


@dataclass(frozen=True)
class ResultPart(Message):
    """``size`` bytes of the payload: one Arrow IPC stream holding the tables of
    ``units`` (one job) concatenated in order."""

    TYPE: ClassVar[str] = "result-part"
    job_id: str = _f(job_id)
    size: int = _f(_int(1, MAX_RESULT_BYTES))
    units: tuple[ResultUnit, ...] = _f(_list(_record(ResultUnit), MAX_UNITS_PER_MESSAGE))


@dataclass(frozen=True)
class ResultHeader(Message):
    """The JSON attachment of a result message: its payload is the parts' IPC streams
    back to back."""

    TYPE: ClassVar[str] = "result"
    worker_id: str = _f(worker_id)
    parts: tuple[ResultPart, ...] = _f(_list(_record(ResultPart), MAX_UNITS_PER_MESSAGE))


@dataclass(frozen=True)
class ResultAck(Message):
    """The aggregator persisted the message's results (``duplicates`` of them were
    already there and dropped): only now may the worker forget them."""

    TYPE: ClassVar[str] = "result-ack"
    persisted: int = _f(count, 0)
    duplicates: int = _f(count, 0)


@dataclass(frozen=True)
class Holding(Message):
    """What one worker holds of a job: ``units`` leased, the first few of them listed."""

    TYPE: ClassVar[str] = "holding"
    worker_id: str = _f(worker_id)
    units: int = _f(count, 0)
    listed: tuple[str, ...] = _f(_list(unit_id, MAX_HELD_LISTED), ())


@dataclass(frozen=True)
class FailedAttempt(Message):
    """An attempt that ended badly (raised, lease expired, worker lost); ``final`` when it
    failed the unit for good (and so the job)."""

    TYPE: ClassVar[str] = "failed-attempt"
    unit_id: str = _f(unit_id)
    error: str = _f(_str(MAX_ERROR_CHARS))
    attempts: int = _f(count, 0)
    failures: int = _f(count, 0)
    final: bool = _f(_bool, False)


@dataclass(frozen=True)
class Progress(Message):
    """A job's progress event on ``events/<job_id>`` (docs/service.md §3.3, schema 2).

    Published on every state change and at most every 0.25 s while units complete.
    ``seq`` numbers one coordinator's events for a job (a gap means events were
    dropped, which they may be: status is the truth); ``ts`` is the coordinator's wall
    clock (s since the epoch); ``workers`` the workers connected to the coordinator.
    Schema 2 adds ``requeued`` (the job row's counter), ``holdings`` (at most
    :data:`MAX_HOLDERS` workers, :data:`MAX_HELD_LISTED` units each; ``holders_more``
    workers not listed), ``failed_units`` (the last :data:`MAX_FAILED_LISTED` failed
    attempts since the coordinator started) and ``spec`` (the job's TOML, in some
    events only). A schema-1 event decodes with those ``None``.
    """

    TYPE: ClassVar[str] = "progress"
    job_id: str = _f(job_id)
    state: str = _f(state)
    name: str = _f(_str(256), "")
    reason: str | None = _f(_opt(_str(MAX_ERROR_CHARS)), None)
    units_total: int = _f(count, 0)
    units_queued: int = _f(count, 0)
    units_leased: int = _f(count, 0)
    units_done: int = _f(count, 0)
    units_failed: int = _f(count, 0)
    units_canceled: int = _f(count, 0)
    units_skipped: int = _f(count, 0)
    samples_total: int = _f(count, 0)
    samples_done: int = _f(count, 0)
    workers: int = _f(count, 0)
    seq: int = _f(count, 0)
    ts: float = _f(_float(0, 1e12), 0.0)
    schema: int = _f(_int(1, PROGRESS_SCHEMA), PROGRESS_SCHEMA)
    requeued: int | None = _f(_opt(count), None)
    holdings: tuple[Holding, ...] | None = _f(_opt(_list(_record(Holding), MAX_HOLDERS)), None)
    holders_more: int = _f(count, 0)
    failed_units: tuple[FailedAttempt, ...] | None = _f(
        _opt(_list(_record(FailedAttempt), MAX_FAILED_LISTED)), None
    )
    spec: str | None = _f(_opt(_str(MAX_SPEC_BYTES)), None)

    def __post_init__(self) -> None:
        if self.schema < 2 and (
            self.requeued is not None
            or self.holdings is not None
            or self.failed_units is not None
            or self.spec is not None
            or self.holders_more
        ):
            _fail("schema", "1 has no requeued, holdings, failed_units nor spec (schema 2 has)")


@dataclass(frozen=True)
class CellCount(Message):
    """Samples persisted and failures in one cell × fidelity × controller. ``cell`` is
    the root cell's flat index, ``cell_id`` the cell's path (``c003.2`` once refined)."""

    TYPE: ClassVar[str] = "cell-count"
    cell: int = _f(_int(0, 1 << 31))
    cell_id: str = _f(_str(128, re.compile(r"^c[0-9]{3,}(\.[0-9]+)*$"), "a cell id (c003.2)"))
    fidelity: str = _f(_str(16, re.compile(r"^[a-z][a-z0-9_]*$"), "a fidelity"))
    controller: str = _f(_str(32, re.compile(r"^[A-Za-z][A-Za-z0-9_.-]*$"), "a controller"))
    n: int = _f(count, 0)
    failures: int = _f(count, 0)

    def __post_init__(self) -> None:
        if self.failures > self.n:
            _fail("failures", f"{self.failures} failures in {self.n} samples")


@dataclass(frozen=True)
class CellsProgress(Message):
    """The aggregator's per-cell progress on ``events/<job_id>/cells`` (docs/service.md
    §3.4): cumulative counts of the cells whose results were persisted since its last
    event, then a few others in turn (so a dashboard that starts late fills its map);
    at most every 0.5 s per job. ``aggregator`` and ``seq`` number one aggregator
    process's events for the job."""

    TYPE: ClassVar[str] = "cells"
    job_id: str = _f(job_id)
    cells: tuple[CellCount, ...] = _f(_list(_record(CellCount), MAX_CELLS_PER_EVENT), ())
    cells_known: int = _f(count, 0)
    aggregator: str = _f(_str(16, re.compile(r"^[0-9a-f]{1,16}$"), "an aggregator id"), "0")
    seq: int = _f(count, 0)
    ts: float = _f(_float(0, 1e12), 0.0)
    schema: int = _f(_int(1, CELLS_SCHEMA), CELLS_SCHEMA)


def _from_obj(cls: type[T], obj: Any, prefix: str = "") -> T:
    if not isinstance(obj, dict):
        _fail(prefix.rstrip(".") or "message", f"expected a JSON object, got {type(obj).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    envelope = set() if prefix else {"v", "type"}
    unknown = sorted(set(obj) - set(fields) - envelope)
    if unknown:
        _fail(prefix + unknown[0], f"unknown field (allowed: {', '.join(fields) or 'none'})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in obj:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                _fail(prefix + name, "missing")
            continue
        kwargs[name] = f.metadata["check"](prefix + name, obj[name])
    return cls(**kwargs)


def _reject_constant(token: str) -> Any:
    raise ValueError(f"{token} is not valid JSON")


def _load(data: bytes | bytearray | memoryview, max_bytes: int) -> dict[str, Any]:
    if len(data) > max_bytes:
        _fail("message", f"{len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        obj = json.loads(bytes(data).decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        _fail("message", f"not JSON ({str(exc)[:80]})")
    if not isinstance(obj, dict):
        _fail("message", f"expected a JSON object, got {type(obj).__name__}")
    v = obj.get("v")
    if isinstance(v, bool) or not isinstance(v, int):
        _fail("v", f"missing or not an integer (this daemon speaks version {VERSION})")
    if v != VERSION:
        _fail("v", f"unsupported version {v} (this daemon speaks version {VERSION})")
    if not isinstance(obj.get("type"), str):
        _fail("type", "missing or not a string")
    return obj


def decode(
    data: bytes | bytearray | memoryview, cls: type[T], *, max_bytes: int = MAX_CONTROL_BYTES
) -> T:
    """Parse and validate one message of a known kind; raises :class:`MessageError`."""
    return decode_any(data, (cls,), max_bytes=max_bytes)  # type: ignore[return-value]


def decode_any(
    data: bytes | bytearray | memoryview,
    classes: tuple[type[Message], ...],
    *,
    max_bytes: int = MAX_CONTROL_BYTES,
) -> Message:
    """Parse a message that may be any of ``classes`` (chosen by its ``type``)."""
    obj = _load(data, max_bytes)
    by_type = {c.TYPE: c for c in classes}
    cls = by_type.get(obj["type"])
    if cls is None:
        _fail("type", f"{obj['type'][:40]!r} not accepted here (expected {', '.join(by_type)})")
    return _from_obj(cls, obj)


def decode_reply(data: bytes, cls: type[T]) -> T:
    """Parse a reply; an error reply from the peer becomes a :class:`MessageError`."""
    obj = _load(data, MAX_CONTROL_BYTES)
    if obj["type"] == ErrorReply.TYPE:
        err = _from_obj(ErrorReply, obj)
        raise TransportError(f"peer rejected the request: {err.error}")
    return decode(data, cls)


def error_bytes(exc: BaseException | str) -> bytes:
    """The error reply for a rejected message (text capped to the wire limit)."""
    text = str(exc)
    return ErrorReply(error=text[:MAX_ERROR_CHARS]).to_bytes()


def encode_table(table: pa.Table) -> bytes:
    """Serialise a result table as one uncompressed Arrow IPC stream.

    Uncompressed on purpose: decoding is then zero-copy (0.04 ms per 1024-row unit)
    where LZ4 costs the aggregator, the one sink of every worker, 0.3 ms per unit to
    save 2.8x on the wire (measured); 274 kB per 1024 samples is not what limits a
    deployment.
    """
    import pyarrow as pa

    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


def encode_tables(tables: list[pa.Table]) -> bytes:
    """Tables of one schema as one Arrow IPC stream of one record batch: a batch per
    table would carry its own metadata (1-2 kB) and cost the aggregator a decode each."""
    import pyarrow as pa

    one = tables[0] if len(tables) == 1 else pa.concat_tables(tables)
    return encode_table(one.combine_chunks())  # a single chunk is not copied


def decode_table(data: bytes | memoryview, *, max_bytes: int = MAX_RESULT_BYTES) -> pa.Table:
    """Read an Arrow IPC stream back; anything else raises :class:`MessageError`.

    ``max_bytes`` bounds both the payload and what it decodes into: a compressed
    stream is measured (:func:`~bpicert.services.ipc.decoded_size`) before a byte of it
    is decompressed, so a small payload cannot make the receiver allocate gigabytes.
    The decoded table is validated in full (offsets, lengths, UTF-8; ~10 % of a decode).
    """
    import struct

    import pyarrow as pa

    from bpicert.services.ipc import decoded_size

    if len(data) > max_bytes:
        _fail("result", f"{len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        size = decoded_size(data)
        if size > max_bytes:
            _fail("result", f"decodes into {size} bytes, over the limit of {max_bytes}")
        with pa.ipc.open_stream(pa.py_buffer(data)) as reader:
            table = reader.read_all()
        # the reader checks the framing, not that offsets stay inside their buffers: a
        # damaged stream could otherwise hand on a table whose reads leave its memory
        table.validate(full=True)
        return table
    except (pa.ArrowException, OSError, ValueError, struct.error, IndexError) as exc:
        _fail("result", f"not an Arrow IPC stream ({str(exc)[:80]})")
    raise AssertionError("unreachable")


_SLUG = re.compile(r"[^a-z0-9_-]+")


def make_job_id(name: str, sha256: str, rand_hex: str) -> str:
    """``<slug of name>-<8 hex of spec sha256>-<6 random hex>``."""
    slug = _SLUG.sub("-", name.lower()).strip("-_")[:47] or "job"
    if not slug[0].isalnum():
        slug = "j" + slug[:46]
    return f"{slug}-{sha256[:8]}-{rand_hex[:6]}"
