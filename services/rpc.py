"""Request/reply over Zenoh queries, and the serving side every daemon shares.

Client side: :func:`request` sends one control message with ``session.get`` and decodes
the single reply; no reply at all (nothing serves the key yet, or it timed out) raises
:class:`Unavailable`, which callers retry with backoff — right after connect a ``get``
legitimately returns zero replies. An error reply raises :class:`TransportError`.

Server side: Zenoh callbacks run on Zenoh's threads holding the GIL, and a daemon must
never block them or close anything from inside them. :class:`Inbox` therefore only
enqueues each query; the daemon's own thread takes them off, validates, handles and
replies (a ``Query`` can be answered from any thread), so the ledger has one owner.
Operator requests (status, cancel, submit) are served before the workers' traffic, so
they answer within a request or two of arriving however busy the daemon is.
"""

from __future__ import annotations

import itertools
import json
import queue
import random
import re
import time
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from bpicert.services.daemon import undeclare_quietly
from bpicert.services.logs import Log
from bpicert.services.messages import (
    MAX_CONTROL_BYTES,
    MAX_ERROR_CHARS,
    Message,
    MessageError,
    decode_reply,
    error_bytes,
)
from bpicert.shared.errors import BpicertError, TransportError

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "Unavailable",
    "Rejected",
    "request",
    "request_retry",
    "Inbox",
    "payload_bytes",
    "zenoh_error_text",
]

T = TypeVar("T", bound=Message)


class Unavailable(TransportError):
    """Nobody answered (not there yet, gone, or too slow). ``timed_out`` is true when a
    query waited its whole timeout — something may have received it — and false when
    Zenoh knew at once that nothing serves the key."""

    def __init__(self, text: str, *, timed_out: bool = False) -> None:
        super().__init__(text)
        self.timed_out = timed_out


class Rejected(TransportError):
    """The peer answered with an error reply (its text is the message)."""


_RUST_SOURCE = re.compile(r"\s*(at\s+)?\S*\.rs:\d+(:\d+)?\.?")


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error's message without the Rust source location it carries
    (``... at /root/.cargo/registry/src/.../orchestrator.rs:447.``)."""
    text = _RUST_SOURCE.sub("", str(exc)).strip().rstrip(".")
    return text or type(exc).__name__


def payload_bytes(payload: zenoh.ZBytes | None, limit: int) -> bytes:
    """The payload as bytes, refusing oversized ones before copying them."""
    if payload is None:
        return b""
    size = len(payload)
    if size > limit:
        raise MessageError("message", f"{size} bytes exceeds the limit of {limit}")
    return payload.to_bytes()


def request(
    session: zenoh.Session,
    key: str,
    msg: Message | None,
    reply_cls: type[T],
    *,
    timeout: float = 5.0,
    payload: bytes | None = None,
    attachment: bytes | None = None,
) -> T:
    """One query, one validated reply."""
    import zenoh

    body = payload if payload is not None else (msg.to_bytes() if msg is not None else b"")
    t0 = time.monotonic()
    replies = session.get(
        key,
        payload=body,
        attachment=attachment,
        timeout=timeout,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )
    for reply in replies:
        if reply.ok is not None:
            return decode_reply(reply.ok.payload.to_bytes(), reply_cls)
        err = reply.err
        text = err.payload.to_bytes().decode("utf-8", "replace") if err is not None else "?"
        try:
            text = str(json.loads(text).get("error", text))
        except (ValueError, AttributeError):
            pass
        raise Rejected(text[:MAX_ERROR_CHARS])
    timed_out = time.monotonic() - t0 >= 0.9 * timeout
    raise Unavailable(f"no reply from {key}", timed_out=timed_out)


def request_retry(
    session: zenoh.Session,
    key: str,
    msg: Message | None,
    reply_cls: type[T],
    *,
    timeout: float = 5.0,
    give_up_after: float | None = 30.0,
    should_stop: Callable[[], bool] = lambda: False,
    payload: bytes | None = None,
    attachment: bytes | None = None,
) -> T:
    """:func:`request`, retried with exponential backoff while nobody answers, for at most
    ``give_up_after`` s in all (each attempt's timeout is cut to what is left). The
    final :class:`Unavailable` says whether any attempt timed out."""
    delay = 0.02
    t0 = time.monotonic()
    timed_out = False
    while True:
        left = None if give_up_after is None else give_up_after - (time.monotonic() - t0)
        try:
            return request(
                session,
                key,
                msg,
                reply_cls,
                timeout=timeout if left is None else max(0.05, min(timeout, left)),
                payload=payload,
                attachment=attachment,
            )
        except Unavailable as exc:
            timed_out = timed_out or exc.timed_out
            left = None if give_up_after is None else give_up_after - (time.monotonic() - t0)
            if should_stop() or (left is not None and left <= 0):
                raise Unavailable(str(exc), timed_out=timed_out) from None
            pause = delay * (0.5 + random.random())
            time.sleep(pause if left is None else min(pause, left))
            delay = min(delay * 2, 0.5)


Handler = Callable[[bytes, Any], bytes]


#: queue priorities: operators first, then liveliness changes, then the workers' traffic
OPERATOR, PRESENCE, SERVICE = 0, 1, 2


class Inbox:
    """Queryables whose queries are queued, by priority, for one daemon thread to serve."""

    def __init__(self, session: zenoh.Session, log: Log) -> None:
        self.session = session
        self.log = log
        self.queue: queue.PriorityQueue[tuple[int, int, str, Any]] = queue.PriorityQueue()
        self._order = itertools.count()  # FIFO within a priority (and never compares queries)
        self.declared: list[Any] = []
        self.handlers: dict[str, tuple[Handler, int]] = {}

    def _put(self, priority: int, name: str, obj: Any) -> None:
        self.queue.put((priority, next(self._order), name, obj))

    def serve(
        self,
        name: str,
        key: str,
        handler: Handler,
        *,
        limit: int = MAX_CONTROL_BYTES,
        priority: int = SERVICE,
    ) -> None:
        """Route queries on ``key`` to ``handler(payload, query) -> reply bytes``."""
        self.handlers[name] = (handler, limit)
        put = self._put
        self.declared.append(
            self.session.declare_queryable(key, lambda query, n=name: put(priority, n, query))
        )

    def subscribe_liveliness(self, name: str, key: str) -> None:
        put = self._put
        self.declared.append(
            self.session.liveliness().declare_subscriber(
                key, lambda sample, n=name: put(PRESENCE, n, sample), history=True
            )
        )

    def next(self, timeout: float) -> tuple[str, Any] | None:
        try:
            _, _, name, obj = self.queue.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        return name, obj

    def next_nowait(self) -> tuple[str, Any] | None:
        return self.next(0.0) if not self.queue.empty() else None

    def answer(self, name: str, query: zenoh.Query) -> None:
        """Validate, handle and reply to one query; never raises."""
        handler, limit = self.handlers[name]
        try:
            data = payload_bytes(query.payload, limit)
            reply = handler(data, query)
        except (MessageError, BpicertError) as exc:
            self.log.warning("rejected", kind=name, error=str(exc)[:500])
            self.reply_error(query, exc)
            return
        except Exception as exc:  # a bug must cost one reply, not the daemon
            self.log.error(
                "handler-crash",
                kind=name,
                error=repr(exc)[:500],
                trace=traceback.format_exc(limit=5),
            )
            self.reply_error(query, f"internal error: {exc!r}"[:500])
            return
        self.reply(query, reply)

    def reply(self, query: zenoh.Query, data: bytes) -> None:
        """Answer and let go of a query; a querier that is gone costs a log line."""
        try:
            query.reply(query.key_expr, data)
        except Exception as exc:  # the querier may be gone; the reply is lost, not us
            self.log.warning("reply-failed", error=repr(exc)[:200])
        finally:
            _drop(query)

    def reply_error(self, query: zenoh.Query, exc: BaseException | str) -> None:
        try:
            query.reply_err(error_bytes(exc))
        except Exception as err:
            self.log.warning("reply-failed", error=repr(err)[:200])
        finally:
            _drop(query)

    def close(self) -> None:
        for d in self.declared:
            undeclare_quietly(d)
        self.declared.clear()


def _drop(query: Any) -> None:
    try:
        query.drop()
    except Exception:
        pass
