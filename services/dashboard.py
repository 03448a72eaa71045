"""``bpicert dashboard``: a read-only web view of a running cluster (docs/report.md §4).

A Starlette app served by uvicorn. It holds no Zenoh code of its own: the
:class:`~bpicert.services.web.feed.Feed` subscribes to progress events and liveliness and
polls status on its own thread, and hands everything to the
:class:`~bpicert.services.web.view.ClusterView` on the event loop; the page polls
``/api/state`` (JSON) once a second and draws it with the report's plotting code.

Every route is a GET: the dashboard can neither submit nor cancel, and under the
production ACL it connects with the ``dashboard`` role (deploy/zenoh/client-dashboard.json5),
which the router lets read status, events and presence only. Finished jobs link to their
``report.html`` when the certificate directory the coordinator names — or
``--certificates ROOT/<job-id>`` — is readable from this host; a missing ``report.html``
is made once (in a cache directory of the dashboard's, never in the certificate) and
served from there.
"""

from __future__ import annotations

import asyncio
import contextlib
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bpicert.services import messages as m
from bpicert.services.config import Settings
from bpicert.services.web.view import ClusterView

__all__ = ["DashboardOptions", "create_app", "run_dashboard", "page_html"]


@dataclass(frozen=True)
class DashboardOptions:
    host: str = "127.0.0.1"
    port: int = 8050
    poll: float = 1.0
    #: roots where certificates may be found as ROOT/<job-id> (beside the path in status)
    certificates: tuple[Path, ...] = ()
    cache: Path | None = None
    endpoints: tuple[str, ...] = field(default_factory=tuple)


def page_html() -> str:
    """The dashboard page: styles and scripts inline (one request, works behind any proxy)."""
    from bpicert.shared.report.assets import asset

    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        "<link rel='icon' href='data:,'>"
        "<title>bpicert dashboard</title>"
        f"<style>{asset('bpicert.css')}</style></head><body><div id='app'></div>"
        f"<script>{asset('plot.js')}</script><script>{asset('dashboard.js')}</script>"
        "</body></html>\n"
    )


def _certificate_dir(job: dict[str, Any], roots: tuple[Path, ...]) -> Path | None:
    """Where this host can read the job's certificate, or None."""
    candidates = []
    if job.get("certificate"):
        candidates.append(Path(job["certificate"]))
    candidates += [r / job["job_id"] for r in roots]
    for c in candidates:
        try:
            if (c / "regions.parquet").is_file() and (c / "job.toml").is_file():
                return c
        except OSError:
            continue
    return None


class _Reports:
    """Find or make each finished job's report.html (one build at a time, built once)."""

    def __init__(self, roots: tuple[Path, ...], cache: Path) -> None:
        self.roots = roots
        self.cache = cache
        self.lock = asyncio.Lock()

    def available(self, job: dict[str, Any]) -> bool:
        return job.get("state") == "done" and _certificate_dir(job, self.roots) is not None

    async def path(self, job: dict[str, Any]) -> Path | None:
        cert = _certificate_dir(job, self.roots)
        if cert is None:
            return None
        if (cert / "report.html").is_file():
            return cert / "report.html"
        out = self.cache / job["job_id"]
        if (out / "report.html").is_file():
            return out / "report.html"
        async with self.lock:
            if not (out / "report.html").is_file():
                await asyncio.to_thread(_build_report, cert, out)
        return out / "report.html"


def _build_report(cert: Path, out: Path) -> None:
    from bpicert.shared.mc.certificate import read_certificate
    from bpicert.shared.report.html import write_html_report

    write_html_report(read_certificate(cert), out)


def create_app(
    settings: Settings, options: DashboardOptions, *, view: ClusterView | None = None
) -> Any:
    """The ASGI app; its lifespan starts the feed and closes it (and its session)."""
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response
    from starlette.routing import Route

    from bpicert.services.web.feed import Feed

    view = view or ClusterView()
    view.endpoint = view_endpoint(settings)
    view.namespace = settings.namespace
    cache_ctx = (
        contextlib.nullcontext(str(options.cache))
        if options.cache is not None
        else tempfile.TemporaryDirectory(prefix="bpicert-dashboard-")
    )
    page = page_html()

    @contextlib.asynccontextmanager
    async def lifespan(app: Any) -> AsyncIterator[None]:
        with cache_ctx as cache:
            Path(cache).mkdir(parents=True, exist_ok=True)
            app.state.reports = _Reports(options.certificates, Path(cache))
            feed = Feed(settings, view, asyncio.get_running_loop(), poll=options.poll)
            feed.start()
            app.state.feed = feed
            try:
                yield
            finally:
                await asyncio.to_thread(feed.close)

    async def index(request: Request) -> Response:
        return HTMLResponse(page, headers={"Cache-Control": "no-store"})

    async def state(request: Request) -> Response:
        snap = view.snapshot()
        reports: _Reports = request.app.state.reports
        for job in snap["jobs"]:
            job["report"] = f"report/{job['job_id']}" if reports.available(job) else None
        return JSONResponse(snap, headers={"Cache-Control": "no-store"})

    async def report(request: Request) -> Response:
        job_id = request.path_params["job_id"]
        try:
            m.job_id("job_id", job_id)
        except m.MessageError:
            return Response("not a job id\n", status_code=404, media_type="text/plain")
        job = next((j for j in view.snapshot()["jobs"] if j["job_id"] == job_id), None)
        if job is None or job["state"] != "done":
            return Response(
                "no finished job of that id\n", status_code=404, media_type="text/plain"
            )
        path = await request.app.state.reports.path(job)
        if path is None:
            return Response(
                "the certificate is not readable from the dashboard's host\n",
                status_code=404,
                media_type="text/plain",
            )
        return FileResponse(path, media_type="text/html")

    async def health(request: Request) -> Response:
        return JSONResponse({"ok": True, "connected": view.connected})

    routes = [
        Route("/", index),
        Route("/api/state", state),
        Route("/report/{job_id}", report),
        Route("/healthz", health),
    ]
    return Starlette(routes=routes, lifespan=lifespan)


def run_dashboard(settings: Settings, options: DashboardOptions) -> int:
    """Serve until SIGINT/SIGTERM (uvicorn's handlers), then close the feed's session."""
    import uvicorn

    app = create_app(settings, options)
    config = uvicorn.Config(
        app,
        host=options.host,
        port=options.port,
        log_level="warning",
        lifespan="on",
        access_log=False,
        # open page polls end with the server; don't wait on keep-alive connections
        timeout_graceful_shutdown=3,
    )
    server = uvicorn.Server(config)
    host = f"[{options.host}]" if ":" in options.host else options.host
    print(f"dashboard on http://{host}:{options.port}/ ({view_endpoint(settings)})", flush=True)
    server.run()
    return 0


def view_endpoint(settings: Settings) -> str:
    return ", ".join(settings.connect) or str(settings.config_file)
