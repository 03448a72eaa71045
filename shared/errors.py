"""The one exception tree of bpicert.

::

    BpicertError
     ├── SpecError          bad input: names the field, the value and what is allowed
     │    └── SpecErrors    several SpecErrors found at once (a whole job spec)
     ├── ModelError         a model asked to leave its domain (e.g. θ_inc < 5°)
     ├── SolverFailure      an LMI/ODE solver failed (never a pass, never "infeasible")
     ├── SchemaError        a certificate file this version cannot read
     │    └── IntegrityError  a certificate whose files or values cannot be right
     └── TransportError     something on the wire (services only)

Per-sample trouble inside a batched simulation (divergence, singularity) is *data*
(a status array), never one of these exceptions.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

__all__ = [
    "BpicertError",
    "SpecError",
    "SpecErrors",
    "ModelError",
    "SolverFailure",
    "SchemaError",
    "IntegrityError",
    "TransportError",
]


class BpicertError(Exception):
    """Base of every error bpicert raises on purpose."""


#: a value longer than this is shown by its two ends (a path's file name is its end)
_SHOW_CHARS = 200


def _show(value: Any) -> str:
    text = repr(value)
    if len(text) <= _SHOW_CHARS:
        return text
    half = (_SHOW_CHARS - 3) // 2
    return text[:half] + "..." + text[-half:]


class SpecError(BpicertError, ValueError):
    """Bad input: one field, its value, and what would have been allowed.

    Parameters
    ----------
    field : str
        Dotted path of the offending field, e.g. ``"envelope.rop"`` or ``"--rop"``.
    value : object
        The value as the user gave it.
    allowed : str
        What is allowed instead, in words a user can act on.
    """

    def __init__(self, field: str, value: Any, allowed: str) -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}: got {_show(value)}; {allowed}")


class SpecErrors(SpecError):
    """Every problem found in one spec, reported at once."""

    def __init__(self, errors: Iterable[SpecError]) -> None:
        self.errors: list[SpecError] = list(errors)
        if not self.errors:
            raise ValueError("SpecErrors needs at least one error")
        first = self.errors[0]
        BpicertError.__init__(self, "\n".join(str(e) for e in self.errors))
        self.field, self.value, self.allowed = first.field, first.value, first.allowed

    def __str__(self) -> str:
        return "\n".join(str(e) for e in self.errors)


class ModelError(BpicertError):
    """A model was asked to work outside its domain."""


class SolverFailure(BpicertError):
    """A numerical solver failed; distinct from a negative (infeasible) answer."""


class SchemaError(BpicertError):
    """A certificate's schema version is unknown or its files are inconsistent."""


class IntegrityError(SchemaError):
    """A certificate whose bytes, files or row counts do not match its manifest, whose
    files come from different runs, or whose values cannot be right (docs/certificate.md)."""


class TransportError(BpicertError):
    """A message could not be sent, received or decoded."""
