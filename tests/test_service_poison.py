"""A unit whose computation always raises fails its job after the attempt limit, with
the exception as the reason, while another job on the same cluster completes."""

from __future__ import annotations

import re

import pytest

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def test_poison_unit_fails_its_job_and_others_keep_running(
    cluster, procs, tmp_path, job_spec, reference_certificate
):
    from bpicert.shared.mc.pipeline import parse_spec, plan_units, read_certificate, tables_equal

    text = job_spec.read_text()
    poison_text = re.sub(r'(?m)^name\s*=\s*".*"$', 'name = "poison-job"', text, count=1)
    poison_spec = tmp_path / "poison.toml"
    poison_spec.write_text(poison_text)
    bad_unit = plan_units(parse_spec(poison_text))[1].unit_id
    env = {"BPICERT_TEST_POISON": bad_unit}
    cluster.router()
    cluster.coordinator("--max-attempts", "2", "--lease-seconds", "3")
    cluster.aggregator()
    for i in range(2):
        cluster.worker(i, env=env)
    poison_id = cluster.submit(poison_spec)
    good_id = cluster.submit(job_spec)

    poisoned = cluster.wait(poison_id)
    assert poisoned.state == "failed"
    assert f"unit {bad_unit} failed 2 times" in poisoned.reason
    assert f"RuntimeError: poisoned unit {bad_unit} always raises" in poisoned.reason

    good = cluster.wait(good_id)
    assert good.state == "done", good.reason
    assert tables_equal(read_certificate(good.certificate), read_certificate(reference_certificate))
    # exactly two attempts at the poison unit, never a third
    failed = [
        e
        for w in ("worker-0", "worker-1")
        for e in procs.events(w)
        if e["event"] == "unit-failed" and e.get("unit_id") == bad_unit
    ]
    assert len(failed) == 2
    # the workers survived their unit's exception
    assert all(procs.procs[w].poll() is None for w in ("worker-0", "worker-1"))


def test_unmergeable_results_fail_the_job_with_the_reason(cluster, procs, tmp_path, job_spec):
    text = job_spec.read_text()
    bogus = tmp_path / "bogus.toml"
    bogus.write_text(re.sub(r'(?m)^name\s*=\s*".*"$', 'name = "bogus-job"', text, count=1))
    cluster.router()
    cluster.coordinator()
    cluster.aggregator()
    cluster.worker(0, env={"BPICERT_TEST_BOGUS": "1"})
    job = cluster.wait(cluster.submit(bogus))
    assert job.state == "failed"
    assert job.reason.startswith("certificate merge failed: ")
    assert job.units_done == job.units_total
    assert not (cluster.out / job.job_id).exists()
    assert procs.procs["aggregator"].poll() is None


def test_unit_that_kills_its_workers_fails_the_job(cluster, procs, tmp_path, job_spec):
    """A crash leaves no exception to report: the lost workers are charged instead."""
    from bpicert.shared.mc.pipeline import parse_spec, plan_units

    text = re.sub(r'(?m)^name\s*=\s*".*"$', 'name = "crash-job"', job_spec.read_text(), count=1)
    crash_spec = tmp_path / "crash.toml"
    crash_spec.write_text(text)
    bad_unit = plan_units(parse_spec(text))[0].unit_id
    cluster.router()
    cluster.coordinator("--max-attempts", "2", "--lost-grace", "0.5")
    cluster.aggregator()
    for i in range(2):
        cluster.worker(i, env={"BPICERT_TEST_POISON": bad_unit})
    job = cluster.wait(cluster.submit(crash_spec), timeout=120)
    assert job.state == "failed"
    assert job.reason.startswith(f"unit {bad_unit} failed 2 times (limit 2); last: worker ")
    assert job.reason.endswith(" lost")
    assert [procs.procs[f"worker-{i}"].wait(10) for i in range(2)] == [3, 3]
    assert procs.procs["coordinator"].poll() is None
