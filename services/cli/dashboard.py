"""``bpicert dashboard``: the read-only web view of a cluster (docs/report.md §4).

Only click at import time; starlette, uvicorn and zenoh load inside the command.
"""

from __future__ import annotations

from pathlib import Path

import click

from bpicert.services.cli.cluster import _settings, _zenoh_options

__all__ = ["dashboard", "parse_listen"]

DEFAULT_LISTEN = "127.0.0.1:8050"


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) -> (host, port); a SpecError names --listen."""
    from bpicert.shared.errors import SpecError

    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise SpecError("--listen", text, "HOST:PORT, e.g. 127.0.0.1:8050 (port 1–65535)")
    return host, int(port)


def _check_free(host: str, port: int, text: str) -> None:
    """Refuse an address that is taken or not ours before starting anything."""
    import socket

    from bpicert.shared.errors import SpecError

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as exc:
        raise SpecError("--listen", text, f"an address of this host ({exc})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise SpecError("--listen", text, f"a free address to listen on ({exc})") from None


@click.command("dashboard")
@_zenoh_options
@click.option(
    "--listen",
    default=DEFAULT_LISTEN,
    show_default=True,
    metavar="HOST:PORT",
    help="Where the web server listens (loopback by default: put a proxy in front for others).",
)
@click.option(
    "--certificates",
    "certificates",
    multiple=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="The aggregator's output root as this host sees it (repeatable): finished jobs "
    "link to ROOT/<job-id>/report.html.",
)
@click.option(
    "--poll",
    default=1.0,
    show_default=True,
    type=float,
    help="Seconds between status queries to the coordinator.",
)
def dashboard(
    connect: tuple[str, ...],
    config_file: str | None,
    namespace: str,
    listen: str,
    certificates: tuple[Path, ...],
    poll: float,
) -> int:
    """Serve a read-only web view of the cluster: jobs, workers, failures, live cell maps."""
    from bpicert.services.dashboard import DashboardOptions, run_dashboard
    from bpicert.shared.errors import SpecError

    if not 0.1 <= poll <= 60:
        raise SpecError("--poll", poll, "seconds in [0.1, 60]")
    host, port = parse_listen(listen)
    settings = _settings(connect, config_file, namespace)
    _check_free(host, port, listen)
    if host not in ("127.0.0.1", "localhost", "::1"):
        click.echo(
            f"warning: listening on {host}: anyone who reaches it can read the dashboard",
            err=True,
        )
    opts = DashboardOptions(host=host, port=port, poll=poll, certificates=tuple(certificates))
    return run_dashboard(settings, opts)
