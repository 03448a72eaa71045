"""Run every benchmark module (``python -m benchmarks [NAME ...] [--sizes N,N,...]``).

Each ``benchmarks/bench_<name>.py`` defines ``main() -> None`` that prints its figures,
always as a ratio to a baseline measured in the same run (never a timed assertion).
``--sizes`` chooses the job sizes (units) of the service's units/s figure, e.g.
``--sizes 1e3,1e4,1e5`` (default 1e3,1e4,1e5,1e6: the 1e6 job takes about 18 minutes).
"""

from __future__ import annotations

import importlib
import platform
import sys
import time
from pathlib import Path


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def main(argv: list[str]) -> int:
    import os

    here = Path(__file__).parent
    argv = list(argv)
    if "--sizes" in argv:
        i = argv.index("--sizes")
        os.environ["BPICERT_BENCH_SIZES"] = argv[i + 1]
        del argv[i : i + 2]
    names = argv or sorted(p.stem[len("bench_") :] for p in here.glob("bench_*.py"))
    print(f"# bpicert benchmarks — {_machine()} — {time.strftime('%Y-%m-%d %H:%M')}")
    for name in names:
        print(f"\n## {name}", flush=True)
        module = importlib.import_module(f"benchmarks.bench_{name}")
        module.main()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
