"""What every bpicert daemon does around its serve loop: start, connect, let go.

The router, coordinator, aggregator and worker processes all start the same way — die
with the embedded cluster's parent, log as their component, turn SIGTERM/SIGINT into a
stop event the serve loop polls (a signal handler must not close anything itself) —
and the three client daemons then open their session the same way, waiting for a router
that is not up yet and logging that they do.
"""

from __future__ import annotations

import os
import signal
import threading
from typing import TYPE_CHECKING, Any

from bpicert.services.config import Settings, die_with_parent, open_session
from bpicert.services.logs import Log

if TYPE_CHECKING:
    import zenoh

__all__ = ["start_daemon", "stop_on_signals", "daemon_session", "undeclare_quietly"]


def stop_on_signals(stop: threading.Event, *signals: signal.Signals) -> None:
    """Set ``stop`` when one of ``signals`` arrives — from a thread, not the handler.

    A Python signal handler runs in the main thread between two bytecodes, possibly
    inside ``Event.set``/``Event.wait`` of that same thread, which hold the event's
    non-reentrant lock: a handler calling ``stop.set()`` then deadlocks the daemon on a
    second signal (seen: a coordinator that got SIGTERM three times while its parent
    died hung in nested ``Event.set``). So the handler only writes a byte to a pipe
    (no lock taken) and a watcher thread sets the event.
    """
    r, w = os.pipe()
    os.set_blocking(w, False)

    def watch() -> None:
        os.read(r, 1)
        stop.set()

    def handler(_signum: int, _frame: Any) -> None:
        try:
            os.write(w, b"\0")
        except OSError:  # the pipe is full: the watcher has been woken already
            pass

    threading.Thread(target=watch, name="signals", daemon=True).start()
    for sig in signals:
        signal.signal(sig, handler)


#: the numerical libraries' thread pools: one worker process per core, and a daemon's
#: numerics are small (a unit's batch, a merge); a pool of threads per core on top only
#: spins on cores the workers need (oversubscription halves a 2-core machine's
#: throughput). setdefault: an operator can still choose otherwise
_SINGLE_THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
)


def single_threaded_numerics() -> None:
    """One thread per numerical library, unless the environment says otherwise; before
    numpy is first imported (it reads these once)."""
    for var in _SINGLE_THREAD_ENV:
        os.environ.setdefault(var, "1")


def start_daemon(component: str) -> tuple[Log, threading.Event]:
    """Set up a daemon process: its logger, and the event SIGTERM/SIGINT set.

    Call it first thing in the process (before connecting), so a cluster parent that
    dies meanwhile still takes the daemon with it.
    """
    single_threaded_numerics()
    die_with_parent()
    log = Log(component)
    stop = threading.Event()
    stop_on_signals(stop, signal.SIGTERM, signal.SIGINT)
    return log, stop


def daemon_session(settings: Settings, log: Log, stop: threading.Event) -> zenoh.Session:
    """Open the daemon's client session, retrying while no router answers.

    Each retry logs ``router-unreachable``; a stop requested meanwhile ends the wait with
    a :class:`~bpicert.shared.errors.TransportError`. The caller closes the session
    however its serve loop ends (``with ... as session`` does).
    """
    return open_session(
        settings,
        should_stop=stop.is_set,
        on_retry=lambda d, e: log.warning("router-unreachable", retry_s=d),
    )


def undeclare_quietly(token: Any) -> None:
    """Withdraw a liveliness token on the way out; a session already gone is no error."""
    try:
        token.undeclare()
    except Exception:
        pass
