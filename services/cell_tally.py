"""The aggregator's per-cell progress: samples persisted and failures per cell × fidelity ×
controller of each open job, and the bounded events that publish them (docs/service.md
§3.4).

Only the aggregator knows failures before the merge, so it counts them as it persists
results: a constant amount of work per result (the unit's id names its cell, fidelity and
controller; its ``passed`` column gives the failures). An event carries the cumulative
counts of the cells changed since the job's last event — at most one every
:data:`EVERY_S` per job — and :data:`REFRESH` further cells in turn, so a dashboard that
starts mid-job fills its map; while nothing changes, a refresh-only event every
:data:`IDLE_S`. What one event costs is bounded by the cells changed since the last one
(themselves bounded by the results persisted) plus :data:`REFRESH`, never by the job.

No Zenoh here: the aggregator publishes what :meth:`CellTally.due` returns. Thread-safe
(the serving thread counts and publishes, the notifier drops closed jobs).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from bpicert.services import messages as m

__all__ = ["CellTally", "EVERY_S", "IDLE_S", "REFRESH"]

#: the most often one job's cells are published, and how often while nothing changes
EVERY_S = 0.5
IDLE_S = 2.0
#: unchanged cells repeated per event, in turn
REFRESH = 64

Key = tuple[str, str, str]  # (cell_id, fidelity, controller)


@dataclass
class _Job:
    counts: dict[Key, list[int]] = field(default_factory=dict)  # key -> [cell, n, failures]
    order: list[Key] = field(default_factory=list)
    dirty: dict[Key, None] = field(default_factory=dict)  # insertion-ordered set
    cursor: int = 0
    last: float = float("-inf")
    seq: int = 0
    closing: bool = False


def _key(unit_id: str) -> tuple[Key, int] | None:
    """A simulation unit's (cell id, fidelity, controller) and root cell index, from its id
    (``sim/<cell_id>/<fidelity>/<controller>/<chunk>``); None for anything else."""
    parts = unit_id.split("/")
    if len(parts) != 5 or parts[0] != "sim" or not parts[1].startswith("c"):
        return None
    root = parts[1][1:].split(".", 1)[0]
    if not root.isdigit():
        return None
    return (parts[1], parts[2], parts[3]), int(root)


class CellTally:
    """Per-cell counts of the open jobs of one aggregator process."""

    def __init__(self, ident: str) -> None:
        self.ident = ident
        self.jobs: dict[str, _Job] = {}
        self.lock = threading.Lock()

    def add(
        self, job_id: str, units: Iterable[tuple[str, int]], passed: Any, fresh: set[str]
    ) -> None:
        """Count the results of the ``fresh`` ones of ``units`` — (unit id, rows), whose
        rows follow one another in ``passed`` (the table's ``passed`` column as a numpy
        bool array, or None for a table without one: LMI batches)."""
        if passed is None or not fresh:
            return
        with self.lock:
            job = self.jobs.setdefault(job_id, _Job())
            at = 0
            for unit_id, rows in units:
                lo, at = at, at + rows
                found = _key(unit_id) if unit_id in fresh else None
                if found is None:
                    continue
                key, root = found
                c = job.counts.get(key)
                if c is None:
                    c = job.counts[key] = [root, 0, 0]
                    job.order.append(key)
                c[1] += rows
                c[2] += rows - int(passed[lo:at].sum())
                job.dirty[key] = None

    def drop(self, job_id: str) -> None:
        """The job is closed: its last changes go out with the next :meth:`due`, then
        it is forgotten."""
        with self.lock:
            job = self.jobs.get(job_id)
            if job is not None:
                job.closing = True

    def due(self, now: float, wall: float) -> Iterator[m.CellsProgress]:
        """The events due at monotonic time ``now`` (``wall``: the clock they carry)."""
        with self.lock:
            out = []
            for job_id, job in list(self.jobs.items()):
                if job.closing:
                    if job.dirty:
                        out.append(self._event(job_id, job, now, wall))
                    del self.jobs[job_id]
                    continue
                wait = EVERY_S if job.dirty else IDLE_S
                if not job.order or now - job.last < wait:
                    continue
                out.append(self._event(job_id, job, now, wall))
        yield from out

    def _event(self, job_id: str, job: _Job, now: float, wall: float) -> m.CellsProgress:
        keys: list[Key] = []
        budget = m.MAX_CELLS_PER_EVENT - REFRESH
        while job.dirty and len(keys) < budget:
            key = next(iter(job.dirty))
            del job.dirty[key]
            keys.append(key)
        chosen = set(keys)
        for _ in range(min(REFRESH, len(job.order))):
            key = job.order[job.cursor % len(job.order)]
            job.cursor = (job.cursor + 1) % len(job.order)
            if key not in chosen:
                chosen.add(key)
                keys.append(key)
        job.last = now
        job.seq += 1
        cells = []
        for key in keys:
            root, n, k = job.counts[key]
            cells.append(
                m.CellCount(
                    cell=root, cell_id=key[0], fidelity=key[1], controller=key[2], n=n, failures=k
                )
            )
        return m.CellsProgress(
            job_id=job_id,
            cells=tuple(cells),
            cells_known=len(job.order),
            aggregator=self.ident,
            seq=job.seq,
            ts=wall,
        )
