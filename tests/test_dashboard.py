"""``bpicert dashboard`` against real daemons, seen through headless Chromium.

The cluster is conftest's ServiceCluster (router, coordinator, aggregator and workers as
separate processes); the dashboard is started as ``bpicert dashboard`` like an operator
would. What the page shows is compared with what the coordinator answered the submit
(units, samples) and with the certificate on disk. The ACL tests extend
tests/test_security.py's production-router pattern to the read-only ``dashboard`` role.
"""

from __future__ import annotations

import importlib.util
import json
import signal
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from bpicert.services import client
from bpicert.services import messages as m
from bpicert.services.web.feed import progress_update, status_update
from bpicert.services.web.view import ClusterView

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "jobs" / "smoke.toml"


# ---------------------------------------------------------------------------------------------
# the adapter and the model, without a network


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _job(**kw: Any) -> m.JobStatus:
    base = dict(
        job_id="j-0123abcd-0a0b0c",
        name="j",
        state="running",
        units_total=10,
        units_done=0,
        samples_total=100,
        samples_done=0,
        units_leased=0,
        created=1.0,
    )
    kw.setdefault(
        "units_queued", base["units_total"] - kw.get("units_done", 0) - kw.get("units_leased", 0)
    )
    return m.JobStatus(**{**base, **kw})


JOB = "j-0123abcd-0a0b0c"


def test_a_schema_1_event_as_the_merged_coordinator_published_it_is_read() -> None:
    """Written out by hand as schema 1 was published (``workers`` an int: workers
    connected, which the dashboard once misread as holdings), not made by today's class."""
    ev = {
        "v": 2, "type": "progress", "job_id": JOB, "state": "running", "name": "j",
        "reason": None, "units_total": 9, "units_queued": 4, "units_leased": 2,
        "units_done": 3, "units_failed": 0, "units_canceled": 0, "units_skipped": 0,
        "samples_total": 90, "samples_done": 30, "workers": 2, "seq": 7, "ts": 1.0e9,
        "schema": 1,
    }  # fmt: skip
    u = progress_update(json.dumps(ev).encode())
    assert (u.units_done, u.units_total, u.samples_done, u.leased, u.units_queued) == (
        3, 9, 30, 2, 4,
    )  # fmt: skip
    # what schema 1 does not say stays unknown: the page falls back to the bound
    assert (u.requeued, u.holdings, u.failed_units, u.spec) == (None, None, None, None)
    with pytest.raises(m.MessageError, match="^schema: 1 has no requeued"):
        progress_update(json.dumps({**ev, "requeued": 1}).encode())
    with pytest.raises(m.MessageError, match="units_done"):
        progress_update(json.dumps({**ev, "units_done": -1}).encode())
    with pytest.raises(m.MessageError, match="^v: "):
        progress_update(json.dumps({**ev, "v": 1}).encode())


def test_a_schema_2_event_carries_requeues_holdings_failed_units_and_the_spec() -> None:
    ev = m.Progress(
        job_id=JOB,
        state="running",
        units_total=9,
        units_leased=12,
        requeued=5,
        holdings=(
            m.Holding(worker_id="w-a", units=11, listed=("sim/c000/lfm/pi/k00",)),
            m.Holding(worker_id="w-b", units=1, listed=("sim/c001/lfm/pi/k01",)),
        ),
        holders_more=3,
        failed_units=(
            m.FailedAttempt(
                unit_id="sim/c001/lfm/bpi/k01",
                error="RuntimeError: boom",
                attempts=2,
                failures=2,
                final=True,
            ),
        ),  # fmt: skip
        spec="name = 'x'",
    )
    u = progress_update(ev.to_bytes())
    assert u.requeued == 5 and u.holders_more == 3 and u.spec == "name = 'x'"
    assert u.holdings == {
        "w-a": (11, ("sim/c000/lfm/pi/k00",)),
        "w-b": (1, ("sim/c001/lfm/pi/k01",)),
    }
    (f,) = u.failed_units
    assert (f.unit_id, f.error, f.attempts, f.failures, f.final) == (
        "sim/c001/lfm/bpi/k01", "RuntimeError: boom", 2, 2, True,
    )  # fmt: skip
    # a newer schema keeps these fields' meaning: its additions are ignored, not fatal
    newer = {**ev.to_obj(), "schema": 3, "some_future_field": [1, 2]}
    assert progress_update(json.dumps(newer).encode()).requeued == 5
    # each listed bound is enforced
    obj = ev.to_obj()
    held = obj["holdings"][0]
    for bad, field in [
        ({**held, "listed": ["sim/k"] * (m.MAX_HELD_LISTED + 1)}, "listed"),
        ({**held, "worker_id": "../x"}, "worker_id"),
    ]:
        with pytest.raises(m.MessageError, match=f"holdings\\[0\\]\\.{field}"):
            progress_update(json.dumps({**obj, "holdings": [bad]}).encode())
    with pytest.raises(m.MessageError, match="^holdings: more than 64"):
        progress_update(json.dumps({**obj, "holdings": [held] * 65}).encode())
    with pytest.raises(m.MessageError, match="^failed_units: more than 8"):
        progress_update(json.dumps({**obj, "failed_units": obj["failed_units"] * 9}).encode())


def test_cells_events_merge_cell_by_cell_and_a_restarted_aggregator_replaces_them() -> None:
    from bpicert.services.web.feed import cells_update

    def event(agg: str, *cells: tuple[str, str, int, int]) -> bytes:
        return m.CellsProgress(
            job_id=JOB,
            aggregator=agg,
            cells=tuple(
                m.CellCount(
                    cell=int(cid[1:4]), cell_id=cid, fidelity="lfm", controller=c, n=n, failures=k
                )
                for cid, c, n, k in cells
            ),  # fmt: skip
        ).to_bytes()

    view = ClusterView(clock=Clock())
    view.apply_cells(*cells_update(event("a1", ("c000", "bpi", 4, 0), ("c001", "bpi", 4, 1))))
    view.apply_cells(*cells_update(event("a1", ("c001", "bpi", 8, 1))))
    got = {k: (c.n, c.failures) for k, c in view.jobs[JOB].cells.items()}
    assert got == {("c000", "lfm", "bpi"): (4, 0), ("c001", "lfm", "bpi"): (8, 1)}
    view.apply_cells(*cells_update(event("b2", ("c000", "bpi", 6, 0))))
    assert {k: c.n for k, c in view.jobs[JOB].cells.items()} == {("c000", "lfm", "bpi"): 6}
    bad = json.loads(event("a1", ("c000", "bpi", 4, 0)))
    bad["cells"][0]["failures"] = 5
    with pytest.raises(m.MessageError, match="failures: 5 failures in 4 samples"):
        cells_update(json.dumps(bad).encode())
    bad["cells"][0].update(failures=0, cell_id="../c1")
    with pytest.raises(m.MessageError, match=r"cells\[0\]\.cell_id"):
        cells_update(json.dumps(bad).encode())


def test_a_refined_cell_on_the_live_map_is_judged_at_its_own_level() -> None:
    """A level-l cell needs the sample count of δ at its level, and its bound is the
    certificate's: one-sided at 1 − δ_cell(l). Both by hand from the spec's numbers."""
    import math

    from scipy.stats import beta

    from bpicert.services.web.feed import cells_update

    spec_text = """
name = "live-refined"
seed = 3
fidelity = ["lfm"]
controller = ["bpi"]
[envelope]
delay = { uniform = ["0 min", "8 min"] }
[regions]
delay = 2
[certify]
epsilon = 0.05
delta = 0.01
[refine]
levels = 2
axes = ["delay"]
[lmi]
notions = []
"""
    view = ClusterView(clock=Clock())
    view.apply(
        progress_update(m.Progress(job_id=JOB, state="running", spec=spec_text).to_bytes()),
        from_status=False,
    )
    cells = (("c000", 40, 3), ("c001.1", 20, 0), ("c001.0.1", 16, 16))
    view.apply_cells(
        *cells_update(
            m.CellsProgress(
                job_id=JOB,
                aggregator="a1",
                cells=tuple(
                    m.CellCount(cell=int(cid[1:4]), cell_id=cid, fidelity="lfm",
                                controller="bpi", n=n, failures=k)
                    for cid, n, k in cells
                ),  # fmt: skip
            ).to_bytes()
        )
    )
    (job,) = view.snapshot()["jobs"]
    shown = {c["cell_id"]: c for c in job["cells"]}
    for cid, n, k in cells:
        level = cid.count(".")
        # one map, (levels + 1) = 3 levels, 2 grid cells, 2 children per split
        delta_l = 0.01 / (1 * 3 * 2 * 2**level)
        need = math.ceil(math.log(1 / delta_l) / math.log(1 / 0.95))
        c = shown[cid]
        assert (c["needed"], c["n_required"]) == (need, need), cid
        hi = 1.0 if k == n else float(beta.ppf(1 - delta_l, k + 1, n - k))
        assert c["hi"] == pytest.approx(hi, rel=1e-9), cid
        lo = 0.0 if k == 0 else float(beta.ppf(delta_l, k, n - k + 1))
        assert c["lo"] == pytest.approx(lo, rel=1e-9), cid
    assert shown["c000"]["needed"] < shown["c001.1"]["needed"] < shown["c001.0.1"]["needed"]


def test_the_requeue_bound_and_counts_follow_status_snapshots() -> None:
    clock = Clock()
    view = ClusterView(clock=clock)
    view.worker_seen("w1")
    view.apply(status_update(_job(units_leased=3, units_done=2, samples_done=20)), from_status=True)
    clock.t += 1
    view.worker_gone("w1")
    # two leases ended without a result (3 -> 0 leased, one result came in): ≥ 2 re-queued
    view.apply(status_update(_job(units_leased=0, units_done=3, samples_done=30)), from_status=True)
    (j,) = view.snapshot()["jobs"]
    assert j["requeued_at_least"] == 2
    assert j["counts"] == {"queued": 7, "leased": 0, "done": 3, "failed": 0}
    assert any(
        "back in the queue after worker w1 left" in e["text"] for e in view.snapshot()["log"]
    )
    # new leases hide returns, never invent them: 0 -> 2 leased, 1 result
    clock.t += 1
    view.apply(status_update(_job(units_leased=2, units_done=4, samples_done=40)), from_status=True)
    assert view.snapshot()["jobs"][0]["requeued_at_least"] == 2
    assert view.snapshot()["jobs"][0]["samples_per_s"] == pytest.approx(10.0)
    clock.t += 1
    view.apply(
        status_update(_job(state="done", units_leased=0, units_done=10, samples_done=100)),
        from_status=True,
    )
    j = view.snapshot()["jobs"][0]
    assert j["counts"] == {"queued": 0, "leased": 0, "done": 10, "failed": 0}
    assert j["eta_s"] is None


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--listen", "nonsense"], "--listen"),
        (["--listen", "127.0.0.1:70000"], "--listen"),
        (["--poll", "0"], "--poll"),
        (["--connect", "nowhere"], "--connect"),
    ],
)
def test_bad_dashboard_flags_are_one_line_exit_2(
    args: list[str], field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from bpicert.services.cli import main

    assert main(["dashboard", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {field}: got "), err


def test_a_taken_listen_address_is_refused_before_anything_starts(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import socket

    from bpicert.services.cli import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = f"127.0.0.1:{s.getsockname()[1]}"
        assert main(["dashboard", "--listen", taken]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"error: --listen: got '{taken}'; a free address")


# ---------------------------------------------------------------------------------------------
# the dashboard process against a real cluster


def get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def start_dashboard(procs: Any, *args: str) -> str:
    """``bpicert dashboard ARGS`` on a free loopback port; its URL once it serves."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs.start("dashboard", "dashboard", "--listen", f"127.0.0.1:{port}", *args)
    url = f"http://127.0.0.1:{port}/"
    deadline = time.monotonic() + 30
    while True:
        try:
            get_json(url + "healthz")
            return url
        except OSError:
            if procs.procs["dashboard"].poll() is not None or time.monotonic() > deadline:
                raise AssertionError(
                    "dashboard did not serve: " + procs.tail("dashboard")
                ) from None
            time.sleep(0.1)


def cell(page: Any, job_id: str, key: str) -> str:
    return page.locator(f"tr[data-job='{job_id}'] td[data-k={key}]").inner_text()


def wait_page(page: Any, js: str, arg: Any = None, timeout: float = 120.0) -> None:
    page.wait_for_function(js, arg=arg, timeout=timeout * 1000)


STATE_IS = """([id, s]) => {
  const td = document.querySelector(`tr[data-job='${id}'] td[data-k=state]`);
  return td && td.textContent.startsWith(s);
}"""


def submit(cluster: Any) -> m.SubmitReply:
    return client.submit(cluster.session, cluster.keys, SMOKE.read_text(), source=str(SMOKE))


def check_totals(page: Any, reply: m.SubmitReply) -> None:
    j = reply.job_id
    assert cell(page, j, "done") == str(reply.n_units)
    assert [cell(page, j, k) for k in ("queued", "leased", "failed")] == ["0", "0", "0"]
    assert cell(page, j, "samples") == f"{reply.n_samples}/{reply.n_samples}"


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_dashboard_follows_a_job_to_its_totals_and_links_its_report(
    cluster: Any, procs: Any, page: Any
) -> None:
    cluster.router()
    cluster.coordinator()
    cluster.aggregator()
    url = start_dashboard(
        procs, "--connect", cluster.endpoint, "--certificates", str(cluster.out), "--poll", "0.25"
    )
    cluster.worker(0)
    cluster.worker(1)
    p = page.page
    p.goto(url)
    wait_page(
        p, "() => document.querySelector('#workers-connected')?.textContent === '2 connected'"
    )
    reply = submit(cluster)
    wait_page(p, STATE_IS, [reply.job_id, "done"])
    check_totals(p, reply)
    final = cluster.status(reply.job_id)
    assert final.state == "done" and final.units_done == reply.n_units
    # the report link: made on demand from the certificate the aggregator wrote
    assert (Path(final.certificate) / "regions.parquet").is_file()
    assert not (Path(final.certificate) / "report.html").exists()
    page.screenshot("dashboard-done", full_page=True)
    with p.context.expect_page() as opened:
        p.locator(f"tr[data-job='{reply.job_id}'] td[data-k=report] a").click()
    rp = opened.value
    rp.wait_for_selector("body[data-ready='1']", timeout=60_000)
    assert rp.title() == "bpicert report: smoke"
    assert rp.locator("[data-panel] rect.cell").count() == 4  # 2 cells × LFM × BPI, PI
    assert not (Path(final.certificate) / "report.html").exists(), "it wrote into the certificate"
    assert page.errors == []
    # read-only: nothing but GET is served
    req = urllib.request.Request(url + "api/state", method="POST", data=b"{}")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=5)
    assert err.value.code == 405
    err.value.close()


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_dashboard_follows_a_job_through_a_sigkilled_worker(
    cluster: Any, procs: Any, page: Any
) -> None:
    cluster.router()
    cluster.coordinator()
    cluster.aggregator()
    url = start_dashboard(procs, "--connect", cluster.endpoint, "--poll", "0.25")
    # worker 0 takes a unit and never finishes it (each unit sleeps 60 s)
    cluster.worker(0, env={"BPICERT_TEST_UNIT_SLEEP": "60"})
    p = page.page
    p.goto(url)
    reply = submit(cluster)
    j = reply.job_id
    wait_page(
        p,
        "(id) => Number(document.querySelector(`tr[data-job='${id}'] td[data-k=leased]`)"
        "?.textContent) >= 1",
        j,
        timeout=60,
    )
    procs.procs["worker-0"].send_signal(signal.SIGKILL)
    procs.procs["worker-0"].wait(10)
    # the dashboard sees the worker go and its units come back to the queue, counted by
    # the coordinator (a plain number, not the "≥ N" bound made from status snapshots)
    wait_page(
        p,
        "(id) => /^[1-9][0-9]*$/.test(document.querySelector("
        "`tr[data-job='${id}'] td[data-k=requeued]`)?.textContent || '')",
        j,
        timeout=30,
    )
    assert cell(p, j, "leased") == "0"
    assert int(cell(p, j, "queued")) == reply.n_units - int(cell(p, j, "done"))
    log = p.locator("#log").inner_text()
    assert "gone (the coordinator re-queues what it held)" in log
    assert p.locator("#workers-connected").inner_text() == "0 connected"
    page.screenshot("dashboard-killed-worker", full_page=True)
    # a replacement finishes the job; the counts end at the job's totals
    cluster.worker(1)
    wait_page(p, STATE_IS, [j, "done"])
    check_totals(p, reply)
    # re-queues: the coordinator's log line per unit put back (an independent record of
    # the same transitions), all of them the killed worker's
    back = [
        e for e in procs.events("coordinator") if e["event"] == "unit-requeued" and e["job_id"] == j
    ]
    assert back and len({e["worker_id"] for e in back}) == 1, back
    assert cell(p, j, "requeued") == str(len(back))
    # the live map's last counts, from the aggregator, equal the certificate's regions
    import pyarrow.parquet as pq

    regions = pq.read_table(Path(cluster.status(j).certificate) / "regions.parquet")
    want = {
        (r["cell"], r["fidelity"], r["controller"]): (r["n"], r["failures"])
        for r in regions.select(["cell", "fidelity", "controller", "n", "failures"]).to_pylist()
    }
    deadline = time.monotonic() + 10
    while True:
        (job,) = [x for x in get_json(url + "api/state")["jobs"] if x["job_id"] == j]
        got = {
            (c["cell"], c["fidelity"], c["controller"]): (c["n"], c["k"])
            for c in job["cells"] or ()
        }
        if got == want or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert got == want
    page.screenshot("dashboard-killed-worker-done", full_page=True)
    assert page.errors == []


# ---------------------------------------------------------------------------------------------
# the dashboard role under the production ACL


def _security() -> Any:
    """tests/test_security.py's PKI, config and router helpers (one source of them)."""
    spec = importlib.util.spec_from_file_location(
        "_bpicert_test_security", REPO / "tests" / "test_security.py"
    )
    assert spec is not None and spec.loader is not None
    if spec.name in sys.modules:
        return sys.modules[spec.name]
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up while being made
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_dashboard_role_reads_status_events_and_presence_but_cannot_act(
    tmp_path: Path,
) -> None:
    sec = _security()
    pki = sec.make_pki(tmp_path / "pki")
    port = sec.free_port()
    conf, _ = sec.materialize("router-secure.json5", pki, listen=[f"tls/localhost:{port}"])
    router = sec.start_router(sec.write_config(conf, tmp_path / "router.json5"))
    keys = sec.KEYS
    try:
        env = sec.Secure(pki, port, router)
        sec.open_client(env.client("service")).close()
        svc = sec.Service(env.client("service"))
        try:
            with (
                sec.open_client(env.client("dashboard")) as dash,
                sec.open_client(env.client("operator")) as op,
                sec.open_client(env.client("worker")) as worker,
            ):
                # granted: status, events, presence
                assert sec.get_until(dash, keys.status) == [b"ok"]
                events: list[bytes] = []
                sub = dash.declare_subscriber(
                    keys.events("**"), lambda s: events.append(s.payload.to_bytes())
                )

                def published() -> bool:
                    svc.session.put(keys.events("j1"), b"progress")
                    return b"progress" in events

                assert sec.wait_for(published)
                seen: list[str] = []
                token = worker.liveliness().declare_token(keys.worker_token("w1"))
                alive = svc.session.liveliness().declare_token(
                    keys.service_token("coordinator", "c1")
                )
                lsubs = [
                    dash.liveliness().declare_subscriber(
                        k, lambda s: seen.append(str(s.key_expr)), history=True
                    )
                    for k in (keys.worker_token("*"), keys.service_token("*", "*"))
                ]
                assert sec.wait_for(
                    lambda: (
                        {keys.worker_token("w1"), keys.service_token("coordinator", "c1")}
                        <= set(seen)
                    )
                )
                # refused: everything that acts (the operator's submit shows it is served)
                assert sec.get_until(op, keys.submit) == [b"ok"]
                before = list(svc.seen)
                for key in (
                    keys.submit,
                    keys.cancel,
                    keys.lease,
                    keys.renew,
                    keys.done,
                    keys.result,
                ):
                    assert sec.get_once(dash, key) == [], key
                assert sec.get_once(dash, f"{keys.prefix}/coord/release") == []
                assert sec.get_once(dash, f"{keys.prefix}/**") == []
                assert svc.seen == before, "a denied query reached the service"
                # it cannot publish events nor a wake-up, nor pose as a worker or a service
                op_events: list[bytes] = []
                op_sub = op.declare_subscriber(
                    keys.events("**"), lambda s: op_events.append(s.payload.to_bytes())
                )
                dash.put(keys.events("j1"), b"forged")
                dash.put(keys.work, b"forged-wake")
                fake_worker = dash.liveliness().declare_token(keys.worker_token("fake"))
                fake_coord = dash.liveliness().declare_token(
                    keys.service_token("coordinator", "fake")
                )
                fake_q = dash.declare_queryable(keys.status, lambda q: q.reply(q.key_expr, b"fake"))

                def next_event() -> bool:
                    svc.session.put(keys.events("j2"), b"progress-2")
                    return b"progress-2" in op_events

                assert sec.wait_for(next_event)
                time.sleep(0.5)  # let anything forged arrive, if the router let it through
                assert b"forged" not in op_events
                tokens = [t for t, _ in svc.tokens]
                assert keys.worker_token("w1") in tokens and keys.worker_token("fake") not in tokens
                assert sec.get_until(op, keys.status) == [b"ok"]
                with sec.open_client(env.client("service")) as other:
                    live = [
                        str(r.ok.key_expr)
                        for r in other.liveliness().get(f"{keys.prefix}/alive/**", timeout=1.5)
                        if r.ok
                    ]
                assert keys.service_token("coordinator", "fake") not in live
                for d in (fake_q, fake_coord, fake_worker, op_sub, sub, token, alive, *lsubs):
                    d.undeclare()
        finally:
            svc.close()
    finally:
        sec.stop(router)


@pytest.mark.zenoh
@pytest.mark.slow
def test_bpicert_dashboard_on_dashboard_credentials_behind_the_secure_router(
    procs: Any, tmp_path: Path, page: Any
) -> None:
    """The real daemons on service credentials, the dashboard on its own: it sees the
    services and gets its status queries answered (what it may not do is the test above)."""
    sec = _security()
    pki = sec.make_pki(tmp_path / "pki")
    port = sec.free_port()
    endpoint = f"tls/localhost:{port}"
    conf, _ = sec.materialize("router-secure.json5", pki, listen=[endpoint])
    cfg = tmp_path / "cfg"
    cfg.mkdir()

    def client_file(role: str) -> Path:
        c, _ = sec.materialize(f"client-{role}.json5", pki, connect=[endpoint])
        return sec.write_config(c, cfg / f"{role}.json5")

    procs.start("router", "router", "--config", str(sec.write_config(conf, cfg / "router.json5")))
    procs.wait_event("router", "ready")
    service = ["--connect", endpoint, "--config", str(client_file("service"))]
    procs.start("coordinator", "coordinator", *service, "--state", str(tmp_path / "state"))
    procs.start("aggregator", "aggregator", *service, "--out", str(tmp_path / "out"))
    procs.wait_event("coordinator", "ready")
    procs.wait_event("aggregator", "ready")
    dash_cfg = client_file("dashboard")
    url = start_dashboard(procs, "--connect", endpoint, "--config", str(dash_cfg), "--poll", "0.25")
    p = page.page
    p.goto(url)
    wait_page(
        p,
        "() => { const t = document.querySelector('#status')?.textContent || '';"
        " return /services: aggregator, coordinator/.test(t) && /status [0-9.]+ s ago/.test(t); }",
        timeout=30,
    )
    state = get_json(url + "api/state")
    assert state["status_error"] is None and state["connected"] is True
    assert page.errors == []


@pytest.mark.zenoh
def test_the_dashboard_shows_what_a_richer_progress_event_carries(
    cluster: Any, procs: Any, page: Any
) -> None:
    """Schema-2 progress and a cells event, published by this test in the coordinator's
    and the aggregator's place with values no real job would give: exact counts and
    re-queues, holdings, failed units with their errors, and the live cell map with
    samples done / needed, failures and bound vs ε."""
    import threading

    from scipy.stats import beta

    from bpicert.shared.mc.pipeline import parse_spec

    cluster.router()
    url = start_dashboard(procs, "--connect", cluster.endpoint, "--poll", "0.25")
    spec_text = SMOKE.read_text()
    spec = parse_spec(spec_text)
    job_id = "smoke-0123abcd-0a0b0c"
    cells = [
        {"cell": 0, "fidelity": "lfm", "controller": "bpi", "n": 8, "failures": 0},
        {"cell": 1, "fidelity": "lfm", "controller": "bpi", "n": 4, "failures": 1},
        {"cell": 0, "fidelity": "lfm", "controller": "pi", "n": 0, "failures": 0},
        {"cell": 1, "fidelity": "lfm", "controller": "pi", "n": 8, "failures": 3},
    ]
    event = m.Progress(
        job_id=job_id,
        name="smoke",
        state="running",
        units_done=4,
        units_total=9,
        units_leased=2,
        units_queued=2,
        units_failed=1,
        samples_done=20,
        samples_total=32,
        requeued=3,
        holdings=(
            m.Holding(
                worker_id="w-a", units=2, listed=("sim/c000/lfm/pi/k00", "sim/c001/lfm/pi/k01")
            ),
        ),
        failed_units=(
            m.FailedAttempt(
                unit_id="sim/c001/lfm/bpi/k01",
                error="RuntimeError: boom",
                attempts=3,
                failures=3,
                final=True,
            ),
        ),  # fmt: skip
        spec=spec_text,
    ).to_bytes()
    cells_event = m.CellsProgress(
        job_id=job_id,
        aggregator="a1",
        cells=tuple(m.CellCount(cell_id=f"c{c['cell']:03d}", **c) for c in cells),
    ).to_bytes()
    session = cluster.session
    token = session.liveliness().declare_token(cluster.keys.worker_token("w-a"))
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            session.put(cluster.keys.events(job_id), event)
            session.put(cluster.keys.cell_events(job_id), cells_event)
            stop.wait(0.2)

    pub = threading.Thread(target=publish)
    pub.start()
    try:
        p = page.page
        p.goto(url)
        wait_page(
            p, "() => document.querySelectorAll('[data-live] rect.cell').length === 4", timeout=30
        )
        assert [cell(p, job_id, k) for k in ("queued", "leased", "done", "failed")] == [
            "2",
            "2",
            "4",
            "1",
        ]
        assert cell(p, job_id, "requeued") == "3"
        assert "RuntimeError: boom" in p.locator("table.failed").inner_text()
        wait_page(
            p,
            "() => (document.querySelector('table.workers')?.textContent || '')"
            ".includes('sim/c000/lfm/pi/k00')",
            timeout=10,
        )
        level = 1 - spec.delta_cell
        for c in cells:
            panel = p.locator(f"[data-live='{c['fidelity']}/{c['controller']}'] rect.cell")
            for i in range(panel.count()):
                panel.nth(i).hover()
                title, rows = tip_rows_of(p)
                if title.startswith(f"cell {c['cell']} "):
                    break
            assert rows["n"].startswith(f"{c['n']} of {spec.samples_per_cell} ")
            assert rows["failures"] == str(c["failures"])
            n, k = c["n"], c["failures"]
            # the certificate's one-sided upper bound at 1 − δ_cell (docs/statistics.md §3)
            hi = 1.0 if n == 0 or k == n else float(beta.ppf(level, k + 1, n - k))
            shown = float(rows["bound"].split()[0])
            assert shown == pytest.approx(hi, rel=1e-3), (c, rows["bound"])
            assert rows["bound"].endswith(f"ε = {spec.certify.epsilon:g}")
        assert page.errors == []
        page.screenshot("dashboard-live-map", full_page=True)
    finally:
        stop.set()
        pub.join(5)
        token.undeclare()


def tip_rows_of(page: Any) -> tuple[str, dict[str, str]]:
    tip = page.locator("#tip")
    rows = {
        tr.get_attribute("data-k"): tr.locator("td").inner_text() for tr in tip.locator("tr").all()
    }
    return tip.locator(".tip-title").inner_text(), rows


def test_the_aggregator_tally_counts_fresh_results_once_and_bounds_each_event() -> None:
    """services/cell_tally.py without a network: counts per cell from the ``passed``
    column, only the fresh units of a message, at most one event per job every
    ``EVERY_S``, changed cells first and ``REFRESH`` others in turn, the last changes of a
    closed job flushed once."""
    import numpy as np

    from bpicert.services.cell_tally import EVERY_S, IDLE_S, REFRESH, CellTally

    t = CellTally("ab12")
    passed = np.array([True, False, True, True, False, False])
    units = [("sim/c000/lfm/bpi/k00", 2), ("sim/c001.2/lfm/pi/k00", 3), ("lmi/b00", 0),
             ("sim/c000/lfm/bpi/k01", 1)]  # fmt: skip
    t.add(JOB, units, passed, fresh={u for u, _ in units} - {"sim/c000/lfm/bpi/k01"})
    (ev,) = t.due(100.0, 1.0)
    got = {(c.cell, c.cell_id, c.controller): (c.n, c.failures) for c in ev.cells}
    assert got == {(0, "c000", "bpi"): (2, 1), (1, "c001.2", "pi"): (3, 1)}
    assert list(t.due(100.0 + EVERY_S / 2, 1.0)) == []  # rate-limited
    assert list(t.due(100.0 + EVERY_S, 1.0)) == []  # nothing changed: idle cadence
    (idle,) = t.due(100.0 + IDLE_S, 1.0)
    assert len(idle.cells) == 2 and idle.seq == 2
    # many cells: one event carries the changed ones and REFRESH others, never all
    many = [(f"sim/c{i:03d}/lfm/bpi/k00", 1) for i in range(3 * REFRESH)]
    t.add(JOB, many, np.ones(len(many), bool), fresh={u for u, _ in many})
    (ev,) = t.due(200.0, 1.0)
    # (c000 × BPI was known already: counted on, not added)
    assert len(ev.cells) == len(many) + 1 and ev.cells_known == len(many) + 1
    assert (ev.cells[0].cell_id, ev.cells[0].n, ev.cells[0].failures) == ("c000", 3, 1)
    t.add(JOB, many[:1], np.zeros(1, bool), fresh={many[0][0]})
    (ev,) = t.due(200.0 + EVERY_S, 1.0)
    assert (ev.cells[0].cell_id, ev.cells[0].failures) == ("c000", 2)
    assert len(ev.cells) == 1 + REFRESH  # the changed cell, then REFRESH others in turn
    t.add(JOB, many[1:2], np.zeros(1, bool), fresh={many[1][0]})
    t.drop(JOB)
    (last,) = t.due(200.0 + EVERY_S + 0.01, 1.0)  # closing: flushed at once, then gone
    assert any(c.cell_id == "c001" and c.failures == 1 for c in last.cells)
    assert list(t.due(1000.0, 1.0)) == [] and t.jobs == {}
    # what it publishes decodes as the dashboard reads it
    from bpicert.services.web.feed import cells_update

    assert cells_update(last.to_bytes())[0] == JOB
