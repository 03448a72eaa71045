"""What a job may ask, refused before anything starts; big jobs planned compactly; and
operator errors a person can act on (the router's address, what timed out, how long)."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from bpicert.services.ledger import Ledger
from bpicert.services.limits import MAX_JOB_SAMPLES, MAX_JOB_UNITS, check_job
from bpicert.shared.mc.spec import parse_spec

REPO = Path(__file__).resolve().parent.parent


def _spec_text(samples: int, chunk: int, rop_cells: int = 4) -> str:
    text = (REPO / "jobs" / "smoke.toml").read_text()
    text = re.sub(r"samples_per_cell = \d+", f"samples_per_cell = {samples}", text)
    text = re.sub(r"chunk = \d+", f"chunk = {chunk}", text)
    return re.sub(r"\[regions\]\nrop = \d+", f"[regions]\nrop = {rop_cells}", text)


def _run_refused(procs, tmp_path: Path, text: str) -> str:
    spec = tmp_path / "job.toml"
    spec.write_text(text)
    out = tmp_path / "out" / "cert"
    res = procs.run("run", str(spec), "--out", str(out), timeout=60)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.stderr
    # refused before anything started: no cluster work directory, no certificate
    assert not out.exists() and list((tmp_path / "out").glob(".bpicert-run-*")) == []
    return lines[0]


def test_too_many_samples_are_refused_naming_the_field(procs, tmp_path: Path) -> None:
    # 4 cells x 2 controllers x 3,000,000 samples = 24M > the limit
    line = _run_refused(procs, tmp_path, _spec_text(3_000_000, 4096))
    assert line.startswith("error: certify.samples_per_cell: got 3000000; at most ")
    assert f"{MAX_JOB_SAMPLES:,} samples per job" in line and "24,000,000" in line


def test_too_many_units_are_refused_naming_the_field(procs, tmp_path: Path) -> None:
    # 4 cells x 2 controllers x 1,000,000 samples in chunks of 1 = 8M units > the limit
    line = _run_refused(procs, tmp_path, _spec_text(1_000_000, 1))
    assert line.startswith("error: certify.chunk: got 1; at most ")
    assert f"{MAX_JOB_UNITS:,} units per job" in line and "a larger chunk" in line


def test_a_spec_over_the_message_limit_is_refused_before_anything_starts(procs, tmp_path):
    text = _spec_text(8, 4) + "#" * (300 << 10) + "\n"
    line = _run_refused(procs, tmp_path, text)
    assert line.startswith("error: JOB: got ") and "at most 262144 bytes" in line


def test_a_ten_million_sample_job_is_a_few_rows_in_the_ledger(tmp_path: Path) -> None:
    """10^7 LFM samples (default chunk): planned as ranges, no unit row written at
    submit; counted, not timed."""
    spec = parse_spec(_spec_text(1_250_000, 256))  # 4 cells x 2 controllers
    ranges = check_job(spec)
    assert sum(r.samples for r in ranges) == 10_000_000
    lg = Ledger(tmp_path / "l.sqlite3")
    try:
        before = lg.db.total_changes
        lg.submit(
            "big-00000000-000000",
            name=spec.name,
            spec_text=spec.text,
            sha256=spec.sha256,
            ranges=ranges,
        )
        # one job row, one row per range (and its counters): nothing per unit
        assert lg.db.total_changes - before <= 2 * (len(ranges) + 1)
        (row,) = lg.jobs("big-00000000-000000")
        assert row.units_total == sum(r.count for r in ranges) > 39_000
        assert row.samples_total == 10_000_000
        units = lg.db.execute("SELECT COUNT(*) FROM units").fetchone()[0]
        assert units == 0
    finally:
        lg.close()


def test_no_router_names_the_address_and_no_rust_paths(procs, port: int) -> None:
    t0 = time.monotonic()
    res = procs.run("status", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "1", timeout=60)
    waited = time.monotonic() - t0
    assert res.returncode == 2
    (line,) = res.stderr.splitlines()
    assert ".rs:" not in line and "cargo" not in line
    assert f"is a router running at tcp/127.0.0.1:{port}?" in line
    said = float(re.search(r"within ([\d.]+) s", line).group(1))
    assert said <= waited


@pytest.mark.zenoh
def test_a_timeout_says_what_timed_out_and_how_long_it_waited(cluster, procs) -> None:
    """`status --namespace other`: a router, but no coordinator in that namespace. The
    message names the request, key and router, and the time it really waited."""
    cluster.router()
    t0 = time.monotonic()
    res = procs.run(
        "status", "--connect", cluster.endpoint, "--namespace", "other", "--timeout", "2"
    )
    waited = time.monotonic() - t0
    assert res.returncode == 2
    (line,) = res.stderr.splitlines()
    assert line.startswith("error: status: no coordinator answered on bpicert/other/coord/status")
    assert f"via {cluster.endpoint}" in line and "had no effect" in line
    said = float(re.search(r"within ([\d.]+) s", line).group(1))
    assert 1.5 <= said <= waited  # what it says is what it waited (budget 2 s)
