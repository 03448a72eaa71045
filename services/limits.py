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
    from bpicert.services.ledger_schema import RangePlan
    from bpicert.shared.mc.spec import JobSpec

__all__ = ["MAX_JOB_UNITS", "MAX_JOB_SAMPLES", "check_job", "check_spec_size", "worst_case"]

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


def worst_case(spec: JobSpec) -> tuple[int, int]:
    """(units, samples) a refined job can reach at most: every cell split down to the
    deepest level, each sampled to its certification count in its own units (children
    reuse their parent's samples, so the real figures are far lower), plus an LMI unit
    per deepest cell, controller and notion."""
    r, chunk = spec.refine, spec.certify.chunk
    cells = spec.n_maps * spec.n_cells
    units = samples = 0
    for level in range(r.levels + 1):
        n, n0 = spec.n_cert_at(level), spec.probe_at(level)
        k = cells * 2 ** (len(r.axes) * level)
        samples += k * n
        units += k * (-(-n0 // chunk) + -(-(n - n0) // chunk))
    leaves = spec.n_cells * 2 ** (len(r.axes) * r.levels)
    return units + leaves * len(spec.controller) * len(spec.lmi.notions), samples


def check_job(spec: JobSpec) -> list[RangePlan]:
    """The units to submit, as ledger ranges — the whole plan, or a refined job's first
    units (its probes) one range each — or a :class:`SpecError` if the job is beyond the
    limits (a refined job: in the worst case of its refinement, :func:`worst_case`)."""
    from bpicert.services.ledger_schema import RangePlan
    from bpicert.shared.mc.work import first_units, plan_groups

    if spec.refine.levels:
        ranges = [RangePlan.of_unit(u.kind, u.unit_id, u.n_samples) for u in first_units(spec)]
        units, samples = worst_case(spec)
        shape = (
            f"{spec.n_cells} cells × {len(spec.fidelity)} fidelities × "
            f"{len(spec.controller)} controllers, each split {spec.refine.levels} levels "
            f"along {len(spec.refine.axes)} axes, in the worst case"
        )
    else:
        ranges = [RangePlan.of_group(g) for g in plan_groups(spec)]
        units, samples = sum(r.count for r in ranges), sum(r.samples for r in ranges)
        shape = (
            f"{spec.n_cells} cells × {len(spec.fidelity)} fidelities × "
            f"{len(spec.controller)} controllers × {spec.samples_per_cell} samples"
        )
    per_cell = (
        "certify.samples_per_cell"
        if spec.certify.samples_per_cell is not None
        else ("certify.epsilon")
    )
    if samples > MAX_JOB_SAMPLES:
        value = spec.certify.samples_per_cell or spec.certify.epsilon
        raise SpecError(
            per_cell,
            value,
            f"at most {MAX_JOB_SAMPLES:,} samples per job; this one has {samples:,} "
            f"({shape}): fewer samples, cells or levels, or split the job",
        )
    if units > MAX_JOB_UNITS:
        raise SpecError(
            "certify.chunk",
            spec.certify.chunk,
            f"at most {MAX_JOB_UNITS:,} units per job; this one has {units:,} ({shape} in "
            f"chunks of {spec.certify.chunk}, plus the LMI batches): a larger chunk",
        )
    if not ranges:
        raise SpecError(
            per_cell, spec.samples_per_cell, "a job with some work: samples or LMI notions"
        )
    return ranges
