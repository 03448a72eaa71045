"""Progress for a person: a plain line every 10 s when stderr is not a terminal, a
warning when no worker has been connected for 30 s (in both modes), one summary line."""

from __future__ import annotations

import io
import re

from bpicert.services import messages as m
from bpicert.services.progress import ProgressDisplay

JOB = "smoke-0123abcd-00ff00"


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _job(done: int, total: int = 100, state: str = "running") -> m.JobStatus:
    return m.JobStatus(
        job_id=JOB,
        name="smoke",
        state=state,
        units_total=total,
        units_done=done,
        units_queued=total - done,
        samples_total=10 * total,
        samples_done=10 * done,
    )


def test_plain_lines_every_ten_seconds_with_rate_eta_and_workers() -> None:
    clock, out = Clock(), io.StringIO()
    shown = ProgressDisplay(JOB, stream=out, clock=clock, terminal=False)
    lines = []
    for second in range(0, 41):
        clock.t = 100.0 + second
        shown.update(_job(done=second), workers=2)
        lines = out.getvalue().splitlines()
    # at 10, 20, 30 and 40 s; nothing in between
    assert len(lines) == 4, lines
    assert lines[1] == (
        f"{JOB}: running, 20/100 units (20.0 %), 10 samples/s, ETA 80 s, 2 worker(s) connected"
    )
    shown.close(_job(100, state="done"))
    last = out.getvalue().splitlines()[-1]
    assert re.fullmatch(rf"{JOB}: done, 100/100 units, 1000 samples in 40\.0 s", last), last


def test_a_warning_when_no_worker_has_been_connected_for_30_s() -> None:
    for terminal in (False, True):
        clock, out = Clock(), io.StringIO()
        shown = ProgressDisplay(JOB, stream=out, clock=clock, terminal=terminal, interval=1e9)
        workers = {s: 0 for s in range(0, 100)}
        workers |= {s: 1 for s in range(40, 50)}  # one connects for 10 s, then is gone
        for second, n in workers.items():
            clock.t = 100.0 + second
            shown.update(_job(done=0), workers=n)
        shown.close()
        warnings = [line for line in out.getvalue().splitlines() if "warning:" in line]
        # once after 30 s without a worker, once 30 s after the last one left (at 79 s)
        assert len(warnings) == 2, (terminal, out.getvalue())
        assert "no worker connected for 30 s" in warnings[0]
