"""Operator-side calls: submit, status, cancel and waiting for a job, over one session."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

from bpicert.services import messages as m
from bpicert.services.keys import Keys
from bpicert.services.rpc import Rejected, Unavailable, request_retry
from bpicert.shared.errors import SpecError, SpecErrors, TransportError

if TYPE_CHECKING:
    import zenoh

__all__ = ["submit", "status", "cancel", "wait_job", "wait_service", "FINAL_STATES"]

FINAL_STATES = ("done", "failed", "canceled")

R = TypeVar("R", bound=m.Message)


class _RemoteSpecError(SpecError):
    """A SpecError relayed by the coordinator: printed exactly as the coordinator had it."""

    def __init__(self, line: str, field: str, value: str, allowed: str) -> None:
        super().__init__(field, value, allowed)
        self.line = line

    def __str__(self) -> str:
        return self.line


def _spec_errors(exc: Rejected) -> SpecErrors | None:
    """Turn a coordinator's spec rejection back into the same field-naming errors."""
    errors = []
    for line in str(exc).splitlines():
        field, sep, rest = line.partition(": got ")
        value, sep2, allowed = rest.partition("; ")
        if not sep or not sep2:
            return None
        errors.append(_RemoteSpecError(line, field, value, allowed))
    return SpecErrors(errors) if errors else None


def _ask(
    session: zenoh.Session,
    key: str,
    msg: m.Message,
    reply_cls: type[R],
    give_up_after: float,
    *,
    timeout: float = 5.0,
) -> R:
    """One coordinator request, retried for ``give_up_after`` s while nobody answers.

    ``timeout`` bounds each attempt. A coordinator that never answers becomes a
    :class:`TransportError` naming the key; an error reply stays :class:`Rejected`.
    """
    try:
        return request_retry(
            session, key, msg, reply_cls, timeout=timeout, give_up_after=give_up_after
        )
    except Unavailable as exc:
        raise TransportError(f"no coordinator answered on {key}: {exc}") from None


def submit(
    session: zenoh.Session,
    keys: Keys,
    spec_text: str,
    *,
    source: str = "<spec>",
    timeout: float = 30.0,
) -> m.SubmitReply:
    """Submit a spec; the coordinator validates it again and answers with the job id."""
    try:
        return _ask(
            session,
            keys.submit,
            m.Submit(spec=spec_text, source=source[:256]),
            m.SubmitReply,
            timeout=timeout,
            give_up_after=timeout,
        )
    except Rejected as exc:
        spec_err = _spec_errors(exc)
        if spec_err is not None:
            raise spec_err from None
        raise


def status(
    session: zenoh.Session, keys: Keys, job_id: str | None = None, *, timeout: float = 10.0
) -> tuple[m.JobStatus, ...]:
    reply = _ask(session, keys.status, m.StatusRequest(job_id=job_id), m.StatusReply, timeout)
    return reply.jobs


def cancel(session: zenoh.Session, keys: Keys, job_id: str, *, timeout: float = 10.0) -> str:
    reply = _ask(session, keys.cancel, m.Cancel(job_id=job_id), m.CancelReply, timeout)
    return reply.state


def wait_service(
    session: zenoh.Session,
    key: str,
    *,
    timeout: float = 30.0,
    check: Callable[[], None] = lambda: None,
) -> None:
    """Wait until a liveliness token matching ``key`` is present."""
    t0 = time.monotonic()
    while True:
        check()
        replies = list(session.liveliness().get(key, timeout=1.0))
        if any(r.ok is not None for r in replies):
            return
        if time.monotonic() - t0 > timeout:
            raise TransportError(f"nothing declared {key} within {timeout:g} s")
        time.sleep(0.1)


def wait_job(
    session: zenoh.Session,
    keys: Keys,
    job_id: str,
    *,
    on_update: Callable[[m.JobStatus], None] = lambda s: None,
    check: Callable[[], None] = lambda: None,
    poll: float = 0.25,
    timeout: float | None = None,
) -> m.JobStatus:
    """Poll the job's status until it is final; ``check`` may raise to abort (dead daemon).

    Polling (rather than only the events) keeps this correct across a coordinator
    restart, when progress events may be missed.
    """
    t0 = time.monotonic()
    while True:
        check()
        try:
            (job,) = status(session, keys, job_id, timeout=2.0)
        except TransportError as exc:
            if isinstance(exc, Rejected):
                raise
            job = None  # coordinator away for a moment (restart): keep waiting
        if job is not None:
            on_update(job)
            if job.state in FINAL_STATES:
                return job
        if timeout is not None and time.monotonic() - t0 > timeout:
            raise TransportError(f"job {job_id} not finished within {timeout:g} s")
        time.sleep(poll)
