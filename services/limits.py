"""What one job may ask of the service, checked before anything runs.

The coordinator stores a job as ranges of units, so the ledger is no limit; what is
bounded is what grows with a job's units and samples elsewhere: the aggregator keeps
one id per persisted unit in memory, and the certificate's samples are merged in
memory (docs/service.md §6 has the costs). :func:`check_job` refuses a bigger job with
one line naming the spec field, its value and the limit — in ``bpicert run`` and
``submit`` before any process starts or anything is sent, and again in the coordinator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from bpicert.shared.errors import SpecError

if TYPE_CHECKING:
    from bpicert.shared.mc.spec import JobSpec
    from bpicert.shared.mc.work import UnitGroup

__all__ = ["MAX_JOB_UNITS", "MAX_JOB_SAMPLES", "check_job", "check_spec_size"]

#: units in one job (about 100 B of aggregator memory and 200 B of ledger disk each)
MAX_JOB_UNITS = 4_000_000
#: trajectories in one job (about 300 B each in memory while the certificate is merged)
MAX_JOB_SAMPLES = 20_000_000


def check_spec_size(text: str, source: str) -> None:
    """The spec must fit in one submit message (256 KiB of TOML)."""
    from bpicert.services.messages import MAX_SPEC_BYTES

    size = len(text.encode("utf-8"))
    if size > MAX_SPEC_BYTES:
        raise SpecError("JOB", source, f"a spec of at most {MAX_SPEC_BYTES} bytes (got {size})")


def check_job(spec: JobSpec) -> list[UnitGroup]:
    """The job's plan as groups, or a :class:`SpecError` if it is beyond the limits."""
    from bpicert.shared.mc.work import plan_groups

    groups = plan_groups(spec)
    units = sum(g.count for g in groups)
    samples = sum(g.n_samples for g in groups)
    per_cell = (
        "certify.samples_per_cell"
        if spec.certify.samples_per_cell is not None
        else ("certify.epsilon")
    )
    shape = (
        f"{spec.n_cells} cells × {len(spec.fidelity)} fidelities × "
        f"{len(spec.controller)} controllers × {spec.samples_per_cell} samples"
    )
    if samples > MAX_JOB_SAMPLES:
        value = spec.certify.samples_per_cell or spec.certify.epsilon
        raise SpecError(
            per_cell,
            value,
            f"at most {MAX_JOB_SAMPLES:,} samples per job; this one has {samples:,} "
            f"({shape}): fewer samples or cells, or split the job",
        )
    if units > MAX_JOB_UNITS:
        raise SpecError(
            "certify.chunk",
            spec.certify.chunk,
            f"at most {MAX_JOB_UNITS:,} units per job; this one has {units:,} ({shape} in "
            f"chunks of {spec.certify.chunk}, plus the LMI batches): a larger chunk",
        )
    if units == 0:
        raise SpecError(
            per_cell, spec.samples_per_cell, "a job with some work: samples or LMI notions"
        )
    return groups
