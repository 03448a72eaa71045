"""``bpicert router``: a Zenoh session in router mode (the pure-Python default router)."""

from __future__ import annotations

from bpicert.services.config import Settings, make_config
from bpicert.services.daemon import start_daemon

__all__ = ["run_router"]


def run_router(settings: Settings) -> int:
    """Route until SIGTERM/SIGINT, then close the session (never exit with it open)."""
    import zenoh

    log, stop = start_daemon("router")
    try:
        session = zenoh.open(make_config(settings, mode="router"))
    except zenoh.ZError as exc:
        from bpicert.shared.errors import TransportError

        raise TransportError(f"router cannot listen on {list(settings.listen)}: {exc}") from exc
    try:
        log.info("ready", listen=list(settings.listen), zid=str(session.zid()))
        while not stop.wait(0.1):  # a stopping cluster waits for its router last
            pass
    finally:
        session.close()
        log.info("stopped")
    return 0
