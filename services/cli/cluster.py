"""Service commands: run (embedded cluster), submit, status, cancel and the daemons.

Only click is imported at module level; everything else inside the command bodies, so
``bpicert --help`` stays fast.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _zenoh_options(fn: Callable[..., Any]) -> Callable[..., Any]:
    fn = click.option(
        "--namespace",
        default="default",
        show_default=True,
        help="Key prefix bpicert/<NS>/ (separates deployments on one router).",
    )(fn)
    fn = click.option(
        "--config",
        "config_file",
        type=click.Path(dir_okay=False),
        help="Zenoh JSON5 config (TLS, auth...), e.g. from deploy/zenoh/.",
    )(fn)
    fn = click.option(
        "--connect",
        multiple=True,
        metavar="ENDPOINT",
        help=f"Router endpoint (repeatable; default {DEFAULT_ENDPOINT}).",
    )(fn)
    return fn


def _settings(connect: tuple[str, ...], config_file: str | None, namespace: str) -> Any:
    from bpicert.services.config import Settings

    if not connect and config_file is None:
        connect = (DEFAULT_ENDPOINT,)
    return Settings(
        connect=tuple(connect),
        config_file=Path(config_file) if config_file else None,
        namespace=namespace,
    )


@contextmanager
def _operator_session(
    connect: tuple[str, ...], config_file: str | None, namespace: str, timeout: float = 10.0
) -> Iterator[tuple[Any, Any, str]]:
    """A short-lived session for one operator command (``timeout`` s to reach a router),
    its keys, and the router it goes through (for error messages)."""
    from bpicert.services.config import open_session

    _positive("--timeout", timeout)
    settings = _settings(connect, config_file, namespace)
    router = ", ".join(settings.connect) or f"the routers of {settings.config_file}"
    with open_session(settings, max_wait=timeout) as session:
        yield session, settings.keys, router


def _timeout_option(fn: Callable[..., Any]) -> Callable[..., Any]:
    return click.option(
        "--timeout",
        default=10.0,
        show_default=True,
        type=float,
        help="Seconds to wait for a router, and then for the coordinator's answer.",
    )(fn)


def _positive(name: str, value: float) -> None:
    from bpicert.shared.errors import SpecError

    if not value > 0:
        raise SpecError(name, value, "a number > 0")


@click.command("router")
@click.option(
    "--listen",
    multiple=True,
    metavar="ENDPOINT",
    help=f"Endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT}).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False),
    help="Zenoh JSON5 router config (TLS, ACL...).",
)
def router(listen: tuple[str, ...], config_file: str | None) -> int:
    """Run a Zenoh router (router mode, multicast scouting off)."""
    from bpicert.services.config import Settings
    from bpicert.services.router import run_router

    if not listen and config_file is None:
        listen = (DEFAULT_ENDPOINT,)
    settings = Settings(
        listen=tuple(listen), config_file=Path(config_file) if config_file else None
    )
    return run_router(settings)


@click.command("coordinator")
@_zenoh_options
@click.option(
    "--state",
    "state_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Directory of the durable ledger (SQLite WAL).",
)
@click.option(
    "--lease-seconds",
    default=30.0,
    show_default=True,
    type=float,
    help="Lease duration; workers renew at a quarter of it.",
)
@click.option(
    "--max-attempts",
    default=3,
    show_default=True,
    type=int,
    help="Failed attempts after which a unit (and its job) fails.",
)
@click.option(
    "--max-work", default=None, type=float, help="Reject specs whose estimated work exceeds this."
)
@click.option(
    "--lost-grace",
    default=None,
    type=float,
    help="Seconds a vanished worker may take to reconnect before its units count a failed "
    "attempt [default: max(10, lease)].",
)
def coordinator(
    connect: tuple[str, ...],
    config_file: str | None,
    namespace: str,
    state_dir: str,
    lease_seconds: float,
    max_attempts: int,
    max_work: float | None,
    lost_grace: float | None,
) -> int:
    """Run the coordinator (job queue and ledger)."""
    from bpicert.services.coordinator import CoordinatorOptions, run_coordinator
    from bpicert.shared.errors import SpecError
    from bpicert.shared.files import check_output_dir

    check_output_dir("--state", state_dir)
    _positive("--lease-seconds", lease_seconds)
    if max_attempts < 1:
        raise SpecError("--max-attempts", max_attempts, "an integer >= 1")
    opts = CoordinatorOptions(
        state_dir=Path(state_dir),
        lease_seconds=lease_seconds,
        max_attempts=max_attempts,
        max_work=max_work,
        lost_grace=lost_grace,
    )
    return run_coordinator(_settings(connect, config_file, namespace), opts)


@click.command("worker")
@_zenoh_options
@click.option(
    "--concurrency",
    default=1,
    show_default=True,
    type=int,
    help="Worker processes to start (spawned, one session each).",
)
@click.option(
    "--compute",
    default=None,
    metavar="MODULE:FUNC",
    help="Unit function (spec, unit_id) -> pyarrow.Table "
    "[default: bpicert.shared.mc.work:compute_unit].",
)
@click.option(
    "--max-units",
    default=256,
    show_default=True,
    type=int,
    help="Most units held leased ahead (when units are short).",
)
@click.option("--pool-fd", default=None, type=int, hidden=True)
def worker(
    connect: tuple[str, ...],
    config_file: str | None,
    namespace: str,
    concurrency: int,
    compute: str | None,
    max_units: int,
    pool_fd: int | None,
) -> int:
    """Run worker processes that lease and compute units."""
    from bpicert.services.worker import DEFAULT_COMPUTE, WorkerOptions, run_workers
    from bpicert.shared.errors import SpecError

    if not 1 <= concurrency <= 1024:
        raise SpecError("--concurrency", concurrency, "an integer in [1, 1024]")
    if not 1 <= max_units <= 1024:
        raise SpecError("--max-units", max_units, "an integer in [1, 1024]")
    if pool_fd is not None:
        from bpicert.services.pool import check_socket_fd

        if concurrency != 1:
            raise SpecError("--pool-fd", pool_fd, "a single worker process (--concurrency 1)")
        check_socket_fd("--pool-fd", pool_fd)
    opts = WorkerOptions(
        concurrency=concurrency,
        compute=compute or DEFAULT_COMPUTE,
        max_units=max_units,
        pool_fd=pool_fd,
    )
    return run_workers(_settings(connect, config_file, namespace), opts)


@click.command("pool", hidden=True)
@click.option("--fd", "fds", multiple=True, type=int, required=True)
@click.option("--compute", default=None, metavar="MODULE:FUNC")
def pool(fds: tuple[int, ...], compute: str | None) -> int:
    """The embedded cluster's warm compute process: one servant per worker's socket."""
    from bpicert.services.pool import run_pool
    from bpicert.services.worker import DEFAULT_COMPUTE

    return run_pool(list(fds), compute or DEFAULT_COMPUTE)


@click.command("aggregator")
@_zenoh_options
@click.option(
    "--out",
    "out",
    required=True,
    type=click.Path(file_okay=False),
    help="Root directory: certificates go to ROOT/<job-id>/.",
)
def aggregator(connect: tuple[str, ...], config_file: str | None, namespace: str, out: str) -> int:
    """Run the aggregator (persists results, writes certificates)."""
    from bpicert.services.aggregator import AggregatorOptions, run_aggregator
    from bpicert.shared.files import check_output_dir

    check_output_dir("--out", out)
    return run_aggregator(
        _settings(connect, config_file, namespace), AggregatorOptions(out=Path(out))
    )


def _read_spec(path: str) -> tuple[Any, str]:
    """The spec and its text, refused (one line, exit 2) if unreadable, over the size of a
    submit message, invalid, or bigger than a job may be — before anything starts."""
    from bpicert.services.limits import check_job, check_spec_size
    from bpicert.shared.errors import SpecError

    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError("JOB", path, f"a readable UTF-8 TOML file ({exc})") from exc
    check_spec_size(text, path)
    from bpicert.shared.mc.spec import parse_spec

    spec = parse_spec(text, source=path)
    check_job(spec)
    return spec, text


@click.command("submit")
@_zenoh_options
@click.argument("job", type=click.Path(dir_okay=False))
@click.option("--wait", is_flag=True, help="Show progress until the job ends; print the path.")
@_timeout_option
def submit(
    connect: tuple[str, ...],
    config_file: str | None,
    namespace: str,
    job: str,
    wait: bool,
    timeout: float,
) -> int:
    """Submit JOB.toml to a running coordinator and print the job id."""
    from bpicert.services import client

    _, text = _read_spec(job)  # client-side validation, same errors as the coordinator's
    with _operator_session(connect, config_file, namespace, timeout) as (session, keys, router):
        reply = client.submit(session, keys, text, source=job, router=router, timeout=timeout)
        click.echo(reply.job_id)
        if not wait:
            return 0
        from bpicert.services.progress import follow_job

        final = follow_job(session, keys, reply.job_id)
    if final.state != "done":
        click.echo(f"error: job {final.job_id} {final.state}: {final.reason}", err=True)
        return 1
    click.echo(final.certificate)
    return 0


@click.command("status")
@_zenoh_options
@click.argument("job_id", required=False)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@_timeout_option
def status(
    connect: tuple[str, ...],
    config_file: str | None,
    namespace: str,
    job_id: str | None,
    as_json: bool,
    timeout: float,
) -> int:
    """Show the status of one job, or of all jobs."""
    import json

    from bpicert.services import client
    from bpicert.services import messages as m

    if job_id is not None:
        m.job_id("JOB_ID", job_id)
    with _operator_session(connect, config_file, namespace, timeout) as (session, keys, router):
        reply = client.status_reply(session, keys, job_id, router=router, timeout=timeout)
    jobs = reply.jobs
    if as_json:
        click.echo(json.dumps([j.to_obj() for j in jobs], indent=1))
        return 0
    for j in jobs:
        extra = j.certificate if j.state == "done" else (j.reason or "")
        busy = f"{j.units_queued} queued, {j.units_leased} leased"
        if j.units_skipped:
            busy += f", {j.units_skipped} skipped"
        click.echo(
            f"{j.job_id}  {j.state:<8}  {j.units_done}/{j.units_total} units ({busy})  "
            f"{j.samples_done}/{j.samples_total} samples  {extra}".rstrip()
        )
    if not jobs:
        click.echo("no jobs")
    click.echo(f"{reply.workers} worker(s) connected", err=True)
    return 0


@click.command("cancel")
@_zenoh_options
@click.argument("job_id")
@_timeout_option
def cancel(
    connect: tuple[str, ...], config_file: str | None, namespace: str, job_id: str, timeout: float
) -> int:
    """Cancel a job: no more units are handed out (a job already ended keeps its state)."""
    from bpicert.services import client
    from bpicert.services import messages as m

    m.job_id("JOB_ID", job_id)
    with _operator_session(connect, config_file, namespace, timeout) as (session, keys, router):
        reply = client.cancel(session, keys, job_id, router=router, timeout=timeout)
    click.echo(f"{job_id} {reply.state}")
    if not reply.changed:
        click.echo(f"note: {job_id} had already ended ({reply.state}); nothing changed", err=True)
    return 0


def _summary(cert_dir: Path) -> str:
    """Verdict counts per fidelity x controller (the report's summary; no figures)."""
    from bpicert.shared.mc.pipeline import read_certificate

    data = read_certificate(cert_dir)
    try:
        from bpicert.shared.report.summary import summarize
    except ImportError:
        counts = data.regions_df["verdict"].value_counts()
        return f"{len(data.regions)} regions: " + ", ".join(
            f"{counts.get(v, 0)} {v}" for v in ("certified", "violated", "inconclusive")
        )
    lines = []
    for c in summarize(data)["counts"]:
        lines.append(
            f"{c['fidelity']}/{c['controller']}: {c['certified']} certified, "
            f"{c['violated']} violated, {c['inconclusive']} inconclusive of {c['cells']} "
            f"cells; LMI certified {c['lmi_certified']}"
        )
    return "\n".join(lines)


@click.command("run")
@click.argument("job", type=click.Path(dir_okay=False))
@click.option("--workers", default=None, type=int, help="Worker processes [default: cores].")
@click.option(
    "--in-process",
    is_flag=True,
    help="Compute every unit in this process, no cluster (the same certificate).",
)
@click.option(
    "--out",
    default=None,
    type=click.Path(file_okay=False),
    help="Certificate directory [default: certificates/<job name>/].",
)
@click.option(
    "--state",
    "state_dir",
    default=None,
    type=click.Path(file_okay=False),
    help="Keep the coordinator's ledger here [default: a temp dir].",
)
@click.option(
    "--logs",
    "log_dir",
    default=None,
    type=click.Path(file_okay=False),
    help="Keep the daemons' logs here [default: kept only if the job fails].",
)
@click.option("--lease-seconds", default=None, type=float, hidden=True)
@click.option("--compute", default=None, hidden=True)
def run(
    job: str,
    workers: int | None,
    in_process: bool,
    out: str | None,
    state_dir: str | None,
    log_dir: str | None,
    lease_seconds: float | None,
    compute: str | None,
) -> int:
    """Run JOB.toml on an embedded local cluster and write its certificate."""
    import signal

    from bpicert.services.daemon import single_threaded_numerics
    from bpicert.shared.errors import SpecError

    single_threaded_numerics()  # as in every worker: the same numerics, no idle BLAS pool
    early = None
    if not in_process:
        signal.signal(signal.SIGTERM, _interrupt)  # so that the pool started next is removed
        early = _start_pool_early(workers, out, state_dir, log_dir, lease_seconds, compute)
    try:
        spec, text = _read_spec(job)
        if in_process and (
            workers is not None or state_dir or log_dir or lease_seconds is not None
        ):
            raise SpecError(
                "--in-process", "with --workers/--state/--logs", "either one or the other"
            )
        n = workers if workers is not None else (os.cpu_count() or 1)
        if not 1 <= n <= 256:
            raise SpecError("--workers", n, "an integer in [1, 256]")
        dest = Path(out) if out else Path("certificates") / spec.name
        dest = dest.absolute()
        from bpicert.shared.files import check_output_dir

        check_output_dir("--out", dest.parent, shown=out or dest)
        if state_dir is not None:
            check_output_dir("--state", state_dir)
        dest.parent.mkdir(parents=True, exist_ok=True)
        if dest.exists() and not (dest / "job.toml").is_file():
            raise SpecError("--out", str(dest), "a new path or an existing certificate to replace")
        signal.signal(signal.SIGTERM, _interrupt)
        if in_process:
            path = _run_in_process(spec, dest, compute)
        else:
            logs = Path(log_dir).absolute() if log_dir else None
            if early is not None and early[1].parent != dest.parent:
                _discard(early)  # not where this certificate goes (cannot happen: a safeguard)
                early = None
            path = _run_cluster(job, text, n, dest, state_dir, logs, lease_seconds, compute, early)
    except BaseException:
        if early is not None and early[0].procs and not early[0].stopping:
            _discard(early)  # refused before the cluster started: nothing of it is left
        raise
    click.echo(str(path))
    click.echo(_summary(path))
    return 0


def _interrupt(signum: int, _frame: Any) -> None:
    """SIGTERM as ^C: the run stops its cluster and removes what it made."""
    raise KeyboardInterrupt


def _start_pool_early(
    workers: int | None,
    out: str | None,
    state_dir: str | None,
    log_dir: str | None,
    lease_seconds: float | None,
    compute: str | None,
) -> tuple[Any, Path] | None:
    """The embedded cluster's compute pool, spawned before the spec is read: it is the
    slowest process to start (about a second of imports and compiled kernels) and
    needs nothing from the spec, so it warms up while the spec is parsed and checked.
    Only where the run's work directory can go without creating anything (the
    destination's parent exists); a refused spec stops it and leaves nothing."""
    import secrets
    import tempfile

    n = workers if workers is not None else (os.cpu_count() or 1)
    if not 2 <= n <= 256:
        return None
    parent = Path(out).absolute().parent if out else Path("certificates").absolute()
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        return None
    from bpicert.services.cluster import LocalCluster

    try:
        work = Path(tempfile.mkdtemp(prefix=f".bpicert-run-{secrets.token_hex(3)}-", dir=parent))
    except OSError:  # the checks after the spec will say what is wrong with the path
        return None
    cluster = LocalCluster(
        workers=n,
        work_dir=work,
        state_dir=Path(state_dir) if state_dir else None,
        log_dir=Path(log_dir).absolute() if log_dir else None,
        lease_seconds=lease_seconds,
        compute=compute,
    )
    try:
        cluster.start_pool()
    except OSError:  # a log that cannot be opened, say: started again, and refused, later
        _discard((cluster, work))
        return None
    except BaseException:
        _discard((cluster, work))
        raise
    return cluster, work


def _discard(prepared: tuple[Any, Path]) -> None:
    import shutil

    cluster, work = prepared
    cluster.discard()  # its processes, and its logs when --logs put them elsewhere
    shutil.rmtree(work, ignore_errors=True)


def _run_cluster(
    job: str,
    text: str,
    n: int,
    dest: Path,
    state_dir: str | None,
    log_dir: Path | None,
    lease_seconds: float | None,
    compute: str | None,
    prepared: tuple[Any, Path] | None = None,
) -> Path:
    import secrets
    import shutil
    import tempfile

    from bpicert.services import client
    from bpicert.services.cluster import LocalCluster, move_certificate
    from bpicert.services.config import Settings, open_session
    from bpicert.services.progress import follow_job
    from bpicert.shared.errors import TransportError

    if prepared is not None:  # the pool already warming up (_start_pool_early)
        cluster, work = prepared
    else:
        # beside the destination, so the finished certificate is moved by a rename
        work = Path(
            tempfile.mkdtemp(prefix=f".bpicert-run-{secrets.token_hex(3)}-", dir=dest.parent)
        )
        cluster = LocalCluster(
            workers=n,
            work_dir=work,
            state_dir=Path(state_dir) if state_dir else None,
            log_dir=log_dir,
            lease_seconds=lease_seconds,
            compute=compute,
        )
    ok = False
    try:
        with cluster:
            click.echo(f"cluster: router {cluster.endpoint}, {n} worker(s)", err=True)
            settings = Settings(connect=(cluster.endpoint,))
            with open_session(settings, max_wait=15.0) as session:
                client.wait_service(
                    session, settings.keys.service_token("coordinator"), check=cluster.check
                )
                try:
                    reply = client.submit(
                        session, settings.keys, text, source=job, router=cluster.endpoint
                    )
                except TransportError:
                    cluster.check()  # a daemon that died explains the silence: say so
                    raise
                click.echo(
                    f"job {reply.job_id}: {reply.n_units} units, {reply.n_samples} samples",
                    err=True,
                )
                final = follow_job(session, settings.keys, reply.job_id, check=cluster.check)
                cluster.idle = final.state == "done"
        if final.state != "done" or final.certificate is None:
            raise TransportError(f"job {final.job_id} {final.state}: {final.reason}")
        path = move_certificate(Path(final.certificate), dest)
        ok = True
    finally:
        if ok:  # nothing of the run is left behind, so no path of it was ever printed
            shutil.rmtree(work, ignore_errors=True)
        elif log_dir is None:
            click.echo(f"logs kept in {cluster.log_dir}", err=True)
        if log_dir is not None:
            click.echo(f"logs in {log_dir}", err=True)
    return path


def _run_in_process(spec: Any, dest: Path, compute: str | None) -> Path:
    """The job in this process: the pipeline's run_local, the same certificate and the
    same progress and summary lines as on a cluster."""
    import secrets
    import shutil
    import tempfile
    import time
    from dataclasses import replace

    from bpicert.services import messages as m
    from bpicert.services.cluster import move_certificate
    from bpicert.services.progress import ProgressDisplay
    from bpicert.services.worker import load_compute
    from bpicert.shared.mc import work as work_mod
    from bpicert.shared.mc.pipeline import run_local, write_certificate

    fn = load_compute(compute) if compute else work_mod.compute_unit
    job_id = m.make_job_id(spec.name, spec.sha256, secrets.token_hex(3))
    if spec.refine.levels:  # the plan grows with the results: the probes are what is known
        probes = work_mod.first_units(spec)
        total, samples_total = len(probes), sum(u.n_samples for u in probes)
    else:
        groups = work_mod.plan_groups(spec)
        total, samples_total = sum(g.count for g in groups), sum(g.n_samples for g in groups)
    click.echo(f"in process: job {job_id}: {total} units, {samples_total} samples", err=True)
    display = ProgressDisplay(job_id)
    status = m.JobStatus(
        job_id=job_id, name=spec.name, state="running", units_total=total,
        units_queued=total, samples_total=samples_total, created=time.time(),
    )  # fmt: skip
    samples = 0

    def progress(unit: Any, done: int, known: int) -> None:
        nonlocal status, samples
        samples += unit.n_samples
        known = max(known, total)
        status = replace(
            status, units_total=known, units_done=done, units_queued=known - done,
            samples_done=samples, samples_total=max(status.samples_total, samples),
        )  # fmt: skip
        display.update(status, 1)

    try:
        cert = run_local(spec, progress=progress, stream=True, compute=fn)
        status = replace(status, state="merging")
        display.update(status, 1)
        work = Path(
            tempfile.mkdtemp(prefix=f".bpicert-run-{secrets.token_hex(3)}-", dir=dest.parent)
        )
        try:
            written = Path(write_certificate(cert, work / job_id, job_id=job_id))
            path = move_certificate(written, dest)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        status = replace(status, state="done", certificate=str(path))
    except BaseException:
        status = replace(status, state="failed")
        raise
    finally:
        display.close(status)
    return path
