"""A job's progress for a person: a bar on a terminal, a plain line every 10 s in a log.

:class:`ProgressDisplay` takes status snapshots (from the coordinator, or from an
in-process run) and shows them on stderr: a rich bar when stderr is a terminal, else
one plain line every ``interval`` seconds — units done/total, samples/s, ETA, workers
connected — so a CI log is never silent for long. In both modes it warns when no
worker has been connected for ``no_worker_s`` seconds (the bar alone would only show a
rising ETA), and it ends with one summary line
``<job>: <state>, N/M units, S samples in T s``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import IO, TYPE_CHECKING, Any

from bpicert.services import messages as m

if TYPE_CHECKING:
    import zenoh

    from bpicert.services.keys import Keys

__all__ = ["ProgressDisplay", "follow_job", "summary_line"]


def summary_line(job: m.JobStatus, seconds: float) -> str:
    # a refined job skips the units its decisions made moot: they count as finished
    skipped = f" ({job.units_skipped} skipped)" if job.units_skipped else ""
    return (
        f"{job.job_id}: {job.state}, {job.units_done}/{job.units_total} units{skipped}, "
        f"{job.samples_done} samples in {seconds:.1f} s"
    )


def _duration(seconds: float) -> str:
    if seconds < 100:
        return f"{seconds:.0f} s"
    if seconds < 6000:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class ProgressDisplay:
    """Shows one job's progress on ``stream`` (stderr by default)."""

    def __init__(
        self,
        label: str,
        *,
        stream: IO[str] | None = None,
        interval: float = 10.0,
        no_worker_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
        terminal: bool | None = None,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.terminal = self.stream.isatty() if terminal is None else terminal
        self.interval = interval
        self.no_worker_s = no_worker_s
        self.clock = clock
        self.t0 = clock()
        self.last_line = self.t0
        self.workers_seen = self.t0  # a fresh job has had no time to find its workers
        self.warned = False
        self.label = label
        self._bar: Any = None
        self._task: Any = None
        if self.terminal:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            console = Console(file=self.stream, force_terminal=True)
            self._bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn(
                    "units · {task.fields[rate]} samples/s · ETA {task.fields[eta]}"
                    " · {task.fields[workers]} worker(s)"
                ),
                TimeElapsedColumn(),
                console=console,
                transient=False,
            )
            self._bar.start()
            self._task = self._bar.add_task(label, total=None, rate="–", eta="–", workers="–")

    def _say(self, text: str) -> None:
        if self._bar is not None:
            self._bar.console.print(text, highlight=False, markup=False, soft_wrap=True)
        else:
            print(text, file=self.stream, flush=True)

    def update(self, job: m.JobStatus, workers: int) -> None:
        now = self.clock()
        elapsed = max(now - self.t0, 1e-6)
        rate = job.samples_done / elapsed
        finished = job.units_done + job.units_skipped
        left = job.units_total - finished
        eta = "–"
        if left <= 0:
            eta = "0 s"
        elif finished:
            eta = _duration(elapsed * left / finished)
        if workers > 0:
            self.workers_seen, self.warned = now, False
        elif not self.warned and now - self.workers_seen >= self.no_worker_s:
            self.warned = True
            self._say(
                f"warning: {self.label}: no worker connected for "
                f"{now - self.workers_seen:.0f} s; the job waits for one"
            )
        if self._bar is not None:
            self._bar.update(
                self._task,
                total=job.units_total,
                completed=finished,
                rate=f"{rate:,.0f}",
                eta=eta,
                workers=workers,
                description=f"{job.name} [{job.state}]",
            )
        elif now - self.last_line >= self.interval:
            self.last_line = now
            pct = 100.0 * finished / job.units_total if job.units_total else 0.0
            self._say(
                f"{self.label}: {job.state}, {finished}/{job.units_total} units ({pct:.1f} %), "
                f"{rate:,.0f} samples/s, ETA {eta}, {workers} worker(s) connected"
            )

    def close(self, job: m.JobStatus | None = None) -> None:
        """Stop the bar; with the final status, print the summary line."""
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
        if job is not None:
            print(summary_line(job, self.clock() - self.t0), file=self.stream, flush=True)


def follow_job(
    session: zenoh.Session,
    keys: Keys,
    job_id: str,
    *,
    check: Callable[[], None] = lambda: None,
    timeout: float | None = None,
) -> m.JobStatus:
    """Wait for the job, showing its progress on stderr; returns the final status."""
    from bpicert.services.client import wait_job

    display = ProgressDisplay(job_id)
    job = None
    try:
        job = wait_job(
            session, keys, job_id, on_update=display.update, check=check, timeout=timeout
        )
    finally:
        display.close(job)
    return job
