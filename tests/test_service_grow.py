"""A job that grows while it runs (the seam for adaptive refinement), over real Zenoh:
units added with a completion keep the job running, are leased like the planned ones,
a retried batch adds nothing twice, and the progress events follow the growing total."""

from __future__ import annotations

import json
import time

import pytest

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def test_units_added_with_a_completion_are_leased_and_the_job_completes(cluster, job_spec):
    from bpicert.services import messages as m
    from bpicert.services.rpc import request

    cluster.router()
    cluster.coordinator()
    s, k = cluster.session, cluster.keys
    events: list[dict] = []
    sub = s.declare_subscriber(
        k.events("*"), lambda sample: events.append(json.loads(sample.payload.to_bytes()))
    )
    try:
        job_id = cluster.submit(job_spec)
        planned = cluster.status(job_id).units_total

        def lease() -> list[m.Grant]:
            msg = m.Lease(worker_id="w-1", max_units=1024)
            return list(request(s, k.lease, msg, m.LeaseReply, timeout=10).leases)

        def done(units, add=()) -> m.DoneReply:
            msg = m.UnitsDone(job_id=job_id, units=tuple(units), add=tuple(add))
            return request(s, k.done, msg, m.DoneReply, timeout=10)

        grants = lease()
        assert len(grants) == planned
        ids = [g.unit_id for g in grants]
        assert done(ids[:-1]).state == "running"
        # the last planned unit's result asks for three more units
        extra = m.UnitRange(
            kind="sim", id_prefix="extra/k", id_width=2, count=3, samples=3, per_unit=1
        )
        reply = done(ids[-1:], add=[extra])
        assert (reply.state, reply.complete, reply.ignored) == ("running", False, 0)
        again = done(ids[-1:], add=[extra])  # a retry after a lost reply
        assert (again.state, again.ignored) == ("running", 1)
        job = cluster.status(job_id)
        assert (job.units_total, job.units_queued, job.units_done) == (planned + 3, 3, planned)
        added = lease()
        assert [g.unit_id for g in added] == ["extra/k00", "extra/k01", "extra/k02"]
        final = done([g.unit_id for g in added])
        assert final.complete and final.state == "merging" and final.spec == job_spec.read_text()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(
            e["job_id"] == job_id and e["state"] == "merging" for e in events
        ):
            time.sleep(0.05)
    finally:
        sub.undeclare()
    mine = [e for e in events if e["job_id"] == job_id]
    assert all(e["type"] == "progress" and e["schema"] == m.PROGRESS_SCHEMA for e in mine)
    for e in mine:  # each event decodes as the documented schema
        m.decode(json.dumps(e).encode(), m.Progress)
    assert [e["seq"] for e in mine] == sorted(e["seq"] for e in mine)
    totals = [e["units_total"] for e in mine]
    assert totals == sorted(totals) and totals[0] == planned and totals[-1] == planned + 3
    last = mine[-1]
    assert last["state"] == "merging"
    assert last["units_done"] == last["units_total"] == planned + 3
    assert last["units_queued"] == last["units_leased"] == 0
