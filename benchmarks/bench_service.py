"""End-to-end service throughput (1 vs 2 workers) and the coordinator's lease rate.

Both run on an embedded cluster of real processes on 127.0.0.1 (router, coordinator,
aggregator, workers), exactly as ``bpicert run`` starts it.

- Throughput: a CPU-bound LFM job written here, run with 1 and then 2 workers after a
  warm-up job (JIT compilation and imports happen in every worker process and are not
  part of steady-state throughput). Reported: samples/s each, and the scaling efficiency
  ``thr(2) / (2 · thr(1))`` (target ≥ 90 % on 2 cores).
- Lease rate: one process issues lease requests for trivial units straight to the
  coordinator from 16 concurrent threads (target ≥ 1000 leases/s, i.e. one coordinator
  feeds 1000 workers with 1 s units), with the round-trip latency percentiles.

While ``bpicert.shared.metrics`` (the real simulator metrics) is not available, the
throughput job uses a deterministic CPU-bound stand-in for the simulation inside the
real pipeline, and says so in its output.
"""

from __future__ import annotations

import importlib.util
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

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

BURN_ENV = "BPICERT_BENCH_BURN"


def _real_simulator() -> bool:
    return importlib.util.find_spec("bpicert.shared.metrics") is not None


def burn_compute(spec, unit_id):  # noqa: ANN001, ANN201
    """Worker compute for the throughput bench (used through ``--compute``)."""
    import numpy as np
    from bpicert.shared.mc import pipeline
    from bpicert.shared.mc import units as units_mod

    rounds = int(os.environ.get(BURN_ENV, "0"))
    if rounds:
        # stand-in for the simulation's CPU time: deterministic dense linear algebra
        def _sim(spec, fidelity, controller, params):  # noqa: ANN001, ANN202
            d = params["delay"]
            a = np.eye(64) + 1e-3 * np.arange(64 * 64).reshape(64, 64) / 4096
            for _ in range(rounds * d.shape[0]):
                a = np.linalg.qr(a)[0] @ a
            err = 0.015 * (1 + d / (2.0 if controller == "bpi" else 1.0))
            return {
                "status": np.zeros(d.shape[0], np.int8),
                "max_abs_err_rad": err,
                "settle_min": 20 * d,
                "overshoot": d / 10,
                "saturated_min": np.zeros(d.shape[0]),
            }

        units_mod.simulate_metrics = _sim
    return pipeline.compute_unit(spec, unit_id)


def _cluster(workers: int, work: Path):  # noqa: ANN202
    from bpicert.services.cluster import LocalCluster

    return LocalCluster(
        workers=workers, work_dir=work, compute="benchmarks.bench_service:burn_compute"
    )


def _count_workers(session, keys) -> int:  # noqa: ANN001
    return sum(
        r.ok is not None for r in session.liveliness().get(keys.worker_token("*"), timeout=1.0)
    )


def _run_job(session, keys, text: str, cluster) -> tuple[float, int]:  # noqa: ANN001
    from bpicert.services import client

    t0 = time.perf_counter()
    reply = client.submit(session, keys, text)
    job = client.wait_job(session, keys, reply.job_id, poll=0.05, check=cluster.check)
    elapsed = time.perf_counter() - t0
    if job.state != "done":
        raise RuntimeError(f"bench job {job.state}: {job.reason}")
    return elapsed, job.samples_total


def _throughput(workers: int, n: int, chunk: int) -> tuple[float, float, int]:
    from bpicert.services import client
    from bpicert.services.config import Settings, open_session

    with (
        tempfile.TemporaryDirectory(prefix="bpicert-bench-") as tmp,
        _cluster(workers, Path(tmp)) as cluster,
    ):
        settings = Settings(connect=(cluster.endpoint,))
        with open_session(settings, max_wait=20) as session:
            keys = settings.keys
            client.wait_service(session, keys.service_token("coordinator"), check=cluster.check)
            client.wait_service(session, keys.service_token("aggregator"), check=cluster.check)
            t0 = time.monotonic()
            while _count_workers(session, keys) < workers and time.monotonic() - t0 < 60:
                time.sleep(0.2)
            warm = CPU_JOB.format(tag="warm", seed=1, n=2 * workers, chunk=1)
            _run_job(session, keys, warm, cluster)
            elapsed, samples = _run_job(
                session, keys, CPU_JOB.format(tag="main", seed=2, n=n, chunk=chunk), cluster
            )
    return elapsed, samples / elapsed, samples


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
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]
    )
    real = _real_simulator()
    if real:
        n, chunk = 3072, 128
        os.environ.pop(BURN_ENV, None)
        print(f"throughput job: real LFM simulation, 4 cells x 2 controllers x {n} samples "
              f"in units of {chunk}")
    else:
        n, chunk = 64, 8
        os.environ[BURN_ENV] = "40"
        print(
            "throughput job: bpicert.shared.metrics not available -> CPU-bound stand-in "
            "simulation inside the real pipeline (64 units)"
        )
    sys.stdout.flush()
    t1, thr1, samples = _throughput(1, n, chunk)
    print(f"1 worker : {samples} samples in {t1:6.2f} s  -> {thr1:8.1f} samples/s", flush=True)
    t2, thr2, _ = _throughput(2, n, chunk)
    print(f"2 workers: {samples} samples in {t2:6.2f} s  -> {thr2:8.1f} samples/s", flush=True)
    eff = thr2 / (2 * thr1)
    print(f"scaling efficiency 1 -> 2 workers: {eff:6.1%}  (target >= 90 %)", flush=True)
    rate, p50, p99 = _lease_rate()
    print(
        f"coordinator lease rate: {rate:8.0f} leases/s, 16 concurrent requesters, "
        f"round trip p50 {p50:.2f} ms, p99 {p99:.2f} ms  (target >= 1000/s)",
        flush=True,
    )


if __name__ == "__main__":
    main()
