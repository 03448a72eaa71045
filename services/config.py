"""Daemon settings and how flags / a config file become a :class:`zenoh.Config`.

Every bpicert daemon except the router is a Zenoh *client* with explicit connect
endpoints and multicast scouting off (docs/service.md §1): discovery is never implicit,
so two test clusters on one host cannot find each other by accident.
"""

from __future__ import annotations

import json
import os
import random
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bpicert.services.keys import Keys, validate_namespace
from bpicert.shared.errors import SpecError, TransportError

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "Settings",
    "make_config",
    "open_session",
    "die_with_parent",
    "validate_endpoint",
    "PDEATHSIG_ENV",
]

#: set by the embedded cluster to the parent's pid: a daemon then asks the kernel to
#: SIGTERM it when that parent dies, so `bpicert run` never leaves orphans behind.
PDEATHSIG_ENV = "BPICERT_PARENT_PID"


def validate_endpoint(text: str, field_name: str = "--connect") -> str:
    """Check a Zenoh locator such as ``tcp/127.0.0.1:7447``."""
    proto, sep, rest = text.partition("/")
    if not sep or proto not in {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream"} or not rest:
        raise SpecError(
            field_name, text, "a Zenoh endpoint such as tcp/127.0.0.1:7447 (tcp, udp, tls, quic)"
        )
    return text


@dataclass(frozen=True)
class Settings:
    """What every daemon needs to join the system: where, with which config, which namespace."""

    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    namespace: str = "default"
    listen: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        validate_namespace(self.namespace)
        for ep in self.connect:
            validate_endpoint(ep, "--connect")
        for ep in self.listen:
            validate_endpoint(ep, "--listen")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise SpecError("--config", str(self.config_file), "an existing Zenoh JSON5 file")

    @property
    def keys(self) -> Keys:
        return Keys(self.namespace)

    def to_json(self) -> dict[str, Any]:
        """Plain data, so settings can cross into a spawned process without pickling objects."""
        return {
            "connect": list(self.connect),
            "config_file": str(self.config_file) if self.config_file else None,
            "namespace": self.namespace,
            "listen": list(self.listen),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Settings:
        cf = data.get("config_file")
        return cls(
            connect=tuple(data.get("connect", ())),
            config_file=Path(cf) if cf else None,
            namespace=data.get("namespace", "default"),
            listen=tuple(data.get("listen", ())),
        )


def make_config(settings: Settings, *, mode: str = "client") -> zenoh.Config:
    """Build the Zenoh config: the file first (TLS, auth...), then the flags on top.

    The mode is the daemon's role (``router`` for the router, ``client`` otherwise) and
    always wins over the file, and multicast scouting is always off.
    """
    import zenoh

    if settings.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(settings.config_file))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise SpecError(
                "--config", str(settings.config_file), f"a valid Zenoh config ({exc})"
            ) from exc
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    return conf


def open_session(
    settings: Settings,
    *,
    mode: str = "client",
    should_stop: Callable[[], bool] = lambda: False,
    max_wait: float | None = None,
    on_retry: Callable[[float, Exception], None] | None = None,
) -> zenoh.Session:
    """Open a session, retrying with exponential backoff while no router is reachable.

    A client whose router is not up yet gets ``ZError: Unable to connect`` at once; a
    daemon started before its router must wait for it instead of dying.
    """
    import zenoh

    delay = 0.02
    t0 = time.monotonic()
    while True:
        try:
            return zenoh.open(make_config(settings, mode=mode))
        except zenoh.ZError as exc:
            waited = time.monotonic() - t0
            if should_stop() or (max_wait is not None and waited > max_wait):
                raise TransportError(_unreachable(settings, exc, waited)) from None
            if on_retry is not None:
                on_retry(delay, exc)
            time.sleep(delay * (0.5 + random.random()))
            # gently: a router started at the same moment listens within a second
            delay = min(delay * 1.5, 2.0)


def _unreachable(settings: Settings, exc: Exception, waited: float) -> str:
    from bpicert.services.rpc import zenoh_error_text

    where = ", ".join(settings.connect) or f"the endpoints of {settings.config_file}"
    first = settings.connect[0] if settings.connect else "ENDPOINT"
    return (
        f"cannot reach a Zenoh router at {where} within {waited:.1f} s "
        f"({zenoh_error_text(exc)}): is a router running at {where}? "
        f"(`bpicert router --listen {first}` starts one)"
    )


def die_with_parent() -> None:
    """If started by the embedded cluster, get SIGTERM when the parent process dies."""
    parent = os.environ.get(PDEATHSIG_ENV)
    if not parent:
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass
    # the parent may have died between fork and prctl
    if os.getppid() != int(parent):
        os.kill(os.getpid(), signal.SIGTERM)
