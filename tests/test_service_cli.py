"""bpicert submit / status / cancel against running daemons."""

from __future__ import annotations

import json

import pytest

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def test_submit_status_cancel(cluster, procs, job_spec):
    cluster.router()
    cluster.coordinator()
    conn = ["--connect", cluster.endpoint]
    res = procs.run("submit", str(job_spec), *conn)  # no workers: it stays queued
    assert res.returncode == 0, res.stderr
    job_id = res.stdout.strip()
    res = procs.run("status", job_id, *conn)
    assert res.returncode == 0 and job_id in res.stdout and "running" in res.stdout
    res = procs.run("status", "--json", *conn)
    (job,) = json.loads(res.stdout)
    assert job["job_id"] == job_id and job["units_done"] == 0 and job["samples_total"] > 0
    res = procs.run("cancel", job_id, *conn)
    assert res.returncode == 0 and res.stdout.split() == [job_id, "canceled"]
    assert res.stderr == ""
    job = cluster.status(job_id)
    assert job.state == "canceled" and job.units_canceled == job.units_total > 0
    # idempotent: a second cancel changes nothing and says so
    res = procs.run("cancel", job_id, *conn)
    assert res.returncode == 0 and res.stdout.split() == [job_id, "canceled"]
    assert res.stderr.strip() == f"note: {job_id} had already ended (canceled); nothing changed"
    # unknown and malformed ids are one-line errors, exit 2
    res = procs.run("cancel", "nope-00000000-000000", *conn)
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "unknown job" in res.stderr
    res = procs.run("status", "Not An Id", *conn)
    assert res.returncode == 2 and res.stderr.startswith("error: JOB_ID: ")
    assert "Traceback" not in res.stderr
