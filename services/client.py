"""Operator-side calls: submit, status, cancel and waiting for a job, over one session.

Every call has a time budget. When no coordinator answers within it the error says
which request it was, on which key, through which router, how long it waited, and
whether the request may still have taken effect (a query that waited its whole timeout
may have reached a coordinator too busy to answer; one that Zenoh refused at once
reached nothing).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

from bpicert.services import messages as m
from bpicert.services.keys import Keys
from bpicert.services.rpc import Rejected, Unavailable, request_retry
from bpicert.services.states import FINAL_JOB_STATES
from bpicert.shared.errors import SpecError, SpecErrors, TransportError

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "submit",
    "status",
    "status_reply",
    "cancel",
    "wait_job",
    "wait_service",
    "FINAL_STATES",
]

FINAL_STATES = tuple(sorted(FINAL_JOB_STATES))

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
    budget: float,
    *,
    what: str,
    router: str,
    if_lost: str,
    timeout: float = 5.0,
) -> R:
    """One coordinator request, retried while nobody answers, ``budget`` s in all.

    A coordinator that never answers becomes a :class:`TransportError` naming the
    request, key, router and wait, and — from ``if_lost`` — what may still have
    happened; an error reply stays :class:`Rejected`.
    """
    t0 = time.monotonic()
    try:
        return request_retry(
            session, key, msg, reply_cls, timeout=min(timeout, budget), give_up_after=budget
        )
    except Unavailable as exc:
        waited = time.monotonic() - t0
        fate = (
            if_lost
            if exc.timed_out
            else "nothing serves that key there (no coordinator, or another namespace), "
            "so the request had no effect"
        )
        via = f" via {router}" if router else ""
        raise TransportError(
            f"{what}: no coordinator answered on {key}{via} within {waited:.1f} s; {fate}"
        ) from None


def submit(
    session: zenoh.Session,
    keys: Keys,
    spec_text: str,
    *,
    source: str = "<spec>",
    timeout: float = 30.0,
    router: str = "",
) -> m.SubmitReply:
    """Submit a spec; the coordinator validates it again and answers with the job id."""
    try:
        return _ask(
            session,
            keys.submit,
            m.Submit(spec=spec_text, source=source[:256]),
            m.SubmitReply,
            timeout,
            timeout=timeout,
            what=f"submit {source}",
            router=router,
            if_lost="the job may still have been submitted (check `bpicert status`)",
        )
    except Rejected as exc:
        spec_err = _spec_errors(exc)
        if spec_err is not None:
            raise spec_err from None
        raise


def status_reply(
    session: zenoh.Session,
    keys: Keys,
    job_id: str | None = None,
    *,
    timeout: float = 10.0,
    router: str = "",
) -> m.StatusReply:
    """The jobs (one, or the open ones and the latest others) and the workers connected."""
    return _ask(
        session,
        keys.status,
        m.StatusRequest(job_id=job_id),
        m.StatusReply,
        timeout,
        what="status" + (f" of {job_id}" if job_id else ""),
        router=router,
        if_lost="a status request changes nothing",
    )


def status(
    session: zenoh.Session,
    keys: Keys,
    job_id: str | None = None,
    *,
    timeout: float = 10.0,
    router: str = "",
) -> tuple[m.JobStatus, ...]:
    return status_reply(session, keys, job_id, timeout=timeout, router=router).jobs


def cancel(
    session: zenoh.Session,
    keys: Keys,
    job_id: str,
    *,
    timeout: float = 10.0,
    router: str = "",
) -> m.CancelReply:
    """Cancel a job (idempotent: a job already ended keeps its state, ``changed`` false)."""
    return _ask(
        session,
        keys.cancel,
        m.Cancel(job_id=job_id),
        m.CancelReply,
        timeout,
        what=f"cancel {job_id}",
        router=router,
        if_lost=f"the job may still be canceled (check `bpicert status {job_id}`)",
    )


def wait_service(
    session: zenoh.Session,
    key: str,
    *,
    timeout: float = 30.0,
    check: Callable[[], None] = lambda: None,
) -> None:
    """Wait until a liveliness token matching ``key`` is present (told by Zenoh the
    moment it is declared; ``check`` is called every 0.1 s and may raise)."""
    import threading

    import zenoh

    present = threading.Event()

    def seen(sample: zenoh.Sample) -> None:  # a Zenoh callback: set a flag, nothing more
        if sample.kind == zenoh.SampleKind.PUT:
            present.set()

    sub = session.liveliness().declare_subscriber(key, seen, history=True)
    try:
        t0 = time.monotonic()
        while not present.wait(0.1):
            check()
            if time.monotonic() - t0 > timeout:
                raise TransportError(f"nothing declared {key} within {timeout:g} s")
    finally:
        sub.undeclare()


def wait_job(
    session: zenoh.Session,
    keys: Keys,
    job_id: str,
    *,
    on_update: Callable[[m.JobStatus, int], None] = lambda s, w: None,
    check: Callable[[], None] = lambda: None,
    poll: float = 0.25,
    timeout: float | None = None,
) -> m.JobStatus:
    """Poll the job's status until it is final; ``on_update(job, workers)`` gets every
    answer, ``check`` may raise to abort (dead daemon).

    Polling (rather than only the events) keeps this correct across a coordinator
    restart, when progress events may be missed; a progress event (published at once
    when the state changes) ends the wait for the next poll, so a finished job is seen
    in a round trip, not up to ``poll`` later.
    """
    import threading

    event = threading.Event()

    def arrived(_sample: object) -> None:  # a Zenoh callback: set a flag, nothing more
        event.set()

    sub = session.declare_subscriber(keys.events(job_id), arrived)
    try:
        t0 = time.monotonic()
        while True:
            check()
            event.clear()  # what arrives from here on is newer than this answer
            try:
                reply = status_reply(session, keys, job_id, timeout=2.0)
            except TransportError as exc:
                if isinstance(exc, Rejected):
                    raise
                reply = None  # coordinator away for a moment (restart): keep waiting
            if reply is not None:
                (job,) = reply.jobs
                on_update(job, reply.workers)
                if job.state in FINAL_JOB_STATES:
                    return job
            if timeout is not None and time.monotonic() - t0 > timeout:
                raise TransportError(f"job {job_id} not finished within {timeout:g} s")
            event.wait(poll)
    finally:
        sub.undeclare()
