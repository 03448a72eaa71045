"""What the dashboard knows about the cluster, independent of how it learnt it.

:class:`ClusterView` is plain state, updated on the asyncio loop's thread only, from the
normalised records :mod:`bpicert.services.web.feed` makes out of the wire messages
(:class:`JobUpdate`, worker presence). It keeps what a single snapshot cannot give:
samples/s and ETA (a sliding window over the samples done), the workers that left, a
short activity log, the per-cell counts merged from the aggregator's events (each
carries some cells), and — for a coordinator of progress schema 1, which does not
publish the re-queue counter — a lower bound on the units re-queued, from consecutive
status snapshots (docs/report.md §5):

    leased_after = leased_before + new_leases − results − returned
    ⇒ returned ≥ leased_before − leased_after − results,

since new leases are never negative (a late result for an already re-queued unit only
makes the bound smaller). Nothing here touches Zenoh.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

__all__ = ["JobUpdate", "FailedUnit", "CellProgress", "ClusterView", "FINAL"]

FINAL = ("done", "failed", "canceled")
#: samples/s is measured over this window
RATE_WINDOW_S = 30.0
LOG_LINES = 200


@dataclass(frozen=True)
class FailedUnit:
    unit_id: str
    error: str
    attempts: int | None = None
    failures: int | None = None
    final: bool | None = None


@dataclass(frozen=True)
class CellProgress:
    """Samples done in one cell × fidelity × controller of a running job."""

    cell: int
    fidelity: str
    controller: str
    n: int
    failures: int
    #: the cell's path (``c003.2`` once refined); empty means the root cell ``cell``
    cell_id: str = ""

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.cell_id or f"c{self.cell:03d}", self.fidelity, self.controller)


@dataclass(frozen=True)
class JobUpdate:
    """One job as one message described it; None where that message does not say."""

    job_id: str
    state: str
    units_total: int
    units_done: int
    samples_total: int
    samples_done: int
    name: str | None = None
    reason: str | None = None
    leased: int | None = None
    certificate: str | None = None
    created: float | None = None
    units_queued: int | None = None
    units_failed: int | None = None
    #: progress schema 2 (docs/service.md §3.3); None from a schema-1 coordinator
    requeued: int | None = None
    #: worker id -> (units it holds, the first few of them)
    holdings: dict[str, tuple[int, tuple[str, ...]]] | None = None
    holders_more: int = 0
    failed_units: tuple[FailedUnit, ...] | None = None
    spec: str | None = None


@dataclass
class _Job:
    job_id: str
    name: str = ""
    state: str = "running"
    reason: str | None = None
    units_total: int = 0
    units_done: int = 0
    samples_total: int = 0
    samples_done: int = 0
    leased: int | None = None
    units_queued: int | None = None
    units_failed: int | None = None
    certificate: str | None = None
    created: float | None = None
    first_seen: float = 0.0
    finished_at: float | None = None
    requeued: int | None = None
    requeued_min: int = 0
    holdings: dict[str, tuple[int, tuple[str, ...]]] | None = None
    holders_more: int = 0
    failed_units: tuple[FailedUnit, ...] | None = None
    #: (cell id, fidelity, controller) -> counts, from one aggregator process
    cells: dict[tuple[str, str, str], CellProgress] | None = None
    cells_from: str | None = None
    spec: Any = None
    history: deque[tuple[float, int]] = field(default_factory=lambda: deque(maxlen=512))
    last_status: tuple[int, int] | None = None  # (leased, units_done) of the last poll


@dataclass
class _Worker:
    worker_id: str
    since: float
    gone: float | None = None


class ClusterView:
    """The dashboard's model; :meth:`snapshot` is what ``/api/state`` returns."""

    def __init__(self, *, clock: Any = time.time) -> None:
        self.clock = clock
        self.jobs: dict[str, _Job] = {}
        self.workers: dict[str, _Worker] = {}
        self.services: dict[str, float] = {}
        self.log: deque[tuple[float, str]] = deque(maxlen=LOG_LINES)
        self.connected = False
        self.last_status: float | None = None
        self.status_error: str | None = None
        self.endpoint = ""
        self.namespace = ""

    # -- updates ---------------------------------------------------------------------------
    def _note(self, text: str, t: float | None = None) -> None:
        self.log.append((self.clock() if t is None else t, text))

    def apply(self, u: JobUpdate, *, from_status: bool) -> None:
        """Merge one job's record (a status poll's or a progress event's)."""
        now = self.clock()
        j = self.jobs.get(u.job_id)
        if j is None:
            j = self.jobs[u.job_id] = _Job(job_id=u.job_id, first_seen=now)
            self._note(
                f"job {u.job_id}: {u.state}, {u.units_total} units, {u.samples_total} samples"
            )
        elif j.state != u.state:
            self._note(
                f"job {u.job_id}: {j.state} → {u.state}" + (f" ({u.reason})" if u.reason else "")
            )
        if u.state in FINAL and j.finished_at is None:
            j.finished_at = now
        for name in (
            "state",
            "units_total",
            "units_done",
            "samples_total",
            "samples_done",
            "reason",
        ):
            setattr(j, name, getattr(u, name))
        for name in (
            "name",
            "leased",
            "certificate",
            "created",
            "units_queued",
            "units_failed",
            "requeued",
            "holdings",
            "failed_units",
        ):
            value = getattr(u, name)
            if value is not None:
                setattr(j, name, value)
        if u.holdings is not None:
            j.holders_more = u.holders_more
        if u.spec is not None and j.spec is None:
            j.spec = _parse_spec(u.spec)
        if not j.history or j.history[-1][1] != u.samples_done:
            j.history.append((now, u.samples_done))
        if from_status and u.leased is not None:
            if j.last_status is not None:
                leased0, done0 = j.last_status
                returned = leased0 - u.leased - (u.units_done - done0)
                if returned > 0:
                    j.requeued_min += returned
                    gone = [
                        w.worker_id for w in self.workers.values() if w.gone and now - w.gone < 30
                    ]
                    who = f" after worker {', '.join(gone)} left" if gone else ""
                    self._note(
                        f"job {u.job_id}: {returned} unit(s) back in the queue{who} "
                        f"(leased {leased0} → {u.leased}, done {done0} → {u.units_done})"
                    )
            j.last_status = (u.leased, u.units_done)

    def apply_cells(self, job_id: str, aggregator: str, cells: tuple[CellProgress, ...]) -> None:
        """Merge an aggregator's per-cell event: its counts are cumulative, so each cell's
        latest replaces what was known; a restarted aggregator (another id) recounted
        from its log, and its counts replace the old process's."""
        j = self.jobs.get(job_id)
        if j is None:  # before the job's first status answer or progress event
            j = self.jobs[job_id] = _Job(job_id=job_id, first_seen=self.clock())
        if j.cells is None or j.cells_from != aggregator:
            j.cells, j.cells_from = {}, aggregator
        for c in cells:
            j.cells[c.key] = c

    def worker_seen(self, worker_id: str) -> None:
        now = self.clock()
        w = self.workers.get(worker_id)
        if w is None or w.gone is not None:
            self.workers[worker_id] = _Worker(worker_id, since=now)
            self._note(f"worker {worker_id} connected")

    def worker_gone(self, worker_id: str) -> None:
        w = self.workers.get(worker_id)
        if w is not None and w.gone is None:
            w.gone = self.clock()
            self._note(f"worker {worker_id} gone (the coordinator re-queues what it held)")

    def service_seen(self, role: str, present: bool) -> None:
        if present and role not in self.services:
            self.services[role] = self.clock()
            self._note(f"{role} up")
        elif not present and role in self.services:
            del self.services[role]
            self._note(f"{role} gone")

    def status_ok(self, t: float | None = None) -> None:
        self.last_status = self.clock() if t is None else t
        self.status_error = None

    def status_failed(self, why: str) -> None:
        if self.status_error != why:
            self._note(f"status: {why}")
        self.status_error = why

    # -- derived -----------------------------------------------------------------------------
    @staticmethod
    def counts(j: _Job) -> dict[str, int]:
        """Units by state: queued / leased / done / failed (+ stopped for ended jobs)."""
        done = j.units_done
        failed = j.units_failed or 0
        leased = j.leased or 0
        if j.state in FINAL:
            leased = 0
        rest = max(0, j.units_total - done - leased - failed)
        if j.units_queued is not None and j.state not in FINAL:
            queued = j.units_queued
        else:
            queued = rest if j.state not in FINAL else 0
        out = {"queued": queued, "leased": leased, "done": done, "failed": failed}
        if j.state in FINAL and rest:
            out["stopped"] = rest
        return out

    def rate(self, j: _Job) -> float | None:
        """Samples per second: over the last :data:`RATE_WINDOW_S` while running (a stall
        shows as a falling rate), over the whole time seen once the job ended."""
        h = j.history
        if len(h) < 2:
            return None
        if j.state in FINAL:
            (t0, s0), (t1, s1) = h[0], h[-1]
            dt = t1 - t0
        else:
            now = self.clock()
            t0, s0 = h[0]
            for t, s in h:
                if t >= now - RATE_WINDOW_S:
                    break
                t0, s0 = t, s
            s1 = h[-1][1]
            dt = now - t0
        return (s1 - s0) / dt if dt > 0 else None

    def _cells(self, j: _Job) -> list[dict[str, Any]] | None:
        if j.cells is None or j.spec is None:
            return None
        from bpicert.shared.mc.envelope import PARAMETERS
        from bpicert.shared.mc.schema import fail_rate_bounds
        from bpicert.shared.mc.work import cells_of
        from bpicert.shared.report.summary import field_factor

        spec = j.spec
        bounds = {c.index: c.bounds for c in cells_of(spec)}
        out = []
        for c in sorted(j.cells.values(), key=lambda c: (c.fidelity, c.controller, c.key)):
            b = []
            for name, lo, hi in _cell_bounds(spec, c, bounds):
                f, _ = field_factor(name)
                b.append([lo / f, hi / f])
            # as the certificate will say: the cell's level sets its δ and its sample count,
            # and the bounds are one-sided at 1 − δ_cell (docs/statistics.md §3)
            level = _level(c.cell_id)
            lo, hi = fail_rate_bounds(c.failures, c.n, 1.0 - spec.delta_at(level))
            out.append(
                {
                    "cell": c.cell,
                    "cell_id": c.key[0],
                    "fidelity": c.fidelity,
                    "controller": c.controller,
                    "b": b,
                    "n": c.n,
                    "needed": spec.n_cert_at(level),
                    "n_required": spec.n_required_at(level),
                    "k": c.failures,
                    "lo": lo,
                    "hi": hi,
                    "epsilon": spec.certify.epsilon,
                    "axes": [PARAMETERS[a].name for a, _ in spec.regions],
                    "units": [field_factor(a)[1] for a, _ in spec.regions],
                }
            )
        return out

    def snapshot(self) -> dict[str, Any]:
        now = self.clock()
        jobs = []
        for j in sorted(self.jobs.values(), key=lambda j: j.created or j.first_seen, reverse=True):
            r = self.rate(j)
            remaining = max(0, j.samples_total - j.samples_done)
            eta = remaining / r if (r and r > 0 and j.state == "running") else None
            jobs.append(
                {
                    "job_id": j.job_id,
                    "name": j.name,
                    "state": j.state,
                    "reason": j.reason,
                    "units_total": j.units_total,
                    "samples_total": j.samples_total,
                    "samples_done": j.samples_done,
                    "counts": self.counts(j),
                    "samples_per_s": None if r is None or math.isnan(r) else r,
                    "eta_s": eta,
                    "requeued": j.requeued,
                    "requeued_at_least": j.requeued_min,
                    "holdings": None
                    if j.holdings is None
                    else {w: {"units": n, "listed": list(v)} for w, (n, v) in j.holdings.items()},
                    "holders_more": j.holders_more,
                    "failed_units": None
                    if j.failed_units is None
                    else [vars(f) for f in j.failed_units],
                    "cells": self._cells(j),
                    "certificate": j.certificate,
                    "created": j.created,
                }
            )
        holds: dict[str, list[str]] = {}
        for j in self.jobs.values():
            if j.state in FINAL:
                continue
            for w, (n, units) in (j.holdings or {}).items():
                mine = holds.setdefault(w, [])
                mine.extend(f"{j.job_id}:{u}" for u in units)
                if n > len(units):
                    mine.append(f"… {n - len(units)} more of {j.job_id}")
        workers = [
            {
                "worker_id": w.worker_id,
                "since": w.since,
                "gone": w.gone,
                "holds": holds.get(w.worker_id),
            }
            for w in sorted(self.workers.values(), key=lambda w: (w.gone is not None, w.since))
        ]
        return {
            "now": now,
            "endpoint": self.endpoint,
            "namespace": self.namespace,
            "connected": self.connected,
            "last_status": self.last_status,
            "status_error": self.status_error,
            "services": sorted(self.services),
            "jobs": jobs,
            "workers": workers,
            "workers_connected": sum(1 for w in self.workers.values() if w.gone is None),
            "log": [{"t": t, "text": s} for t, s in reversed(self.log)],
        }


def _level(cell_id: str) -> int:
    """A cell's refinement level from its id (0 for a root, or an id that is not one)."""
    from bpicert.shared.mc.envelope import parse_cell_id

    try:
        return len(parse_cell_id(cell_id)[1]) if cell_id else 0
    except ValueError:
        return 0


def _cell_bounds(spec: Any, c: CellProgress, roots: dict[int, Any]) -> Any:
    """A cell's bounds: a root cell's from the grid, a refined one's from the tree."""
    if "." not in c.cell_id:
        return roots.get(c.cell, ())
    from bpicert.shared.mc.sampling import tree_of

    try:
        return tree_of(spec).cell(c.cell_id).bounds
    except (KeyError, ValueError, IndexError):
        return ()


def _parse_spec(text: str) -> Any:
    from bpicert.shared.errors import BpicertError
    from bpicert.shared.mc.spec import parse_spec

    try:
        return parse_spec(text, source="<coordinator>")
    except BpicertError:
        return None
