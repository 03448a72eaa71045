"""Job and unit states, and the one transition table the ledger enforces.

The ledger (:mod:`bpicert.services.ledger`) writes its SQL from these tables — the
states a transition may start from are the ``IN (...)`` of its ``UPDATE`` — so the
table below is not documentation beside the code but the code's own rule. Messages
validate state names against the enums, the coordinator and clients test finality with
:data:`FINAL_JOB_STATES`. docs/service.md §4 draws the machine.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

__all__ = [
    "JobState",
    "UnitState",
    "Transition",
    "UNIT_TRANSITIONS",
    "JOB_TRANSITIONS",
    "FINAL_JOB_STATES",
    "OPEN_UNIT_STATES",
    "allowed",
]


class JobState(StrEnum):
    RUNNING = "running"  # units to compute
    MERGING = "merging"  # every unit done or skipped; the aggregator writes the certificate
    DONE = "done"  # the certificate is written
    FAILED = "failed"  # a unit failed max_attempts times, or the merge failed
    CANCELED = "canceled"  # by an operator


class UnitState(StrEnum):
    QUEUED = "queued"  # waiting for a worker (planned, or handed back / expired)
    LEASED = "leased"  # a worker holds it until its lease deadline
    DONE = "done"  # the aggregator has persisted its result
    FAILED = "failed"  # failed max_attempts times (its job failed with it)
    CANCELED = "canceled"  # its job stopped before it was done
    SKIPPED = "skipped"  # planned, then found not to be needed (adaptive refinement)


@dataclass(frozen=True)
class Transition:
    """``source`` states the event applies to, and the state it leads to."""

    source: frozenset[str]
    target: str

    def sql_source(self) -> str:
        """``('a', 'b')``: the states as an SQL list (enum values, never user input)."""
        return "(" + ", ".join(f"'{s}'" for s in sorted(self.source)) + ")"


def _t(source: set[str], target: str) -> Transition:
    return Transition(frozenset(source), target)


Q, L, D = UnitState.QUEUED, UnitState.LEASED, UnitState.DONE

#: every way a unit changes state; nothing else may change one
UNIT_TRANSITIONS: dict[str, Transition] = {
    "lease": _t({Q}, L),
    # a result is accepted while the unit is queued too: its lease expired, it was
    # re-queued, and the first worker's (deterministic) result still arrived first
    "done": _t({Q, L}, D),
    # lease expired, worker lost, handed back, computation raised below the limit, or
    # the coordinator restarted
    "requeue": _t({L}, Q),
    # failures reached max_attempts (also after the fact: charge() of a lost worker)
    "fail": _t({Q, L}, UnitState.FAILED),
    "cancel": _t({Q, L}, UnitState.CANCELED),  # its job was canceled or failed
    # no longer needed; a leased one's worker learns it at its next renewal
    "skip": _t({Q, L}, UnitState.SKIPPED),
}

R, M = JobState.RUNNING, JobState.MERGING

#: every way a job changes state
JOB_TRANSITIONS: dict[str, Transition] = {
    "complete": _t({R}, M),  # the last open unit became done or skipped
    "grow": _t({R}, R),  # units added (adaptive refinement)
    "certify": _t({M}, JobState.DONE),
    "fail": _t({R, M}, JobState.FAILED),
    "cancel": _t({R, M}, JobState.CANCELED),
}

FINAL_JOB_STATES = frozenset({JobState.DONE, JobState.FAILED, JobState.CANCELED})
#: unit states that still need work (a job is complete when it has none)
OPEN_UNIT_STATES = frozenset({UnitState.QUEUED, UnitState.LEASED})


def allowed(table: dict[str, Transition], before: str, after: str) -> bool:
    """Whether some transition of ``table`` leads from ``before`` to ``after``."""
    return before == after or any(before in t.source and t.target == after for t in table.values())
