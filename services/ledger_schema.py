"""What the ledger stores: its SQLite schema and the records its transitions return.

A job is a row with counters per unit state and a set of unit *ranges*; a unit gets a
row only when first leased (or skipped, or reported done before that); ended attempts
are appended to a log. docs/service.md §4.1 explains why, :mod:`bpicert.services.
ledger` how the rows change.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from bpicert.services.states import JobState
from bpicert.shared.errors import BpicertError

__all__ = [
    "SCHEMA",
    "LedgerError",
    "RangePlan",
    "Granted",
    "Requeued",
    "Completion",
    "JobRow",
    "JOB_COLUMNS",
    "MAX_UNITS",
    "check_range",
    "sub_range",
    "split_id",
]

#: a unit id is its range's prefix and its index: the trailing digits (none: index 0 of a
#: one-unit range whose id is the prefix itself, id width 0)
_ID = re.compile(r"^(.*\D)(\d+)$")


def split_id(unit_id: str) -> tuple[str, int, int]:
    """(prefix, index, id width) of a unit id: ``sim/c003/lfm/bpi/k07`` is index 7 of
    prefix ``sim/c003/lfm/bpi/k`` (width 2); ``sim/c003.2/lfm/bpi/s1:144-176`` index 176
    of ``…/s1:144-`` (width 3); an id without trailing digits is its own prefix (width 0)."""
    m = _ID.match(unit_id)
    if m is None:
        return unit_id, 0, 0
    return m.group(1), int(m.group(2)), len(m.group(2))

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    job_id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL UNIQUE,
    name TEXT NOT NULL,
    spec_text TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    state TEXT NOT NULL,
    reason TEXT,
    certificate TEXT,
    max_attempts INTEGER NOT NULL,
    created REAL NOT NULL,
    finished REAL,
    n_total INTEGER NOT NULL DEFAULT 0,
    n_queued INTEGER NOT NULL DEFAULT 0,
    n_fresh INTEGER NOT NULL DEFAULT 0,
    n_leased INTEGER NOT NULL DEFAULT 0,
    n_done INTEGER NOT NULL DEFAULT 0,
    n_failed INTEGER NOT NULL DEFAULT 0,
    n_canceled INTEGER NOT NULL DEFAULT 0,
    n_skipped INTEGER NOT NULL DEFAULT 0,
    n_requeued INTEGER NOT NULL DEFAULT 0,
    samples_total INTEGER NOT NULL DEFAULT 0,
    samples_done INTEGER NOT NULL DEFAULT 0,
    n_ranges INTEGER NOT NULL DEFAULT 0,
    cursor INTEGER NOT NULL DEFAULT 0,
    n_rows INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_ready ON jobs (seq) WHERE state = 'running' AND n_queued > 0;
CREATE INDEX IF NOT EXISTS jobs_open ON jobs (seq) WHERE state IN ('running', 'merging');
CREATE TABLE IF NOT EXISTS ranges (
    job_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    kind TEXT NOT NULL,
    id_prefix TEXT NOT NULL,
    id_width INTEGER NOT NULL,
    first INTEGER NOT NULL,
    count INTEGER NOT NULL,
    samples INTEGER NOT NULL,
    per_unit INTEGER NOT NULL,
    next INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (job_id, seq)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS ranges_id ON ranges (job_id, id_prefix, first);
CREATE TABLE IF NOT EXISTS units (
    job_id TEXT NOT NULL,
    unit_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    n_samples INTEGER NOT NULL,
    state TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    failures INTEGER NOT NULL DEFAULT 0,
    lease_id TEXT,
    worker_id TEXT,
    deadline REAL,
    leased_at REAL,
    last_error TEXT,
    PRIMARY KEY (job_id, unit_id)
) WITHOUT ROWID;
-- only the few rows being waited for are indexed besides the primary key: the queue of
-- re-queued units and the live leases (the leased set is also scanned, in time
-- proportional to the leases outstanding, for a lost worker, a stopped job, a restart)
CREATE INDEX IF NOT EXISTS units_queued ON units (job_id, seq) WHERE state = 'queued';
CREATE INDEX IF NOT EXISTS units_lease ON units (lease_id) WHERE state = 'leased';
CREATE INDEX IF NOT EXISTS units_deadline ON units (deadline) WHERE state = 'leased';
-- one row per ended attempt, appended (a live lease is its unit's row)
CREATE TABLE IF NOT EXISTS attempts (
    lease_id TEXT NOT NULL,
    job_id TEXT NOT NULL,
    unit_id TEXT NOT NULL,
    worker_id TEXT NOT NULL,
    started REAL NOT NULL,
    ended REAL NOT NULL,
    outcome TEXT NOT NULL,
    error TEXT
);
"""


class LedgerError(BpicertError):
    """A transition that does not apply (unknown job, unknown unit...)."""


@dataclass(frozen=True)
class RangePlan:
    """Units ``first .. first+count-1`` with ids ``f"{id_prefix}{k:0{id_width}d}"``.

    ``samples`` are spread in order, ``per_unit`` to a unit (the last ones may hold
    fewer; LMI batches hold none): unit ``k`` has
    ``clamp(samples - (k - first)·per_unit, 0, per_unit)``.
    """

    kind: str
    id_prefix: str
    id_width: int
    count: int
    samples: int
    per_unit: int
    first: int = 0

    def n_samples(self, k: int) -> int:
        return max(0, min(self.per_unit, self.samples - (k - self.first) * self.per_unit))

    def unit_id(self, k: int) -> str:
        if not self.id_width:
            return self.id_prefix
        return f"{self.id_prefix}{k:0{self.id_width}d}"

    @classmethod
    def of_unit(cls, kind: str, unit_id: str, samples: int) -> RangePlan:
        """A one-unit range holding ``unit_id`` (a unit planned on its own, as a refined
        job's are: their ids name a cell and a span of its samples, not an index)."""
        prefix, k, width = split_id(unit_id)
        return cls(kind, prefix, width, 1, samples, samples, k)

    @classmethod
    def of_group(cls, group: Any) -> RangePlan:
        """From a :class:`~bpicert.shared.mc.work.UnitGroup`."""
        return cls(
            group.kind, group.id_prefix, group.id_width, group.count, group.n_samples,
            group.per_unit,
        )  # fmt: skip


@dataclass(frozen=True)
class Granted:
    lease_id: str
    job_id: str
    unit_id: str
    n_samples: int
    deadline: float


@dataclass(frozen=True)
class Requeued:
    job_id: str
    unit_id: str
    why: str
    job_failed: bool


@dataclass(frozen=True)
class Completion:
    """What :meth:`Ledger.units_done` did: the job's state afterwards, the reported units
    that changed nothing (already done, skipped, or the job stopped), ids the job does not
    have, and whether the job now waits for its certificate."""

    state: str
    ignored: tuple[str, ...] = ()
    unknown: tuple[str, ...] = ()
    added: int = 0
    skipped: int = 0

    @property
    def complete(self) -> bool:
        return self.state == JobState.MERGING


@dataclass(frozen=True)
class JobRow:
    job_id: str
    name: str
    state: str
    reason: str | None
    certificate: str | None
    created: float
    finished: float | None
    units_total: int
    units_queued: int
    units_leased: int
    units_done: int
    units_failed: int
    units_canceled: int
    units_skipped: int
    samples_total: int
    samples_done: int
    #: leases that ended with the unit back in the queue (expired, worker lost, raised,
    #: handed back, coordinator restart): every leased → queued move, counted with it
    requeued: int = 0


JOB_COLUMNS = (
    "job_id, name, state, reason, certificate, created, finished, n_total, n_queued,"
    " n_leased, n_done, n_failed, n_canceled, n_skipped, samples_total, samples_done,"
    " n_requeued"
)


#: the most units one job may have (its ranges can be planned bigger; refused at submit)
MAX_UNITS = 1 << 26


def check_range(r: RangePlan) -> None:
    if not r.id_prefix or r.id_prefix[-1].isdigit():
        raise LedgerError(f"units: id prefix {r.id_prefix!r} must not end in a digit")
    if r.id_width < 0 or r.count < 0 or r.first < 0 or r.per_unit < 0:
        raise LedgerError(f"units: bad range {r}")
    if r.id_width == 0 and (r.count, r.first) != (1, 0):
        raise LedgerError(f"units: a range of id width 0 is one unit, index 0 (got {r})")
    if not 0 <= r.samples <= r.count * r.per_unit:
        raise LedgerError(f"units: {r.samples} samples do not fit {r.count} x {r.per_unit}")


def sub_range(r: RangePlan, lo: int, hi: int) -> RangePlan:
    """Units ``lo .. hi-1`` of ``r``, with the samples they hold in ``r``."""
    samples = max(0, min(r.samples - (lo - r.first) * r.per_unit, (hi - lo) * r.per_unit))
    return RangePlan(r.kind, r.id_prefix, r.id_width, hi - lo, samples, r.per_unit, lo)
