"""Request/reply over Zenoh queries, and the serving side every daemon shares.

Client side: :func:`request` sends one control message with ``session.get`` and decodes
the single reply; no reply at all (nothing serves the key yet, or it timed out) raises
:class:`Unavailable`, which callers retry with backoff — right after connect a ``get``
legitimately returns zero replies. An error reply raises :class:`TransportError`.

Server side: Zenoh callbacks run on Zenoh's threads holding the GIL, and a daemon must
never block them or close anything from inside them. :class:`Inbox` therefore only
enqueues each query; the daemon's own thread takes them off, validates, handles and
replies (a ``Query`` can be answered from any thread), so the ledger has one owner.
"""

from __future__ import annotations

import json
import queue
import random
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

__all__ = ["Unavailable", "Rejected", "request", "request_retry", "Inbox", "payload_bytes"]

T = TypeVar("T", bound=Message)


class Unavailable(TransportError):
    """Nobody answered (not there yet, gone, or too slow)."""


class Rejected(TransportError):
    """The peer answered with an error reply (its text is the message)."""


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
    raise Unavailable(f"no reply from {key} within {timeout:g} s")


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
    """:func:`request`, retried with exponential backoff while nobody answers."""
    delay = 0.02
    t0 = time.monotonic()
    while True:
        try:
            return request(
                session,
                key,
                msg,
                reply_cls,
                timeout=timeout,
                payload=payload,
                attachment=attachment,
            )
        except Unavailable:
            if should_stop() or (
                give_up_after is not None and time.monotonic() - t0 > give_up_after
            ):
                raise
            time.sleep(delay * (0.5 + random.random()))
            delay = min(delay * 2, 1.0)


Handler = Callable[[bytes, Any], bytes]


class Inbox:
    """Queryables whose queries are queued for one daemon thread to serve."""

    def __init__(self, session: zenoh.Session, log: Log) -> None:
        self.session = session
        self.log = log
        self.queue: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.declared: list[Any] = []
        self.handlers: dict[str, tuple[Handler, int]] = {}

    def serve(
        self, name: str, key: str, handler: Handler, *, limit: int = MAX_CONTROL_BYTES
    ) -> None:
        """Route queries on ``key`` to ``handler(payload, query) -> reply bytes``."""
        self.handlers[name] = (handler, limit)
        q = self.queue
        self.declared.append(
            self.session.declare_queryable(key, lambda query, n=name: q.put((n, query)))
        )

    def subscribe_liveliness(self, name: str, key: str) -> None:
        q = self.queue
        self.declared.append(
            self.session.liveliness().declare_subscriber(
                key, lambda sample, n=name: q.put((n, sample)), history=True
            )
        )

    def next(self, timeout: float) -> tuple[str, Any] | None:
        try:
            return self.queue.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None

    def answer(self, name: str, query: zenoh.Query) -> None:
        """Validate, handle and reply to one query; never raises."""
        handler, limit = self.handlers[name]
        try:
            try:
                data = payload_bytes(query.payload, limit)
                reply = handler(data, query)
            except (MessageError, BpicertError) as exc:
                self.log.warning("rejected", kind=name, error=str(exc)[:500])
                query.reply_err(error_bytes(exc))
                return
            except Exception as exc:  # a bug must cost one reply, not the daemon
                self.log.error(
                    "handler-crash",
                    kind=name,
                    error=repr(exc)[:500],
                    trace=traceback.format_exc(limit=5),
                )
                query.reply_err(error_bytes(f"internal error: {exc!r}"[:500]))
                return
            query.reply(query.key_expr, reply)
        except Exception as exc:  # the querier may be gone; the reply is lost, not us
            self.log.warning("reply-failed", kind=name, error=repr(exc)[:200])
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def close(self) -> None:
        for d in self.declared:
            undeclare_quietly(d)
        self.declared.clear()
