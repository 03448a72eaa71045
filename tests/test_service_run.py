"""``bpicert run``: the embedded cluster writes the certificate, and shuts everything down
— on success, on Ctrl-C, when one of its daemons dies, and when it is itself killed."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

SUMMARY = re.compile(
    r"^[a-z0-9_-]+-[0-9a-f]{8}-[0-9a-f]{6}: done, (\d+)/\1 units, \d+ samples in [\d.]+ s$"
)

# SIGINT as a terminal's Ctrl-C delivers it: a child of a process that ignores SIGINT (a
# pytest-xdist worker does) would inherit SIG_IGN, which Python then keeps
LAUNCH = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "from bpicert.services.cli import main; sys.exit(main(sys.argv[1:]))"
)
COMPUTE = "svc_test_compute:compute_unit"


def _children(pid: int) -> dict[int, str]:
    """Direct children of ``pid`` with their command lines (from /proc)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_gone(pids, timeout: float = 20.0) -> list[int]:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        left = [p for p in pids if _alive(p)]
        if not left:
            return []
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


class _Run:
    """``bpicert run`` as a child, its stderr read line by line as it comes (the job line
    is the sign that the submit was answered), its daemons' logs kept in ``logs``."""

    def __init__(self, procs, job_spec: Path, out: Path, logs: Path, *extra: str) -> None:
        # units long enough that the job is still running when the test acts on it: it
        # is stopped then, so this costs one unit's wait, not the job's
        env = {**procs.env, "BPICERT_TEST_UNIT_SLEEP": "2.0"}
        self.logs = logs
        argv = ["run", str(job_spec), "--out", str(out), "--compute", COMPUTE]
        self.proc = subprocess.Popen(
            [sys.executable, "-c", LAUNCH, *argv, "--logs", str(logs), *extra],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            stdin=subprocess.DEVNULL,
        )
        self.err: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)

    def events(self, daemon: str) -> list[dict]:
        try:
            text = (self.logs / f"{daemon}.log").read_text(errors="replace")
        except OSError:
            return []
        out = []
        for line in text.splitlines():
            try:
                event = json.loads(line)
            except ValueError:  # not an event, or the last line half written
                continue
            if isinstance(event, dict):
                out.append(event)
        return out

    def wait_under_way(self, timeout: float = 60.0) -> None:
        """Until the submit was answered (the run printed its job line) and a worker has
        computed a unit of the job."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            assert self.proc.poll() is None, "".join(self.err)
            submitted = any(ln.startswith("job ") and " units, " in ln for ln in self.err)
            if submitted and any(
                e.get("event") == "unit-computed"
                for w in ("worker-0", "worker-1")
                for e in self.events(w)
            ):
                return
            time.sleep(0.1)
        raise AssertionError("the job did not get under way: " + "".join(self.err))

    def finish(self, timeout: float) -> str:
        self.proc.wait(timeout)
        self._reader.join(10)
        return "".join(self.err)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(10)
        assert self.proc.stderr is not None
        self.proc.stderr.close()


def _wait_children(run: _Run, n: int, timeout: float = 30.0) -> dict[int, str]:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        kids = _children(run.proc.pid)
        if len(kids) >= n:
            return kids
        assert run.proc.poll() is None, "".join(run.err)
        time.sleep(0.1)
    raise AssertionError("the cluster did not start")


def test_run_writes_certificate_and_replaces_it(
    procs, tmp_path, job_spec, reference_certificate, identical_certificates
):
    out = tmp_path / "cert"
    for _ in range(2):  # the second run replaces the first certificate
        res = procs.run(
            "run", str(job_spec), "--workers", "2", "--out", str(out), "--compute", COMPUTE
        )
        assert res.returncode == 0, res.stderr[-2000:]
        lines = res.stdout.splitlines()
        assert lines[0] == str(out)
        assert " certified, " in lines[1] and " violated, " in lines[1]
        identical_certificates(out, reference_certificate)
        # the summary line; and no path printed that the run then deleted
        assert any(SUMMARY.match(line) for line in res.stderr.splitlines()), res.stderr
        assert ".bpicert-run" not in res.stderr
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "cert" and p.name != "logs"]
    assert leftovers == []


def test_in_process_run_writes_the_same_certificate(
    procs, tmp_path, job_spec, reference_certificate, identical_certificates
):
    """`bpicert run --in-process`: no cluster, the same certificate, the same summary."""
    out = tmp_path / "cert"
    res = procs.run("run", str(job_spec), "--in-process", "--out", str(out), "--compute", COMPUTE)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.splitlines()[0] == str(out)
    assert [line for line in res.stderr.splitlines() if SUMMARY.match(line)], res.stderr
    assert "cluster:" not in res.stderr
    identical_certificates(out, reference_certificate)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cert", "logs"]  # logs: the fixture's


@pytest.mark.parametrize("how", ["ctrl-c", "sigkill-run", "component-dies"])
def test_run_stops_everything(procs, tmp_path, job_spec, how):
    run = _Run(procs, job_spec, tmp_path / "cert", tmp_path / "run-logs", "--workers", "2")
    proc = run.proc
    try:
        kids = _wait_children(run, 6)  # pool, 2 workers, router, coordinator, aggregator
        run.wait_under_way()
        (pool,) = [p for p, cmd in kids.items() if " pool " in cmd]
        servants = _children(pool)
        assert len(servants) == 2  # one per worker, forked from the warm pool
        # a worker forwards its servant's Arrow bytes as they came: no pyarrow of its own
        for w in (p for p, cmd in kids.items() if " worker " in cmd):
            assert "pyarrow" not in Path(f"/proc/{w}/maps").read_text(), kids[w]
        kids.update(servants)
        if how == "ctrl-c":
            proc.send_signal(signal.SIGINT)
        elif how == "sigkill-run":
            proc.kill()
        else:
            (coord,) = [p for p, cmd in kids.items() if " coordinator " in cmd]
            os.kill(coord, signal.SIGKILL)
        err = run.finish(timeout=60)
        assert proc.returncode != 0
        if how == "ctrl-c":
            assert proc.returncode == 130
        if how == "component-dies":
            assert "coordinator exited with code -9" in err
            assert "Traceback" not in err
        assert _wait_gone(list(kids)) == [], "orphans left behind"
        assert not (tmp_path / "cert").exists()
    finally:
        run.close()
        for pid in _children(proc.pid):
            os.kill(pid, signal.SIGKILL)


def test_run_survives_its_pool_dying(
    procs, tmp_path, job_spec, reference_certificate, identical_certificates
):
    """The compute pool killed under way (its servants die with it): each worker's unit in
    flight is a failed attempt, re-queued; the workers compute the rest themselves; the
    certificate is the reference's."""
    out = tmp_path / "cert"
    run = _Run(procs, job_spec, out, tmp_path / "run-logs", "--workers", "2")
    try:
        kids = _wait_children(run, 6)
        run.wait_under_way()
        (pool,) = [p for p, cmd in kids.items() if " pool " in cmd]
        servants = _children(pool)
        os.kill(pool, signal.SIGKILL)
        assert _wait_gone([pool, *servants]) == []
        err = run.finish(timeout=180)
        assert run.proc.returncode == 0, err
        assert [line for line in err.splitlines() if SUMMARY.match(line)], err
        identical_certificates(out, reference_certificate)
        failed = [
            e
            for w in ("worker-0", "worker-1")
            for e in run.events(w)
            if e.get("event") == "unit-failed"
        ]
        assert failed and all("compute pool's process ended" in e["error"] for e in failed)
        assert len(failed) <= 2  # at most the unit each worker had in its servant
    finally:
        run.close()


def test_a_pool_that_refuses_to_fork_costs_no_attempt(
    procs, tmp_path, job_spec, reference_certificate, identical_certificates
):
    """A --compute target that starts a thread cannot be forked: the pool refuses, the
    workers compute themselves, no unit is charged a failure, the certificate is the
    reference's."""
    (tmp_path / "threaded_svc.py").write_text(
        "import threading, time\n"
        "threading.Thread(target=time.sleep, args=(600,), daemon=True).start()\n"
        "from svc_test_compute import compute_unit  # noqa: E402,F401\n"
    )
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), procs.env["PYTHONPATH"]])}
    out, logs = tmp_path / "cert", tmp_path / "run-logs"
    argv = ["run", str(job_spec), "--workers", "2", "--out", str(out), "--logs", str(logs)]
    res = procs.run(*argv, "--compute", "threaded_svc:compute_unit", env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    identical_certificates(out, reference_certificate)
    events = [json.loads(line) for line in (logs / "pool.log").read_text().splitlines()]
    assert [e["event"] for e in events] == ["pool-refused"]
    assert "1 Python thread" in events[0]["reason"]
    worker_events = [
        json.loads(line)["event"]
        for w in ("worker-0", "worker-1")
        for line in (logs / f"{w}.log").read_text().splitlines()
        if line.startswith("{")
    ]
    assert "unit-failed" not in worker_events
    assert "pool-gone" in worker_events


def test_single_worker_run_equals_in_process_pipeline(job_spec, reference_certificate):
    """The service adds nothing: `bpicert run --workers 1` == run_local in this process."""
    from bpicert.shared.mc.pipeline import load_spec, read_certificate, run_local, tables_equal

    local = run_local(load_spec(job_spec))
    assert tables_equal(local, read_certificate(reference_certificate))
