"""End-to-end service throughput (1 vs 2 workers) and the coordinator's lease rate.

Both run on an embedded cluster of real processes on 127.0.0.1 (router, coordinator,
aggregator, workers), exactly as ``bpicert run`` starts it.

- Throughput: a CPU-bound LFM job written here (64 units, 10-20 s for one worker) on a
  cluster with 1 worker and on one with 2, each after a warm-up job (JIT compilation and
  imports happen in every worker process and are not part of steady-state throughput),
  three times each, alternating 1, 2, 1, 2, ..., so that a slow spell of the shared host
  falls on both sides. Reported: every run's wall time, best samples/s, and the scaling
  efficiency ``thr(2) / (2 · thr(1))`` from the best runs (target ≥ 90 % on 2 cores) and
  from the medians.
- Lease rate: one process issues lease requests for trivial units straight to the
  coordinator from 16 concurrent threads (target ≥ 1000 leases/s, i.e. one coordinator
  feeds 1000 workers with 1 s units), with the round-trip latency percentiles.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

CPU_JOB = """
name = "bench-cpu-{tag}"
seed = {seed}
fidelity = ["lfm"]
controller = ["bpi", "pi"]

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}

[regions]
rop = 2
delay = 2

[certify]
samples_per_cell = {n}
chunk = {chunk}

[lmi]
notions = []
"""

LEASE_JOB = CPU_JOB.replace("rop = 2\ndelay = 2", "rop = 40\ndelay = 40")


def _cluster(workers: int, work: Path):
    from bpicert.services.cluster import LocalCluster

    return LocalCluster(workers=workers, work_dir=work)


def _count_workers(session, keys) -> int:
    return sum(
        r.ok is not None for r in session.liveliness().get(keys.worker_token("*"), timeout=1.0)
    )


def _run_job(session, keys, text: str, cluster) -> tuple[float, int]:
    """Submit and time until the job's final progress event (status polled only as a
    fallback, once a second, so the measurement adds no load of its own)."""
    import json

    from bpicert.services import client

    finished = threading.Event()

    def on_event(sample) -> None:
        if json.loads(sample.payload.to_bytes()).get("state") in client.FINAL_STATES:
            finished.set()

    sub = session.declare_subscriber(keys.events("*"), on_event)
    try:
        t0 = time.perf_counter()
        reply = client.submit(session, keys, text)
        while not finished.wait(1.0):
            cluster.check()
            if client.status(session, keys, reply.job_id)[0].state in client.FINAL_STATES:
                break
        elapsed = time.perf_counter() - t0
    finally:
        sub.undeclare()
    (job,) = client.status(session, keys, reply.job_id)
    if job.state != "done":
        raise RuntimeError(f"bench job {job.state}: {job.reason}")
    return elapsed, job.samples_total


class _WarmCluster:
    """An embedded cluster with ``workers`` workers, connected, warmed up, kept open."""

    def __init__(self, stack: contextlib.ExitStack, workers: int) -> None:
        from bpicert.services import client
        from bpicert.services.config import Settings, open_session

        tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="bpicert-bench-"))
        self.cluster = stack.enter_context(_cluster(workers, Path(tmp)))
        settings = Settings(connect=(self.cluster.endpoint,))
        self.session = stack.enter_context(open_session(settings, max_wait=20))
        self.keys = settings.keys
        for service in ("coordinator", "aggregator"):
            client.wait_service(
                self.session, self.keys.service_token(service), check=self.cluster.check
            )
        t0 = time.monotonic()
        while _count_workers(self.session, self.keys) < workers and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        warm = CPU_JOB.format(tag="warm", seed=1, n=2 * workers, chunk=1)
        self.run(warm)

    def run(self, text: str) -> tuple[float, int]:
        return _run_job(self.session, self.keys, text, self.cluster)


def _throughput(n: int, chunk: int, repeat: int = 3) -> tuple[dict[int, list[float]], int]:
    """Wall times of ``repeat`` runs of the same job on a warm 1-worker and a warm
    2-worker cluster, alternating, so that a slow spell of the shared host hits both.
    One cluster at a time: an idle cluster beside the measured one slowed a lone
    worker by 15 % (measured), which flattered the 2-worker side."""
    times: dict[int, list[float]] = {1: [], 2: []}
    samples = 0
    for i in range(repeat):
        for workers, ts in times.items():
            with contextlib.ExitStack() as stack:
                cluster = _WarmCluster(stack, workers)
                job = CPU_JOB.format(tag=f"main{i}", seed=2, n=n, chunk=chunk)
                elapsed, samples = cluster.run(job)
                ts.append(elapsed)
    return times, samples


def _lease_rate(n_leases: int = 4000, threads: int = 16) -> tuple[float, float, float]:
    from bpicert.services import client
    from bpicert.services import messages as m
    from bpicert.services.config import Settings, open_session
    from bpicert.services.rpc import request

    with (
        tempfile.TemporaryDirectory(prefix="bpicert-bench-") as tmp,
        _cluster(0, Path(tmp)) as cluster,
    ):
        settings = Settings(connect=(cluster.endpoint,))
        with open_session(settings, max_wait=20) as session:
            keys = settings.keys
            client.wait_service(session, keys.service_token("coordinator"), check=cluster.check)
            client.submit(session, keys, LEASE_JOB.format(tag="lease", seed=3, n=4, chunk=1))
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

            # warm-up: first queries after connect
            lease_loop(-1)
            lat.clear()
            pool = [threading.Thread(target=lease_loop, args=(i,)) for i in range(threads)]
            t0 = time.perf_counter()
            for t in pool:
                t.start()
            for t in pool:
                t.join()
            elapsed = time.perf_counter() - t0
    lat.sort()
    return len(lat) / elapsed, statistics.median(lat) * 1e3, lat[int(0.99 * len(lat))] * 1e3


def main() -> None:
    n, chunk = 8192, 1024  # 64 units: 10-20 s for one worker at 4000-8000 LFM samples/s
    print(
        f"throughput job: LFM simulation, 4 cells x 2 controllers x {n} samples "
        f"in units of {chunk}",
        flush=True,
    )
    # best of three runs each: other load on a shared machine only ever slows a run down
    times, samples = _throughput(n, chunk)
    best = {}
    for workers, ts in times.items():
        best[workers] = samples / min(ts)
        runs = ", ".join(f"{t:.2f} s" for t in ts)
        print(
            f"{workers} worker(s): {samples} samples in {runs} -> best "
            f"{best[workers]:8.1f} samples/s",
            flush=True,
        )
    eff = best[2] / (2 * best[1])
    median = statistics.median(times[1]) / (2 * statistics.median(times[2]))
    load = os.getloadavg()[0]
    print(
        f"scaling efficiency 1 -> 2 workers: {eff:6.1%} best, {median:6.1%} median  "
        f"(target >= 90 %; load average {load:.1f} on {os.cpu_count()} cores: other load "
        "lowers it)",
        flush=True,
    )
    rate, p50, p99 = _lease_rate()
    print(
        f"coordinator lease rate: {rate:8.0f} leases/s, 16 concurrent requesters, "
        f"round trip p50 {p50:.2f} ms, p99 {p99:.2f} ms  (target >= 1000/s)",
        flush=True,
    )


if __name__ == "__main__":
    main()
