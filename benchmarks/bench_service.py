"""The service at scale, on the embedded cluster of real processes on 127.0.0.1.

- **Units/s by job size**: jobs of one-sample LFM units (20-min horizon, ``chunk = 1``)
  of 10³, 10⁴, 10⁵ and 10⁶ units (``--sizes`` chooses others) on a warm 2-worker cluster, timed
  from submit to done, with the CPU each daemon spent per unit (from /proc) and the
  same units computed in process as the one-core baseline (jobs of up to 10⁴ units are run
  three times, the best counts: they last a second or so). Target: within 25 % of each
  other and ≥ 500 units/s. During the biggest job, ``status`` and ``cancel`` (of a
  second job queued behind it) are timed: their round trip and the whole command.
- **Efficiency**: a CPU-bound 50,000-sample saturated LFM job, ``bpicert run --workers
  2`` against ``bpicert run --in-process``, end to end and job time (the summary
  line), alternating after a warm-up of each, with the CPU time of all their processes;
  and the job alone on a warm cluster against this process computing it, which is what
  the service costs per unit without the one-off start-up; and the machine's own ceiling,
  the same units split between two independent processes. Target ≥ 85 % of two cores.
- **Start-up**: ``bpicert run`` from the command to the first lease and to the first
  result acknowledged (from the daemons' logs, ``--logs``), a small job, 3 runs.
- **Lease rate**: 64 threads requesting one-unit leases straight from the coordinator.

``python -m benchmarks service [--sizes 1e3,1e4,1e5]`` (default 1e3,1e4,1e5,1e6; the
10⁶-unit job takes about 18 minutes on 2 cores). Every figure is measured in this run.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

DEFAULT_SIZES = (1_000, 10_000, 100_000, 1_000_000)

TINY_JOB = """
name = "bench-tiny-{tag}"
seed = {seed}
fidelity = ["lfm"]
controller = ["bpi"]

[scenario]
horizon = "20 min"

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}

[regions]
rop = {cells}

[certify]
samples_per_cell = {per_cell}
chunk = 1

[lmi]
notions = []
"""

CPU_JOB = """
name = "bench-cpu"
seed = 7
fidelity = ["lfm"]
controller = ["bpi", "pi"]

[gains]
saturate = true

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}

[regions]
rop = 2
delay = 2

[certify]
samples_per_cell = {n}
chunk = 512

[lmi]
notions = []
"""


def _tiny(units: int, tag: str, seed: int = 11) -> str:
    cells = 10 if units <= 10_000 else 100
    return TINY_JOB.format(tag=tag, seed=seed, cells=cells, per_cell=units // cells)


def _cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except OSError:
        return float("nan")


def _child_pids(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(d.name))
            except (OSError, ValueError, IndexError):
                continue
    return kids


class _Cluster:
    """An embedded cluster, connected and warmed up (imports and JIT in every worker)."""

    def __init__(self, stack: contextlib.ExitStack, workers: int) -> None:
        from bpicert.services import client
        from bpicert.services.cluster import LocalCluster
        from bpicert.services.config import Settings, open_session

        tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="bpicert-bench-"))
        self.cluster = stack.enter_context(LocalCluster(workers=workers, work_dir=Path(tmp)))
        settings = Settings(connect=(self.cluster.endpoint,))
        self.session = stack.enter_context(open_session(settings, max_wait=20))
        self.keys = settings.keys
        client.wait_service(self.session, self.keys.service_token("coordinator"))
        self.run(_tiny(2_000, "warm", seed=1))

    def submit(self, text: str):
        from bpicert.services import client

        return client.submit(self.session, self.keys, text)

    def wait(self, job_id: str, during=None):
        """Wait for the job: its final progress event ends the wait at once (status is
        polled once a second as the fallback, ``during()`` between polls)."""
        from bpicert.services import client

        finished = threading.Event()

        def on_event(sample) -> None:
            if json.loads(sample.payload.to_bytes()).get("state") in client.FINAL_STATES:
                finished.set()

        sub = self.session.declare_subscriber(self.keys.events(job_id), on_event)
        try:
            while True:
                self.cluster.check()
                (job,) = client.status(self.session, self.keys, job_id)
                if job.state in client.FINAL_STATES:
                    return job
                if during is not None:
                    during()
                finished.wait(1.0)
        finally:
            sub.undeclare()

    def run(self, text: str, during=None):
        t0 = time.perf_counter()
        reply = self.submit(text)
        job = self.wait(reply.job_id, during)
        if job.state != "done":
            raise RuntimeError(f"bench job {job.state}: {job.reason}")
        return job, time.perf_counter() - t0

    def cpu(self) -> dict[str, float]:
        """CPU seconds of each daemon; the pool's include its servants' (its children,
        where the workers' units are computed)."""
        out = {name: _cpu_seconds(p.pid) for name, p in self.cluster.procs.items()}
        if "pool" in self.cluster.procs:
            out["pool"] += sum(map(_cpu_seconds, _child_pids(self.cluster.procs["pool"].pid)))
        return out


def _in_process_rate(units: int) -> float:
    """One-sample units computed in this process, one core: units/s (JIT warm)."""
    from bpicert.shared.mc.spec import parse_spec
    from bpicert.shared.mc.work import compute_unit, plan_units

    spec = parse_spec(_tiny(units, "local"))
    ids = [u.unit_id for u in plan_units(spec)]
    compute_unit(spec, ids[0])
    t0 = time.perf_counter()
    for uid in ids:
        compute_unit(spec, uid)
    return len(ids) / (time.perf_counter() - t0)


class _OperatorProbe:
    """status of the running job and cancel of a queued one, timed, during a big job."""

    def __init__(self, cluster: _Cluster, job_id: str) -> None:
        self.c = cluster
        self.job_id = job_id
        self.status_rtt: list[float] = []
        self.last = 0.0
        self.victim = cluster.submit(_tiny(1_000, "victim", seed=5)).job_id
        self.cancel: dict[str, float] = {}

    def __call__(self) -> None:
        from bpicert.services import client

        now = time.monotonic()
        if now - self.last < 2.0:
            return
        self.last = now
        t0 = time.perf_counter()
        client.status(self.c.session, self.c.keys, self.job_id)
        self.status_rtt.append(time.perf_counter() - t0)
        if not self.cancel and len(self.status_rtt) >= 3:
            self._cancel_and_cli()

    def _cancel_and_cli(self) -> None:
        from bpicert.services import client

        for attempt in ("first", "again"):
            t0 = time.perf_counter()
            reply = client.cancel(self.c.session, self.c.keys, self.victim)
            self.cancel[f"cancel ({attempt}) round trip"] = time.perf_counter() - t0
            assert reply.state == "canceled" and reply.changed == (attempt == "first")
        exe = str(Path(sys.executable).with_name("bpicert"))
        conn = ["--connect", self.c.cluster.endpoint]
        for name, args in (("status", [self.job_id]), ("cancel", [self.victim])):
            t0 = time.perf_counter()
            res = subprocess.run([exe, name, *args, *conn], capture_output=True, text=True)
            self.cancel[f"bpicert {name} command"] = time.perf_counter() - t0
            assert res.returncode == 0, res.stderr

    def report(self) -> str:
        if not self.status_rtt:
            return "  (job too short to probe status/cancel under load)"
        rtt = sorted(self.status_rtt)
        out = [
            f"  status round trip under load: median {statistics.median(rtt) * 1e3:.1f} ms, "
            f"max {rtt[-1] * 1e3:.1f} ms over {len(rtt)} ({'<' if rtt[-1] < 1 else '>='} 1 s)"
        ]
        out += [f"  {k}: {v * 1e3:.0f} ms" for k, v in self.cancel.items()]
        return "\n".join(out)


def units_per_second(sizes: tuple[int, ...]) -> None:
    print(
        "one-sample LFM units (20-min horizon, chunk = 1), warm 2-worker cluster, submit to done:",
        flush=True,
    )
    local = _in_process_rate(min(sizes[0], 2_000))
    print(f"  in process, one core: {local:7.0f} units/s (the compute alone)", flush=True)
    rates = {}
    with contextlib.ExitStack() as stack:
        c = _Cluster(stack, workers=2)
        for units in sizes:
            probe = None
            if units == max(sizes) and units >= 100_000:
                reply = c.submit(_tiny(units, f"n{units}"))
                probe = _OperatorProbe(c, reply.job_id)
                before, t0 = c.cpu(), time.perf_counter()
                job = c.wait(reply.job_id, during=probe)
                elapsed = time.perf_counter() - t0
                after = c.cpu()
            else:
                # a job of a second or so is at the mercy of the machine's other load:
                # small ones are run three times and the best counts (as in every bench)
                runs = []
                for k in range(3 if units <= 10_000 else 1):
                    before = c.cpu()
                    job, elapsed = c.run(_tiny(units, f"n{units}r{k}", seed=11 + k))
                    runs.append((elapsed, job, before, c.cpu()))
                elapsed, job, before, after = min(runs, key=lambda r: r[0])
            rates[units] = job.units_done / elapsed
            per_unit = {k: (after[k] - before[k]) / job.units_done * 1e6 for k in after}
            # the workers' units are computed in the pool's servants
            workers = sum(v for k, v in per_unit.items() if k.startswith("worker") or k == "pool")
            load = os.getloadavg()[0]
            print(
                f"  {units:>9,} units: {elapsed:8.1f} s, {rates[units]:6.0f} units/s "
                f"(cpu per unit: coordinator {per_unit['coordinator']:.0f} us, aggregator "
                f"{per_unit['aggregator']:.0f} us, router {per_unit['router']:.0f} us, "
                f"workers {workers:.0f} us of which their servants' computing "
                f"{per_unit.get('pool', 0):.0f} us; load {load:.1f})",
                flush=True,
            )
            if probe is not None:
                print(probe.report(), flush=True)
    lo, hi = min(rates.values()), max(rates.values())
    print(
        f"  spread {hi / lo - 1:.0%} (target within 25 %), slowest {lo:.0f} units/s "
        f"(target >= 500), {lo / (2 * local):.0%} of two cores of in-process compute",
        flush=True,
    )


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


#: the line `bpicert run` prints once the job is submitted (or starts in process), and
#: its summary line at the end: the job time is the time between the two
_JOB_LINE = re.compile(r"^(in process: )?job \S+: \d+ units, \d+ samples$")
_SUMMARY = re.compile(r": done, \d+/\d+ units, \d+ samples in ([\d.]+) s$")


def _bpicert_run(job: Path, out: Path, *args: str) -> tuple[float, float, float]:
    """Wall time of ``bpicert run``, its job time and the CPU time of the command and
    every process it started (they are all waited for).

    The job time is what the summary line reports (job line to summary line), timed
    here from the two lines' arrival on the pipe: the line's 0.1 s would round a 4 s job
    by up to 1.2 %, more than the differences measured."""
    exe = str(Path(sys.executable).with_name("bpicert"))
    cpu0, t0 = _children_cpu(), time.perf_counter()
    proc = subprocess.Popen(
        [exe, "run", str(job), "--out", str(out), *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    lines, started, job_s = [], float("nan"), float("nan")
    for line in proc.stderr:
        now = time.perf_counter()
        lines.append(line)
        if _JOB_LINE.match(line.rstrip("\n")):
            started = now
        elif _SUMMARY.search(line.rstrip("\n")):
            job_s = now - started
    proc.wait()
    wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    if proc.returncode != 0 or job_s != job_s:
        raise RuntimeError("".join(lines)[-2000:])
    return wall, job_s, cpu


def efficiency(n_samples: int = 50_000, repeat: int = 3) -> None:
    per_cell = n_samples // 8  # 4 cells x 2 controllers
    with tempfile.TemporaryDirectory(prefix="bpicert-bench-") as tmp:
        job = Path(tmp) / "cpu.toml"
        job.write_text(CPU_JOB.format(n=per_cell))
        out = Path(tmp) / "cert"
        runs: dict[str, list[tuple[float, float, float]]] = {"in-process": [], "2 workers": []}
        modes = {"in-process": ["--in-process"], "2 workers": ["--workers", "2"]}
        for args in modes.values():  # warm-up: the JIT cache, the OS file cache
            _bpicert_run(job, out, *args)
        for _ in range(repeat):
            for name, args in modes.items():
                runs[name].append(_bpicert_run(job, out, *args))
    print(
        f"CPU-bound job: {n_samples:,} saturated LFM samples (4 cells x 2 controllers, "
        "chunks of 512), bpicert run, best of "
        f"{repeat} alternating runs after a warm-up of each:",
        flush=True,
    )
    best = {k: tuple(min(r[i] for r in v) for i in range(3)) for k, v in runs.items()}
    for name, (wall, jt, cpu) in best.items():
        print(
            f"  {name:>10}: {wall:6.2f} s end to end, job {jt:6.2f} s, {cpu:6.2f} s of CPU "
            "(all its processes)",
            flush=True,
        )
    (w1, j1, c1), (w2, j2, c2) = best["in-process"], best["2 workers"]
    print(
        f"  efficiency of 2 workers: {w1 / (2 * w2):.0%} end to end, {j1 / (2 * j2):.0%} of "
        f"job time (target >= 85 % of two cores); the cluster's CPU is {c2 / c1:.2f}x the "
        f"in-process run's (independent of other load; load {os.getloadavg()[0]:.1f})",
        flush=True,
    )


_HALF = """
import sys, time
from bpicert.shared.mc.pipeline import compute_unit, parse_spec, plan_units
spec = parse_spec(open(sys.argv[1]).read())
units = [u.unit_id for u in plan_units(spec)]
part, of, start = int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
compute_unit(spec, units[0])
time.sleep(max(0.0, start - time.time()))
t0 = time.perf_counter()
for u in units[part::of]:
    compute_unit(spec, u)
print(time.perf_counter() - t0)
"""


def two_core_ceiling(n_samples: int = 50_000, repeat: int = 2) -> None:
    """What this machine's two cores give two independent processes: the job's units
    computed by one warm process alone, then split between two warm processes started
    together (no service at all). Above this no 2-worker figure can go."""
    with tempfile.TemporaryDirectory(prefix="bpicert-bench-") as tmp:
        job = Path(tmp) / "cpu.toml"
        job.write_text(CPU_JOB.format(n=n_samples // 8))
        alone_s, pair_s = [], []
        for _ in range(repeat):

            def halves(of: int) -> list[float]:
                start = time.time() + 3.0  # after both have imported and warmed up
                argv = [sys.executable, "-c", _HALF, str(job)]
                procs = [
                    subprocess.Popen([*argv, str(k), str(of), str(start)], stdout=subprocess.PIPE)
                    for k in range(of)
                ]
                return [float(p.communicate()[0]) for p in procs]

            alone_s += halves(1)
            pair_s.append(max(halves(2)))  # the pair is done when its slower one is
    print(
        f"  this machine's ceiling: the units in one warm process {min(alone_s):.2f} s, "
        f"split between two started together {min(pair_s):.2f} s -> "
        f"{min(alone_s) / (2 * min(pair_s)):.0%} of two cores (best of {repeat} each; load "
        f"{os.getloadavg()[0]:.1f})",
        flush=True,
    )


def efficiency_warm(n_samples: int = 50_000, repeat: int = 2) -> None:
    """The same job's time on a warm 2-worker cluster (daemons up, kernels loaded;
    submit to done) against this process computing it (kernels loaded; every unit,
    the merge and the certificate): what the service costs per unit, without the
    one-off start-up of five processes (the start-up figure has that)."""
    from bpicert.shared.mc.pipeline import (
        compute_unit,
        merge_units,
        parse_spec,
        plan_units,
        write_certificate,
    )

    text = CPU_JOB.format(n=n_samples // 8)
    spec = parse_spec(text)
    units = [u.unit_id for u in plan_units(spec)]
    compute_unit(spec, units[0])  # the kernels, as the warm workers have them

    def local() -> float:
        with tempfile.TemporaryDirectory(prefix="bpicert-bench-") as tmp:
            t0 = time.perf_counter()
            cert = merge_units(spec, {u: compute_unit(spec, u) for u in units})
            write_certificate(cert, Path(tmp) / "c", job_id="local")
            return time.perf_counter() - t0

    times: dict[str, list[float]] = {"in process": [], "2 workers": []}
    with contextlib.ExitStack() as stack:
        c = _Cluster(stack, workers=2)
        c.run(text)  # this job's kernels and imports in every worker
        for _ in range(repeat):
            times["in process"].append(local())
            times["2 workers"].append(c.run(text)[1])
    t1, t2 = min(times["in process"]), min(times["2 workers"])
    print(
        f"  warm, the job alone: in process {t1:.2f} s, 2 workers {t2:.2f} s (submit to "
        f"done) -> {t1 / (2 * t2):.0%} of two cores (target >= 85 %; load "
        f"{os.getloadavg()[0]:.1f})",
        flush=True,
    )


def startup(repeat: int = 3) -> None:
    smoke = Path(__file__).resolve().parent.parent / "jobs" / "smoke.toml"
    leases, results = [], []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory(prefix="bpicert-bench-") as tmp:
            logs = Path(tmp) / "logs"
            exe = str(Path(sys.executable).with_name("bpicert"))
            t0 = time.time()
            argv = [exe, "run", str(smoke), "--workers", "2", "--out", f"{tmp}/c"]
            res = subprocess.run([*argv, "--logs", str(logs)], capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(res.stderr[-2000:])
            leases.append(_first(logs / "coordinator.log", "units-leased") - t0)
            acked = [_first(p, "results-acked") for p in logs.glob("worker-*.log")]
            results.append(min(a for a in acked if a == a) - t0)
    print(
        f"start-up of bpicert run (smoke job, 2 workers): first lease {min(leases):.2f} s best, "
        f"{statistics.median(leases):.2f} s median (target <= 1.5 s); first result "
        f"acknowledged {min(results):.2f} s best",
        flush=True,
    )


def _first(log: Path, event: str) -> float:
    for line in log.read_text().splitlines():
        if f'"{event}"' in line:
            return float(json.loads(line)["ts"])
    return float("nan")


def lease_rate(n_leases: int = 6400, threads: int = 64) -> None:
    from bpicert.services import messages as m
    from bpicert.services.rpc import request

    with contextlib.ExitStack() as stack:
        from bpicert.services import client
        from bpicert.services.cluster import LocalCluster
        from bpicert.services.config import Settings, open_session

        tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="bpicert-bench-"))
        cluster = stack.enter_context(LocalCluster(workers=0, work_dir=Path(tmp)))
        settings = Settings(connect=(cluster.endpoint,))
        session = stack.enter_context(open_session(settings, max_wait=20))
        keys = settings.keys
        client.wait_service(session, keys.service_token("coordinator"))
        client.submit(session, keys, _tiny(100_000, "lease"))
        lat: list[float] = []
        lock = threading.Lock()
        per = n_leases // threads

        def lease_loop(i: int) -> None:
            msg = m.Lease(worker_id=f"bench-{i}", max_units=1)
            mine = []
            for _ in range(per):
                t = time.perf_counter()
                reply = request(session, keys.lease, msg, m.LeaseReply, timeout=10)
                mine.append(time.perf_counter() - t)
                assert len(reply.leases) == 1
            with lock:
                lat.extend(mine)

        lease_loop(-1)  # warm-up: first queries after connect
        lat.clear()
        pool = [threading.Thread(target=lease_loop, args=(i,)) for i in range(threads)]
        t0 = time.perf_counter()
        for t in pool:
            t.start()
        for t in pool:
            t.join()
        elapsed = time.perf_counter() - t0
    lat.sort()
    print(
        f"coordinator lease rate: {len(lat) / elapsed:6.0f} leases/s, {threads} concurrent "
        f"requesters, round trip p50 {statistics.median(lat) * 1e3:.1f} ms, p99 "
        f"{lat[int(0.99 * len(lat))] * 1e3:.1f} ms",
        flush=True,
    )


def _sizes() -> tuple[int, ...]:
    text = os.environ.get("BPICERT_BENCH_SIZES", "")
    if not text:
        return DEFAULT_SIZES
    return tuple(int(float(s)) for s in text.split(","))


def main() -> None:
    startup()
    efficiency()
    efficiency_warm()
    two_core_ceiling()
    lease_rate()
    units_per_second(_sizes())


if __name__ == "__main__":
    main()
