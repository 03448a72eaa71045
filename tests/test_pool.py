"""The embedded cluster's compute pool (services/pool.py), as a real process over real
socket pairs: its servants compute what a worker would, byte for byte; a unit's failure
comes back as the worker's own text; a servant that dies is a lost pool, not a hang; and
the pool refuses to fork a process it cannot fork safely."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from bpicert.services.cluster import daemon_argv
from bpicert.services.pool import PoolClient, PoolLost, UnitError

SPEC = """
name = "pool-test"
seed = 5
fidelity = ["lfm"]
controller = ["bpi", "pi"]

[gains]
saturate = true

[envelope]
rop = { uniform = ["50 ft/h", "300 ft/h"] }
delay = { uniform = ["0 min", "6 min"] }

[regions]
rop = 2

[certify]
samples_per_cell = 40
chunk = 16

[lmi]
notions = []
"""


class Pool:
    """A pool process serving ``n`` socket pairs; the test holds the workers' ends."""

    def __init__(self, tmp: Path, n: int, *args: str, env: dict[str, str] | None = None):
        pairs = [socket.socketpair() for _ in range(n)]
        fds = [b.fileno() for _, b in pairs]
        self.log = tmp / "pool.log"
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                daemon_argv("pool", *[f"--fd={fd}" for fd in fds], *args),
                stdout=log,
                stderr=subprocess.STDOUT,
                pass_fds=fds,
                env={**os.environ, **(env or {})},
            )
        for _, b in pairs:
            b.close()
        self.clients = [PoolClient(os.dup(a.fileno())) for a, _ in pairs]
        for a, _ in pairs:
            a.close()

    def events(self) -> list[dict]:
        out = []
        for line in self.log.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                out.append({"text": line})
        return out

    def servants(self) -> list[int]:
        kids = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == self.proc.pid:
                        kids.append(int(d.name))
                except (OSError, ValueError, IndexError):
                    pass
        return kids

    def close(self) -> int:
        for c in self.clients:
            c.close()
        try:
            return self.proc.wait(30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


@pytest.fixture
def spec_and_units():
    from bpicert.shared.mc.spec import parse_spec
    from bpicert.shared.mc.work import plan_units

    spec = parse_spec(SPEC)
    return spec, [u.unit_id for u in plan_units(spec)]


def test_servants_compute_what_a_worker_computes(tmp_path, spec_and_units):
    from bpicert.shared.mc.work import compute_unit

    spec, units = spec_and_units
    pool = Pool(tmp_path, 2)
    try:
        for i, unit in enumerate(units):
            table = pool.clients[i % 2].compute("job-a", SPEC, unit)
            here = compute_unit(spec, unit)
            assert table.equals(here, check_metadata=True), unit
        # the spec travels with a job's first unit only
        assert set(pool.clients[0].has_spec) == {"job-a"}
        ready = [e for e in pool.events() if e.get("event") == "ready"]
        assert len(ready) == 1 and ready[0]["servants"] == 2
    finally:
        code = pool.close()
    assert code == 0  # every worker closed its end: the servants and the pool end


def test_a_units_failure_is_the_workers_text_and_a_lost_spec_is_sent_again(
    tmp_path, spec_and_units
):
    from bpicert.shared.mc.work import compute_unit

    spec, units = spec_and_units
    pool = Pool(tmp_path, 1)
    client = pool.clients[0]
    try:
        client.has_spec["job-b"] = None  # as if the servant had dropped the spec
        assert client.compute("job-b", SPEC, units[0]).num_rows > 0
        with pytest.raises(Exception) as here:
            compute_unit(spec, "sim/c999/lfm/bpi/k00")
        with pytest.raises(UnitError) as there:
            client.compute("job-b", SPEC, "sim/c999/lfm/bpi/k00")
        assert str(there.value) == f"{type(here.value).__name__}: {here.value}"
        # and the servant carries on
        assert client.compute("job-b", SPEC, units[1]).equals(compute_unit(spec, units[1]))
    finally:
        assert pool.close() == 0


def test_the_longest_error_text_comes_back_whole(tmp_path):
    (tmp_path / "raising_compute.py").write_text(
        "def compute_unit(spec, unit_id):\n    raise ValueError('\u00e9' * 100_000)\n"
    )
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    pool = Pool(tmp_path, 1, "--compute", "raising_compute:compute_unit", env=env)
    try:
        with pytest.raises(UnitError) as err:
            pool.clients[0].compute("job-g", SPEC, "sim/c000/lfm/bpi/k00")
        from bpicert.services.messages import MAX_ERROR_CHARS

        assert str(err.value) == ("ValueError: " + "\u00e9" * 100_000)[:MAX_ERROR_CHARS]
    finally:
        assert pool.close() == 0


def test_a_servant_killed_is_a_lost_pool_and_its_sibling_carries_on(tmp_path, spec_and_units):
    _, units = spec_and_units
    pool = Pool(tmp_path, 2)
    try:
        pool.clients[0].compute("job-c", SPEC, units[0])  # both servants are up
        pool.clients[1].compute("job-c", SPEC, units[0])
        kids = pool.servants()
        assert len(kids) == 2
        os.kill(min(kids), signal.SIGKILL)
        lost = 0
        for c in pool.clients:
            try:
                c.compute("job-c", SPEC, units[1])
            except PoolLost:
                lost += 1
        assert lost == 1
    finally:
        pool.close()


def test_the_pool_refuses_to_fork_a_process_with_threads(tmp_path):
    (tmp_path / "threaded_compute.py").write_text(
        "import threading, time\n"
        "threading.Thread(target=time.sleep, args=(60,), daemon=True).start()\n"
        "def compute_unit(spec, unit_id):\n    raise AssertionError('never forked')\n"
    )
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    pool = Pool(tmp_path, 1, "--compute", "threaded_compute:compute_unit", env=env)
    try:
        with pytest.raises(PoolLost):
            pool.clients[0].compute("job-d", SPEC, "sim/c000/lfm/bpi/k00")
        assert pool.proc.wait(30) == 2
        refused = [e for e in pool.events() if e.get("event") == "pool-refused"]
        assert refused and "1 Python thread" in refused[0]["reason"]
    finally:
        pool.close()


@pytest.mark.parametrize(
    "args",
    [
        ["pool", "--fd", "99"],
        ["pool", "--fd", "1"],
        ["worker", "--pool-fd", "99", "--connect", "tcp/127.0.0.1:1"],
    ],
)
def test_a_descriptor_that_is_not_a_socket_is_refused(args):
    res = subprocess.run(daemon_argv(*args), capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"error: {args[1]}: got {args[2]}; a socket descriptor this process inherited"
    ]


@pytest.mark.parametrize("bad", ["unknown-key", "missing-file"])
def test_a_refused_spec_leaves_nothing_of_the_pool_started_before_it(tmp_path, bad):
    """`bpicert run` starts the pool before it reads the spec: a refused spec stops it
    and removes what it made, the work directory and the logs --logs asked for."""
    job = tmp_path / "job.toml"
    if bad == "unknown-key":
        job.write_text('name = "x"\nseed = 1\nbogus = 1\n')
    before = sorted(p.name for p in tmp_path.iterdir())
    argv = ["run", str(job), "--workers", "2", "--out", str(tmp_path / "cert")]
    res = subprocess.run(
        daemon_argv(*argv, "--logs", str(tmp_path / "a" / "logs")),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and res.stderr.startswith("error: ")
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_request_of_several_units_answers_each_in_order(tmp_path, spec_and_units):
    """Each unit's outcome in order; the computed units' rows, in that order, as one
    Arrow IPC stream (the part the worker forwards as it came)."""
    import pyarrow as pa

    from bpicert.shared.mc.work import compute_unit

    spec, units = spec_and_units
    pool = Pool(tmp_path, 1)
    try:
        ids = [units[0], "sim/c999/lfm/bpi/k00", units[1], units[2]]
        answer = pool.clients[0].compute_many("job-e", SPEC, ids)
        kinds = [type(o).__name__ for o in answer.outs]
        assert kinds == ["Computed", "UnitError", "Computed", "Computed"]
        here = [compute_unit(spec, u) for u in (units[0], units[1], units[2])]
        computed = [o for o in answer.outs if type(o).__name__ == "Computed"]
        assert [o.rows for o in computed] == [t.num_rows for t in here]
        assert [o.part for o in computed] == [0, 0, 0] and all(o.seconds > 0 for o in computed)
        (table,) = answer.tables()
        assert table.equals(pa.concat_tables(here))
    finally:
        assert pool.close() == 0


def test_units_of_two_schemas_come_back_as_two_parts(tmp_path, spec_and_units):
    """A run of units with one schema is one part; a unit whose table has another schema
    (a job's LMI units beside its simulations) starts the next."""
    from bpicert.shared.mc.work import compute_unit

    spec, units = spec_and_units
    (tmp_path / "two_schemas.py").write_text(
        "from bpicert.shared.mc import work\n"
        "def compute_unit(spec, unit_id):\n"
        "    t = work.compute_unit(spec, unit_id)\n"
        "    return t.select(['sample']) if unit_id.endswith('k01') else t\n"
    )
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    pool = Pool(tmp_path, 1, "--compute", "two_schemas:compute_unit", env=env)
    try:
        ids = [u for u in units if "/bpi/" in u][:3]
        assert [u[-3:] for u in ids] == ["k00", "k01", "k02"]
        answer = pool.clients[0].compute_many("job-h", SPEC, ids)
        assert [o.part for o in answer.outs] == [0, 1, 2]
        first, second, third = answer.tables()
        assert first.equals(compute_unit(spec, ids[0]))
        assert second.equals(compute_unit(spec, ids[1]).select(["sample"]))
        assert third.equals(compute_unit(spec, ids[2]))
    finally:
        assert pool.close() == 0


def test_a_servant_killed_mid_request_says_which_units_it_answered(tmp_path, spec_and_units):
    """The units answered before the servant died are known (their tables, sent after
    the request's last unit, never came): the worker charges the next unit (the one it
    was computing) and hands the others back."""
    _, units = spec_and_units
    (tmp_path / "slow_compute.py").write_text(
        "import time\nfrom bpicert.shared.mc import work\n"
        "def compute_unit(spec, unit_id):\n    time.sleep(1.0)\n"
        "    return work.compute_unit(spec, unit_id)\n"
    )
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    pool = Pool(tmp_path, 1, "--compute", "slow_compute:compute_unit", env=env)
    try:
        client = pool.clients[0]
        client.compute("job-f", SPEC, units[0])  # the servant is up and has the spec
        (servant,) = pool.servants()
        killer = threading.Timer(2.5, os.kill, (servant, signal.SIGKILL))
        killer.start()
        with pytest.raises(PoolLost) as lost:
            client.compute_many("job-f", SPEC, units[1:5])
        killer.join()
        assert [type(o).__name__ for o in lost.value.partial] == ["Computed", "Computed"]
    finally:
        pool.close()
