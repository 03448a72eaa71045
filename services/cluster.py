"""The embedded local cluster behind ``bpicert run``: real daemons on 127.0.0.1.

It starts a router on a free loopback port, a coordinator, an aggregator and N workers as
separate processes through exactly the code paths of a deployment (``bpicert router``,
``bpicert coordinator``...), waits for them, and tears them down in reverse order
(SIGTERM, then SIGKILL after a timeout). Every child gets the parent's pid in
``BPICERT_PARENT_PID`` and asks the kernel for SIGTERM when the parent dies
(``prctl(PR_SET_PDEATHSIG)``), and runs in its own session so a terminal's Ctrl-C reaches
only ``bpicert run``, which then shuts the children down in order: no orphans either way.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from bpicert.services.config import PDEATHSIG_ENV
from bpicert.shared.errors import TransportError

__all__ = ["LocalCluster", "daemon_argv", "free_port", "ComponentDied", "move_certificate"]

LAUNCH = "import sys; from bpicert.services.cli import main; sys.exit(main(sys.argv[1:]))"


def daemon_argv(*args: str) -> list[str]:
    """argv that runs ``bpicert <args>`` with this interpreter (no PATH lookup)."""
    return [sys.executable, "-c", LAUNCH, *args]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout: float, proc: subprocess.Popen[bytes]) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            return
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TransportError(f"router did not listen on 127.0.0.1:{port} within {timeout:g} s")


class ComponentDied(TransportError):
    """A daemon of the embedded cluster exited while the job was running."""


class LocalCluster:
    """Router, coordinator, aggregator and workers as child processes."""

    def __init__(
        self,
        *,
        workers: int,
        work_dir: Path,
        state_dir: Path | None = None,
        log_dir: Path | None = None,
        namespace: str = "default",
        lease_seconds: float | None = None,
        max_attempts: int | None = None,
        compute: str | None = None,
    ) -> None:
        self.workers = workers
        self.work_dir = work_dir
        self.state_dir = state_dir or work_dir / "state"
        self.out_root = work_dir / "out"
        self.log_dir = log_dir or work_dir / "logs"
        self.namespace = namespace
        self.lease_seconds = lease_seconds
        self.max_attempts = max_attempts
        self.compute = compute
        self.port = 0
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        #: the workers' ends of their socket pairs to the pool, until they are spawned
        self._pool_ends: list[socket.socket] = []
        #: the log files and directory this cluster created, in order (see discard)
        self._made: list[Path] = []
        self._logs: list[IO[bytes]] = []
        self.stopping = False
        #: set when the job is done: the cluster may then stop all at once
        self.idle = False

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _spawn(self, name: str, args: Sequence[str], fds: Sequence[int] = ()) -> None:
        missing = [d for d in (self.log_dir, *self.log_dir.parents) if not d.exists()]
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._made.extend(reversed(missing))  # outermost first: discard removes innermost first
        path = self.log_dir / f"{name}.log"
        if not path.exists():
            self._made.append(path)
        log = open(path, "ab")
        self._logs.append(log)
        env = dict(os.environ, **{PDEATHSIG_ENV: str(os.getpid())})
        self.procs[name] = subprocess.Popen(
            daemon_argv(*args),
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            # its own process group, so that the terminal's ^C reaches only `bpicert run`
            # (which stops the daemons in order); not its own session, so that it stays
            # in the run's scheduling group (autogroup), where a thread's niceness counts
            process_group=0,
            pass_fds=tuple(fds),
        )

    def start(self) -> None:
        """Start every daemon at once: the others retry until the router listens, so
        start-up costs the slowest daemon's, not the sum (a port taken between choosing
        and binding it restarts them all on another)."""
        for attempt in range(5):
            self.port = free_port()
            self._spawn_all()
            _wait_port(self.port, 15.0, self.procs["router"])
            if self.procs["router"].poll() is None:
                return
            tail = self.tail("router")
            self._kill_all()
            if attempt == 4:
                raise ComponentDied("router could not start: " + tail)

    def start_pool(self) -> None:
        """Spawn the compute pool, if the cluster has one (two workers or more): it is
        the slowest to start — the numerical imports and the compiled kernels — and
        needs nothing else, so ``bpicert run`` starts it before it reads the spec.

        The workers compute in servants forked from this one warm process
        (services/pool.py), each over a socket pair made here: the kernels load once,
        not once per worker. A single worker computes in its own process."""
        if self.workers < 2 or "pool" in self.procs:
            return
        pairs = [socket.socketpair() for _ in range(self.workers)]
        fds = [b.fileno() for _, b in pairs]
        extra = ["--compute", self.compute] if self.compute else []
        try:
            self._spawn("pool", ["pool", *[f"--fd={fd}" for fd in fds], *extra], fds=fds)
        finally:
            for _, b in pairs:  # the pool has its ends; ours would hide a worker's EOF
                b.close()
        self._pool_ends = [a for a, _ in pairs]

    def _close_pool_ends(self) -> None:
        for a in self._pool_ends:
            a.close()
        self._pool_ends = []

    def _spawn_all(self) -> None:
        """The compute pool first (if not already started), then the workers, the
        router and the coordinator, the aggregator once the router listens."""
        common = ["--namespace", self.namespace]
        conn = ["--connect", self.endpoint, *common]
        extra = ["--compute", self.compute] if self.compute else []
        self.start_pool()
        try:
            for i in range(self.workers):
                if self._pool_ends:
                    fd = self._pool_ends[i].fileno()
                    args = ["worker", *conn, *extra, f"--pool-fd={fd}"]
                    self._spawn(f"worker-{i}", args, fds=[fd])
                else:
                    self._spawn(f"worker-{i}", ["worker", *conn, *extra])
        finally:
            self._close_pool_ends()  # each worker has its end now
        self._spawn("router", ["router", "--listen", self.endpoint])
        coord = ["coordinator", *conn, "--state", str(self.state_dir)]
        if self.lease_seconds is not None:
            coord += ["--lease-seconds", str(self.lease_seconds)]
        if self.max_attempts is not None:
            coord += ["--max-attempts", str(self.max_attempts)]
        self._spawn("coordinator", coord)
        _wait_port(self.port, 15.0, self.procs["router"])
        if self.procs["router"].poll() is not None:
            return  # the port was taken: start() tries another
        self._spawn("aggregator", ["aggregator", *conn, "--out", str(self.out_root)])

    def _kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(5)
        self.procs.clear()
        self._close_pool_ends()

    def tail(self, name: str, lines: int = 5) -> str:
        try:
            text = (self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])

    def check(self) -> None:
        """Raise :class:`ComponentDied` if any daemon has exited."""
        if self.stopping:
            return
        for name, p in self.procs.items():
            if name == "pool":  # not needed: without it, the workers compute themselves
                continue
            rc = p.poll()
            if rc is not None:
                raise ComponentDied(f"{name} exited with code {rc}: {self.tail(name, 3)}")

    def stop(self, timeout: float = 10.0, *, idle: bool = False) -> dict[str, int | None]:
        """SIGTERM in reverse dependency order (workers first), SIGKILL what is left.

        ``idle``: nothing is in flight (the job is done), so every daemon is stopped at
        once."""
        self.stopping = True
        workers = [n for n in self.procs if n.startswith("worker-")]
        # the pool after the workers: a worker draining still computes its unit there
        groups = [workers] + [[n] for n in ("pool", "aggregator", "coordinator", "router")]
        if idle:
            groups = [[*workers, "pool", "aggregator", "coordinator", "router"]]
        for group in groups:
            group = [n for n in group if n in self.procs]
            for name in group:
                p = self.procs[name]
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + timeout
            for name in group:
                p = self.procs[name]
                try:
                    p.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        self._close_pool_ends()
        for log in self._logs:
            log.close()
        return {n: p.returncode for n, p in self.procs.items()}

    def discard(self) -> None:
        """Stop everything and remove the logs this cluster created (a run refused
        after :meth:`start_pool`, before anything of the job began)."""
        self.stop(timeout=2.0)
        for path in reversed(self._made):
            try:
                path.rmdir() if path.is_dir() else path.unlink()
            except OSError:
                pass
        self._made.clear()

    def __enter__(self) -> LocalCluster:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop(idle=self.idle and exc[0] is None)


def move_certificate(src: Path, dest: Path) -> Path:
    """Move a certificate directory to ``dest``, replacing an existing one atomically.

    ``src`` must be on the same filesystem as ``dest`` (the caller puts the cluster's
    output root beside ``dest``), so each step is a rename.
    """
    dest = dest.absolute()
    dest.parent.mkdir(parents=True, exist_ok=True)
    if not dest.exists():
        os.rename(src, dest)
        return dest
    if not (dest / "job.toml").is_file():
        from bpicert.shared.errors import SpecError

        raise SpecError("--out", str(dest), "a new path or an existing certificate to replace")
    aside = Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=dest.parent))
    os.rename(dest, aside / "old")
    os.rename(src, dest)
    shutil.rmtree(aside, ignore_errors=True)
    return dest
