"""`bpicert --help` start-up time against a bare `python -c pass` in the same run."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path


def _best(cmd: list[str], repeat: int = 7) -> tuple[float, float]:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        subprocess.run(cmd, capture_output=True, check=True)
        times.append(time.perf_counter() - start)
    return min(times), statistics.median(times)


def main() -> None:
    exe = str(Path(sys.executable).with_name("bpicert"))
    py_best, py_med = _best([sys.executable, "-c", "pass"])
    cli_best, cli_med = _best([exe, "--help"])
    print(f"python -c pass : {py_best * 1e3:7.1f} ms best, {py_med * 1e3:7.1f} ms median")
    print(
        f"bpicert --help : {cli_best * 1e3:7.1f} ms best, {cli_med * 1e3:7.1f} ms median "
        f"({cli_best / py_best:.1f}x bare interpreter start; target well under 1 s)"
    )
