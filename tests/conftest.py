"""Shared fixtures for the service tests: free ports, real daemon processes, and a
teardown that kills every child (SIGTERM, then SIGKILL) whatever the test did."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
LAUNCH = "import sys; from bpicert.services.cli import main; sys.exit(main(sys.argv[1:]))"

# The compute function the service tests give workers through the documented `--compute`
# extension point: the pipeline's own compute_unit, optionally slowed down (so faults can
# hit a unit mid-computation), poisoned for one unit id (raising, or killing its worker),
# or returning a table the merge cannot use (merge-failure test).
TEST_COMPUTE = """
import os, time
from bpicert.shared.mc import pipeline

def compute_unit(spec, unit_id):
    poison = os.environ.get("BPICERT_TEST_POISON", "")
    if poison and spec.name.startswith("poison") and unit_id == poison:
        raise RuntimeError(f"poisoned unit {unit_id} always raises")
    time.sleep(float(os.environ.get("BPICERT_TEST_UNIT_SLEEP", "0")))
    if poison and spec.name.startswith("crash") and unit_id == poison:
        os._exit(3)  # the unit kills its worker process
    if os.environ.get("BPICERT_TEST_BOGUS") and spec.name.startswith("bogus"):
        import pyarrow as pa
        return pa.table({"bogus": [1]})  # a valid Arrow table the merge cannot use
    return pipeline.compute_unit(spec, unit_id)
"""


@pytest.fixture(scope="session")
def compute_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory on the workers' PYTHONPATH holding the test compute module."""
    d = tmp_path_factory.mktemp("compute")
    (d / "svc_test_compute.py").write_text(textwrap.dedent(TEST_COMPUTE))
    return d


@pytest.fixture(scope="session")
def job_spec() -> Path:
    """The real pipeline's smoke job (seconds of LFM compute plus one LMI batch)."""
    return REPO / "jobs" / "smoke.toml"


class Procs:
    """Child processes of one test, each logging to its own file."""

    def __init__(self, root: Path, compute_dir: Path) -> None:
        self.root = root
        self.log_dir = root / "logs"
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.compute_dir = compute_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.all: list[subprocess.Popen[bytes]] = []
        self.env = dict(os.environ)
        self.env["PYTHONPATH"] = os.pathsep.join(
            [str(compute_dir), *filter(None, [os.environ.get("PYTHONPATH")])]
        )
        self.env.pop("BPICERT_PARENT_PID", None)

    def start(
        self, name: str, *args: str, env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        log = open(self.log_dir / f"{name}.log", "ab")
        p = subprocess.Popen(
            [sys.executable, "-c", LAUNCH, *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**self.env, **(env or {})},
            start_new_session=True,
        )
        log.close()
        self.procs[name] = p
        self.all.append(p)
        return p

    def run(
        self, *args: str, timeout: float = 240, env: dict[str, str] | None = None
    ) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-c", LAUNCH, *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            env={**self.env, **(env or {})},
            stdin=subprocess.DEVNULL,
        )

    def signal(self, name: str, sig: int) -> None:
        self.procs[name].send_signal(sig)

    def kill(self, name: str) -> None:
        p = self.procs[name]
        p.kill()
        p.wait(10)

    def events(self, name: str) -> list[dict]:
        out = []
        text = (self.log_dir / f"{name}.log").read_text(errors="replace")
        for line in text.splitlines():
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except ValueError:
                    pass
        return out

    def mark(self, name: str) -> int:
        """How many events ``name`` has logged so far: ``since=`` for :meth:`wait_event`."""
        return len(self.events(name))

    def wait_event(
        self,
        name: str,
        event: str,
        timeout: float = 60.0,
        *,
        since: int = 0,
        **match: object,
    ) -> dict:
        """The first ``event`` (with fields ``match``) that ``name`` logged after its first
        ``since`` events, polled every 0.1 s for at most ``timeout`` s."""
        return self.wait_any([name], event, timeout, since={name: since}, **match)

    def wait_any(
        self,
        names: list[str],
        event: str | tuple[str, ...],
        timeout: float = 60.0,
        *,
        since: dict[str, int] | None = None,
        **match: object,
    ) -> dict:
        """:meth:`wait_event` for whichever of ``names`` first logs ``event`` (or one of
        several); the event dict gets the logger's name under ``"_from"``."""
        since = since or {}
        wanted = (event,) if isinstance(event, str) else event
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            for name in names:
                for e in self.events(name)[since.get(name, 0) :]:
                    if e.get("event") in wanted and all(e.get(k) == v for k, v in match.items()):
                        return {**e, "_from": name}
            dead = [n for n in names if self.procs[n].poll() is not None]
            if len(dead) == len(names):
                n = dead[0]
                raise AssertionError(f"{n} exited ({self.procs[n].returncode}): {self.tail(n)}")
            time.sleep(0.1)
        tails = "\n".join(f"{n}: {self.tail(n)}" for n in names)
        raise AssertionError(f"{names}: no {event!r} within {timeout} s:\n{tails}")

    def leases(self, name: str = "coordinator") -> list[dict]:
        """Every lease the coordinator granted, one dict per unit (its log has one line
        per lease request): job_id, unit_id, lease_id, worker_id."""
        return [
            {"job_id": j, "unit_id": u, "lease_id": lid, "worker_id": e["worker_id"]}
            for e in self.events(name)
            if e.get("event") == "units-leased"
            for j, u, lid in e["units"]
        ]

    def acked(self, name: str) -> list[dict]:
        """Every result a worker had acknowledged: unit_id, lease_id."""
        return [
            {"unit_id": u, "lease_id": lid}
            for e in self.events(name)
            if e.get("event") == "results-acked"
            for u, lid in e["units"]
        ]

    def tail(self, name: str, n: int = 15) -> str:
        try:
            lines = (self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])

    def close(self) -> None:
        for p in self.all:
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGCONT)
                    p.terminate()
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 8
        for p in self.all:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


@pytest.fixture
def procs(tmp_path: Path, compute_dir: Path) -> Iterator[Procs]:
    pm = Procs(tmp_path, compute_dir)
    try:
        yield pm
    finally:
        pm.close()


@pytest.fixture
def port() -> int:
    from bpicert.services.cluster import free_port

    return free_port()


COMPUTE = "svc_test_compute:compute_unit"


class ServiceCluster:
    """Separate router, coordinator, aggregator and worker processes on one loopback port."""

    def __init__(self, procs: Procs, port: int) -> None:
        self.procs = procs
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.state = procs.root / "state"
        self.out = procs.root / "out"
        self._session = None

    def conn(self) -> list[str]:
        return ["--connect", self.endpoint]

    def router(self, name: str = "router") -> None:
        self.procs.start(name, "router", "--listen", self.endpoint)
        self.procs.wait_event(name, "ready")

    def coordinator(self, *extra: str, name: str = "coordinator", wait: bool = True) -> None:
        self.procs.start(name, "coordinator", *self.conn(), "--state", str(self.state), *extra)
        if wait:
            self.procs.wait_event(name, "ready")

    def aggregator(self, name: str = "aggregator", wait: bool = True) -> None:
        self.procs.start(name, "aggregator", *self.conn(), "--out", str(self.out))
        if wait:
            self.procs.wait_event(name, "ready")

    def worker(self, i: int, *extra: str, env: dict[str, str] | None = None) -> str:
        name = f"worker-{i}"
        self.procs.start(name, "worker", *self.conn(), "--compute", COMPUTE, *extra, env=env)
        return name

    @property
    def session(self):
        if self._session is None:
            from bpicert.services.config import Settings, open_session

            self._session = open_session(Settings(connect=(self.endpoint,)), max_wait=20)
        return self._session

    @property
    def keys(self):
        from bpicert.services.keys import Keys

        return Keys("default")

    def submit(self, spec: Path) -> str:
        from bpicert.services import client

        return client.submit(self.session, self.keys, spec.read_text(), source=str(spec)).job_id

    def status(self, job_id: str):
        from bpicert.services import client

        (job,) = client.status(self.session, self.keys, job_id, timeout=20)
        return job

    def wait(self, job_id: str, timeout: float = 180.0):
        from bpicert.services import client

        return client.wait_job(self.session, self.keys, job_id, timeout=timeout)

    def wait_until(self, job_id: str, pred, timeout: float = 60.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            try:
                job = self.status(job_id)
            except Exception:
                job = None
            if job is not None and pred(job):
                return job
            time.sleep(0.05)
        raise AssertionError(f"condition on {job_id} not reached within {timeout} s")

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None


@pytest.fixture
def cluster(procs: Procs, port: int) -> Iterator[ServiceCluster]:
    c = ServiceCluster(procs, port)
    try:
        yield c
    finally:
        c.close()


def standin_simulator(scale: float = 1.0, fail_above: float | None = None):
    """The analytic stand-in for ``simulate_metrics`` of the certificate, report and CLI
    tests: cheap and deterministic, so what they check is the writer, reader and report,
    not a simulator (the real ones go through the same code in test_mc_lfm.py).

    The tracking error grows linearly with the delay, twice as fast for PI as for BPI:
    ``0.015 (1 + d/k) scale`` rad with k = 2 min (BPI) or 1 min (PI); with
    ``fail_above`` a trajectory whose error exceeds it also reports a failed status.
    """
    import numpy as np

    def simulate_metrics(spec, fidelity, controller, params):
        d = params["delay"]
        n = d.shape[0]
        k = 2.0 if controller == "bpi" else 1.0
        err = 0.015 * (1 + d / k) * scale
        failed = err > fail_above if fail_above is not None else np.zeros(n, bool)
        return {
            "status": failed.astype(np.int8),
            "max_abs_err_rad": err,
            "settle_min": 20 * d,
            "overshoot": d / 10,
            "saturated_min": np.zeros(n),
        }

    return simulate_metrics


@pytest.fixture(scope="session")
def standin():
    """:func:`standin_simulator`, for the test modules."""
    return standin_simulator


def assert_identical_certificates(a: Path, b: Path) -> None:
    """Same files; job.toml byte for byte; every Parquet table equal in schema, metadata
    and values, except the job id in the metadata and the LMI solve-time columns."""
    import pyarrow.parquet as pq

    from bpicert.shared.mc.pipeline import TIMING_COLUMNS

    a, b = Path(a), Path(b)
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    assert (a / "job.toml").read_bytes() == (b / "job.toml").read_bytes()
    for f in sorted(a.glob("*.parquet")):
        ta, tb = pq.read_table(f), pq.read_table(b / f.name)
        meta_a, meta_b = dict(ta.schema.metadata), dict(tb.schema.metadata)
        assert meta_a.pop(b"bpicert.job_id") != meta_b.pop(b"bpicert.job_id")
        assert meta_a == meta_b, f.name
        drop = [c for c in TIMING_COLUMNS if c in ta.column_names]
        ta = ta.drop_columns(drop).replace_schema_metadata(None)
        tb = tb.drop_columns(drop).replace_schema_metadata(None)
        assert ta.equals(tb), f.name


@pytest.fixture(scope="session")
def identical_certificates():
    """:func:`assert_identical_certificates`, for the test modules."""
    return assert_identical_certificates


@pytest.fixture(scope="session")
def reference_certificate(
    tmp_path_factory: pytest.TempPathFactory, compute_dir: Path, job_spec: Path
) -> Path:
    """The job's certificate from ``bpicert run --workers 1`` (the identity reference)."""
    root = tmp_path_factory.mktemp("reference")
    pm = Procs(root, compute_dir)
    try:
        out = root / "cert"
        res = pm.run(
            "run", str(job_spec), "--workers", "1", "--out", str(out), "--compute", COMPUTE
        )
        assert res.returncode == 0, res.stderr[-3000:]
        assert res.stdout.splitlines()[0] == str(out)
        return out
    finally:
        pm.close()


# ---------------------------------------------------------------------------------------------
# a real browser: Debian's headless Chromium driven by Playwright (no browser download here)

#: the flags that work on a machine with no network beyond loopback (background services
#: would otherwise keep dialling out and failing); Playwright adds --headless and a fresh
#: temporary --user-data-dir per launch
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

#: where the browser tests leave their screenshots (besides each test's tmp dir)
SCREENSHOTS = Path(os.environ.get("BPICERT_SCREENSHOTS", REPO / "build" / "screenshots"))


def chromium_path() -> str:
    """The system Chromium, or a failure that says how to get it (never a skip)."""
    import shutil

    exe = os.environ.get("BPICERT_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(exe).is_file():
        pytest.fail(
            "the browser tests need headless Chromium: `apt-get install -y chromium` "
            "(Debian; `make test` does it when run as root), or set BPICERT_CHROMIUM to a "
            "Chromium binary",
            pytrace=False,
        )
    return exe


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_FLAGS)
        try:
            yield b
        finally:
            b.close()


class Page:
    """A fresh browser context and page that records console errors and page errors."""

    def __init__(self, browser: Any, shots: Path) -> None:
        self.context = browser.new_context(viewport={"width": 1280, "height": 900})
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.shots = shots
        self.page.on(
            "console", lambda msg: self.errors.append(msg.text) if msg.type == "error" else None
        )
        self.page.on("pageerror", lambda exc: self.errors.append(f"page error: {exc}"))
        self.page.on("request", lambda req: self.requests.append(req.url))

    def screenshot(self, name: str, **kw: Any) -> Path:
        """Save to the test's directory and to :data:`SCREENSHOTS`; return the latter."""
        import shutil

        self.shots.mkdir(parents=True, exist_ok=True)
        path = self.shots / f"{name}.png"
        self.page.screenshot(path=str(path), **kw)
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        return Path(shutil.copy(path, SCREENSHOTS / path.name))

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def page(browser: Any, tmp_path: Path) -> Iterator[Page]:
    p = Page(browser, tmp_path / "screenshots")
    try:
        yield p
    finally:
        p.close()


def _results_eagerly(spec, order_seed: int) -> dict[str, Any]:
    """Compute a refined job the way a parallel scheduler might: every range up to each
    cell's next decision at once, results fed back in a shuffled order."""
    import random

    from bpicert.shared.mc import work

    rng = random.Random(order_seed)
    trees = work.job_trees(spec)
    results: dict[str, Any] = {}
    while True:
        batch = [
            (tree, work.sim_unit(spec, c, fid, ctrl, a, b))
            for (_, fid, ctrl), tree in trees.items()
            for c, a, b in tree.take(eager=True)
        ]
        if not batch:
            break
        rng.shuffle(batch)
        for tree, u in batch:
            t = work.compute_unit(spec, u.unit_id)
            results[u.unit_id] = t
            tree.feed(u.cell_id, u.start, u.stop, t.column("passed").to_numpy(zero_copy_only=False))
    for _, u in work.lmi_units(spec, trees):
        results[u.unit_id] = work.compute_unit(spec, u.unit_id)
    return results


@pytest.fixture
def results_eagerly():
    """:func:`_results_eagerly`, for the test modules."""
    return _results_eagerly
