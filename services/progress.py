"""A rich progress bar for one job: units done, samples/s and ETA."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from bpicert.services import messages as m
from bpicert.services.client import wait_job
from bpicert.services.keys import Keys

if TYPE_CHECKING:
    import zenoh

__all__ = ["follow_job"]


def follow_job(
    session: zenoh.Session,
    keys: Keys,
    job_id: str,
    *,
    check: Callable[[], None] = lambda: None,
    timeout: float | None = None,
) -> m.JobStatus:
    """Wait for the job with a progress bar on stderr; returns the final status."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True, force_terminal=None if sys.stderr.isatty() else False)
    t0 = time.monotonic()
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("units · {task.fields[rate]} samples/s · ETA {task.fields[eta]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
        disable=not console.is_terminal,
    ) as bar:
        task = bar.add_task(job_id, total=None, rate="–", eta="–")

        def update(job: m.JobStatus) -> None:
            elapsed = max(time.monotonic() - t0, 1e-6)
            rate = job.samples_done / elapsed
            left = job.samples_total - job.samples_done
            if job.units_done and job.units_total:
                frac = job.units_done / job.units_total
                eta_s = elapsed * (1 - frac) / frac
                eta = f"{eta_s:.0f} s"
            else:
                eta = "–"
            if left <= 0:
                eta = "0 s"
            bar.update(
                task,
                total=job.units_total,
                completed=job.units_done,
                rate=f"{rate:,.0f}",
                eta=eta,
                description=f"{job.name} [{job.state}]",
            )

        job = wait_job(session, keys, job_id, on_update=update, check=check, timeout=timeout)
    if not console.is_terminal:
        elapsed = time.monotonic() - t0
        print(
            f"{job.job_id}: {job.state}, {job.units_done}/{job.units_total} units, "
            f"{job.samples_done} samples in {elapsed:.1f} s",
            file=sys.stderr,
        )
    return job
