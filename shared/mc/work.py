"""Units of work: plan a job into units and compute one unit (a pure function).

A *sim* unit is (cell, fidelity, controller, chunk of the cell's samples), id
``sim/c007/lfm/bpi/k00``; an *lmi* unit is a batch of the job's distinct LMI problems,
id ``lmi/b000``. :func:`compute_unit` depends only on the spec and the unit id, so any
process computes the same table for it (LMI solve times aside).

A refined job (``[refine] levels > 0``, docs/statistics.md §5) grows while it runs: its
first units are the grid cells' probes, later ones follow from the refinement rule
(:mod:`bpicert.shared.mc.refine`). Their ids name everything the unit computes, so they
stay pure: ``sim/c003.2/lfm/bpi/s1:144-176`` is positions [144, 176) of the sequence of
cell ``c003.2`` (stage 1, the body; ``s0`` is the probe) for LFM × BPI, and
``lmi/c003.2/bpi/delay-margin/0`` the LMI problem at that cell's first corner for the
notion (docs/lmi.md §5; one problem per unit, named by the first leaf that needs it;
planned once every map is refined).

A job is planned compactly as :class:`UnitGroup` runs (:func:`plan_groups`): one per
cell × fidelity × controller (its sample chunks) plus one for the LMI batches, so a
million-unit job is a few hundred groups, and :func:`plan_units` is their expansion.
A unit id parses back to its group and index in O(1) (:func:`unit_of`).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from bpicert.shared.errors import SolverFailure, SpecError
from bpicert.shared.mc import arrow
from bpicert.shared.mc.criteria import evaluate
from bpicert.shared.mc.envelope import Cell, region_cells
from bpicert.shared.mc.lmicells import (
    LmiProblem,
    cell_problems,
    is_delay_notion,
    lmi_problems,
    problem_key,
)
from bpicert.shared.mc.refine import MapTree
from bpicert.shared.mc.sampling import cell_draws, memo, parameter_columns, to_batch, tree_of
from bpicert.shared.mc.schema import LMI_COLUMNS, METRIC_COLUMNS, sim_status_array
from bpicert.shared.mc.spec import JobSpec

__all__ = [
    "Unit",
    "UnitGroup",
    "plan_groups",
    "plan_units",
    "first_units",
    "unit_of",
    "sim_unit",
    "lmi_unit",
    "lmi_units",
    "job_trees",
    "compute_unit",
    "cells_of",
    "problems_of",
    "sim_options",
]


@dataclass(frozen=True, slots=True)
class Unit:
    """One unit of work. ``cost`` is relative (samples × output steps × fidelity cost;
    an LMI problem counts as 2000 steps)."""

    unit_id: str
    kind: str
    n_samples: int
    cost: float
    cell: int = -1
    fidelity: str = ""
    controller: str = ""
    start: int = 0
    stop: int = 0
    problems: tuple[int, ...] = ()
    path: tuple[int, ...] = ()
    notion: str = ""
    corner: int = 0

    @property
    def cell_id(self) -> str:
        """The cell's path id (``c003.2``); empty for an LMI batch."""
        if self.cell < 0:
            return ""
        return f"c{self.cell:03d}" + "".join(f".{i}" for i in self.path)


_LMI_COST = 2000.0
_memo = memo


def _cells(spec: JobSpec) -> tuple[Cell, ...]:
    # the memoised tuple itself: the per-unit path must not copy it
    return _memo(spec, "cells", lambda: tuple(region_cells(dict(spec.envelope), spec.regions)))


def cells_of(spec: JobSpec) -> list[Cell]:
    """The job's cells in flat-index order."""
    return list(_cells(spec))


def problems_of(spec: JobSpec) -> list[LmiProblem]:
    """The job's distinct LMI problems, sorted."""
    return list(_memo(spec, "problems", lambda: tuple(lmi_problems(spec, cells_of(spec)))))


@dataclass(frozen=True, slots=True)
class UnitGroup:
    """A run of consecutive units that differ only in their index ``k``.

    Unit ``k`` (``0 <= k < count``) has id ``f"{id_prefix}{k:0{id_width}d}"`` and covers
    items ``[k·per_unit, min((k+1)·per_unit, items))``: samples of one cell × fidelity ×
    controller (kind ``sim``) or LMI problems (kind ``lmi``). ``cost_per_item`` is the
    relative cost of one item (output steps × fidelity cost, or one LMI problem).
    """

    kind: str
    id_prefix: str
    id_width: int
    count: int
    items: int
    per_unit: int
    cost_per_item: float
    cell: int = -1
    fidelity: str = ""
    controller: str = ""

    @property
    def n_samples(self) -> int:
        """Samples over all the group's units (0 for LMI batches)."""
        return self.items if self.kind == "sim" else 0

    def unit_id(self, k: int) -> str:
        return f"{self.id_prefix}{k:0{self.id_width}d}"

    def unit(self, k: int) -> Unit:
        """Unit ``k`` of the group (``IndexError`` outside ``[0, count)``)."""
        if not 0 <= k < self.count:
            raise IndexError(f"unit {k} of a {self.count}-unit group")
        start = k * self.per_unit
        stop = min(start + self.per_unit, self.items)
        if self.kind == "lmi":
            idx = tuple(range(start, stop))
            return Unit(self.unit_id(k), "lmi", 0, self.cost_per_item * len(idx), problems=idx)
        return Unit(
            unit_id=self.unit_id(k),
            kind="sim",
            n_samples=stop - start,
            cost=(stop - start) * self.cost_per_item,
            cell=self.cell,
            fidelity=self.fidelity,
            controller=self.controller,
            start=start,
            stop=stop,
        )

    def units(self) -> Iterator[Unit]:
        return (self.unit(k) for k in range(self.count))


def _sim_group(spec: JobSpec, cell: Cell, fid: str, ctrl: str) -> UnitGroup:
    n, chunk = spec.samples_per_cell, spec.certify.chunk
    return UnitGroup(
        kind="sim",
        id_prefix=f"sim/{cell.cell_id}/{fid}/{ctrl}/k",
        id_width=2,
        count=-(-n // chunk),
        items=n,
        per_unit=chunk,
        cost_per_item=spec.horizon / spec.dt_out * spec.step_cost(fid),
        cell=cell.index,
        fidelity=fid,
        controller=ctrl,
    )


def _lmi_group(spec: JobSpec) -> UnitGroup:
    n, b = len(problems_of(spec)), spec.lmi.batch
    return UnitGroup("lmi", "lmi/b", 3, -(-n // b), n, b, _LMI_COST)


def plan_groups(spec: JobSpec) -> list[UnitGroup]:
    """The job's units as groups, in plan order (cells, fidelities, controllers; then the
    LMI batches). Groups with no unit are left out, so there are at most cells ×
    fidelities × controllers + 1 groups, whatever the number of units.

    Only for jobs without refinement (a refined job's plan grows while it runs)."""
    if spec.refine.levels:
        raise SpecError(
            "refine.levels",
            spec.refine.levels,
            "0 for a plan fixed at submit: a refined job grows by its refinement rule as "
            "results come (its first units are first_units; the service adds the rest as "
            "cells are decided, docs/service.md §4.4)",
        )
    groups = [
        _sim_group(spec, cell, fid, ctrl)
        for cell in cells_of(spec)
        for fid in spec.fidelity
        for ctrl in spec.controller
    ]
    groups.append(_lmi_group(spec))
    return [g for g in groups if g.count]


def plan_units(spec: JobSpec) -> list[Unit]:
    """Every unit of the job in a deterministic order (cells, fidelities, controllers,
    chunks; then the LMI batches): the expansion of :func:`plan_groups`.

    Only for jobs without refinement: a refined job has no plan fixed at submit (a
    :class:`SpecError` on ``refine.levels`` says so); it starts from :func:`first_units`
    and grows as its cells are decided.
    """
    return [u for g in plan_groups(spec) for u in g.units()]


def job_trees(spec: JobSpec) -> dict[tuple[int, str, str], MapTree]:
    """A fresh refinement tree per grid cell × fidelity × controller, in plan order."""
    return {
        (cell.index, fid, ctrl): MapTree(spec, cell)
        for cell in cells_of(spec)
        for fid in spec.fidelity
        for ctrl in spec.controller
    }


def lmi_units(
    spec: JobSpec, trees: dict[tuple[int, str, str], MapTree]
) -> list[tuple[LmiProblem, Unit]]:
    """The LMI units of a job whose trees are complete: its distinct problems, sorted
    (the index is the problem number), each with its unit. Without refinement these are
    the batches of :func:`plan_groups` (paired with their first problem)."""
    if not spec.refine.levels:
        probs = problems_of(spec)
        return [(probs[u.problems[0]], u) for u in _lmi_group(spec).units() if u.problems]
    first: dict[LmiProblem, tuple[Cell, int]] = {}
    for (_, _, ctrl), tree in trees.items():
        for leaf in tree.leaves():
            for notion in spec.lmi.notions:
                for k, p in enumerate(cell_problems(spec, leaf.cell, ctrl, notion)):
                    first.setdefault(p, (leaf.cell, k))
    return [
        (p, lmi_unit(spec, first[p][0], p.controller, p.notion, first[p][1]))
        for p in sorted(first, key=problem_key)
    ]


def first_units(spec: JobSpec) -> list[Unit]:
    """A refined job's units known before any result: every grid cell × map's probe
    (what follows is decided by the results, :class:`bpicert.shared.mc.refine.MapTree`)."""
    out = []
    for (_, fid, ctrl), tree in job_trees(spec).items():
        out += [sim_unit(spec, c, fid, ctrl, a, b) for c, a, b in tree.take(eager=True)]
    return out


def sim_unit(spec: JobSpec, cell: Cell, fid: str, ctrl: str, start: int, stop: int) -> Unit:
    """The unit computing positions ``[start, stop)`` of ``cell``'s sequence in one map."""
    if not spec.refine.levels:
        k, rem = divmod(start, spec.certify.chunk)
        uid = f"sim/{cell.cell_id}/{fid}/{ctrl}/k{k:02d}"
        if rem or cell.path:
            raise ValueError(uid)
    else:
        stage = 0 if stop <= spec.probe_at(cell.level) else 1
        uid = f"sim/{cell.cell_id}/{fid}/{ctrl}/s{stage}:{start}-{stop}"
    return Unit(
        unit_id=uid,
        kind="sim",
        n_samples=stop - start,
        cost=(stop - start) * spec.horizon / spec.dt_out * spec.step_cost(fid),
        cell=cell.index,
        fidelity=fid,
        controller=ctrl,
        start=start,
        stop=stop,
        path=cell.path,
    )


def lmi_unit(spec: JobSpec, cell: Cell, ctrl: str, notion: str, corner: int = 0) -> Unit:
    """A refined job's LMI unit: ``notion`` for ``ctrl`` at corner number ``corner`` of
    ``cell`` (an index into :func:`~bpicert.shared.mc.lmicells.cell_problems`)."""
    return Unit(
        unit_id=f"lmi/{cell.cell_id}/{ctrl}/{notion}/{corner}",
        kind="lmi",
        n_samples=0,
        cost=_LMI_COST,
        cell=cell.index,
        controller=ctrl,
        path=cell.path,
        notion=notion,
        corner=corner,
    )


def _refined_unit(spec: JobSpec, unit_id: str, parts: list[str]) -> Unit:
    """A refined job's unit from its id (O(1)); ValueError if it cannot exist."""
    cell = tree_of(spec).cell(parts[1])
    if parts[0] == "lmi":
        if (
            len(parts) != 5
            or parts[2] not in spec.controller
            or parts[3] not in spec.lmi.notions
            or not parts[4].isdigit()
            or int(parts[4]) >= len(cell_problems(spec, cell, parts[2], parts[3]))
        ):
            raise ValueError(unit_id)
        return lmi_unit(spec, cell, parts[2], parts[3], int(parts[4]))
    if len(parts) != 5 or parts[2] not in spec.fidelity or parts[3] not in spec.controller:
        raise ValueError(unit_id)
    stage, _, span = parts[4].partition(":")
    a, _, b = span.partition("-")
    if stage not in ("s0", "s1") or not (a.isdigit() and b.isdigit()):
        raise ValueError(unit_id)
    start, stop = int(a), int(b)
    level = cell.level
    n, n0, chunk = spec.n_cert_at(level), spec.probe_at(level), spec.certify.chunk
    # a unit range of the cell for *some* inherited count (range_at): inside one stage,
    # at most a chunk, and a whole chunk unless it ends its stage
    end = n0 if stop <= n0 else n
    if not (
        0 <= start < stop <= end
        and (stop <= n0 or start >= n0)
        and (stop - start == chunk or (stop == end and stop - start < chunk))
    ):
        raise ValueError(unit_id)
    return sim_unit(spec, cell, parts[2], parts[3], start, stop)


def _bad_unit(spec: JobSpec, unit_id: str) -> SpecError:
    return SpecError("unit_id", unit_id, f"not a unit of job {spec.name!r} (see plan_units)")


def unit_of(spec: JobSpec, unit_id: str) -> Unit:
    """The unit with this id, found by parsing the id (O(1) in the job's size).

    Raises :class:`SpecError` on field ``unit_id`` for an id that is not in the plan
    (including non-canonical spellings such as ``k0`` for ``k00``).
    """
    parts = unit_id.split("/")
    try:
        if spec.refine.levels:
            if len(parts) < 2 or parts[0] not in ("sim", "lmi"):
                raise _bad_unit(spec, unit_id)
            unit = _refined_unit(spec, unit_id, parts)
        elif len(parts) == 5 and parts[0] == "sim" and parts[1][:1] == "c":
            _, cell_id, fid, ctrl, chunk = parts
            cells = _cells(spec)
            cell = int(cell_id[1:])
            if (
                fid not in spec.fidelity
                or ctrl not in spec.controller
                or not 0 <= cell < len(cells)
            ):
                raise _bad_unit(spec, unit_id)
            group, k = _sim_group(spec, cells[cell], fid, ctrl), chunk[1:]
        elif len(parts) == 2 and parts[0] == "lmi":
            group, k = _lmi_group(spec), parts[1][1:]
        else:
            raise _bad_unit(spec, unit_id)
        if not spec.refine.levels:
            unit = group.unit(int(k))
    except (ValueError, IndexError):
        raise _bad_unit(spec, unit_id) from None
    if unit.unit_id != unit_id:  # "k0", "k+1", "c7": not the canonical spelling
        raise _bad_unit(spec, unit_id)
    return unit


def sim_options(spec: JobSpec, controller: str):
    from bpicert.shared.sim.contract import SimOptions

    return SimOptions(
        controller=controller,  # type: ignore[arg-type]
        compensator_terms=spec.compensator_terms,
        saturate=spec.saturate,
        init=spec.init,  # type: ignore[arg-type]
        horizon=spec.horizon,
        dt_out=spec.dt_out,
        min_inclination=spec.min_inclination,
        divergence_bound=spec.criteria.max_abs_err,
        actuator=spec.hfm,
    )


def compute_unit(spec: JobSpec, unit_id: str) -> pa.Table:
    """Compute one unit. Pure: the same spec and id give the same table.

    A sim unit returns one row per sample (cell, sample, fidelity, controller, the
    parameters, the metrics, passed, failed_criterion, severity); an lmi unit one row
    per LMI problem. An unknown id is a :class:`SpecError`.
    """
    unit = unit_of(spec, unit_id)
    if unit.kind == "lmi":
        return _compute_lmi(spec, unit)
    return _compute_sim(spec, unit)


def simulate_metrics(spec: JobSpec, fidelity: str, controller: str, params: dict) -> dict:
    """Simulate a batch of samples and return its metric columns (name → (n,) array)."""
    from bpicert.shared.sim.contract import simulate
    from bpicert.shared.sim.metrics import compute_metrics

    result = simulate(fidelity, to_batch(params), sim_options(spec, controller))
    metrics = compute_metrics(result, settle_band=spec.criteria.settle_band)
    return {k: np.asarray(v) for k, v in metrics.as_columns().items()}


def _compute_sim(spec: JobSpec, unit: Unit) -> pa.Table:
    cell = _cells(spec)[unit.cell]
    if unit.path:
        cell = tree_of(spec).cell(unit.cell_id)
    draws = cell_draws(spec, cell, unit.start, unit.stop)
    params = draws.params
    cols = simulate_metrics(spec, unit.fidelity, unit.controller, params)
    passed, failed, severity = evaluate(cols, spec.criteria)
    n = unit.n_samples
    # from their buffers: pyarrow.array would import pandas in every worker (mc/arrow.py)
    data: dict[str, pa.Array] = {
        "cell": arrow.numeric(np.full(n, cell.index, np.int32)),
        # the cell the unit computed; in a certificate, the leaf that holds the sample
        "cell_id": arrow.repeated(cell.cell_id, n),
        # position in that cell's sequence
        "sample": arrow.numeric(np.arange(unit.start, unit.stop, dtype=np.int32)),
        # where it was drawn: the stream of the ancestor at this level, this index in it
        "stream_level": arrow.numeric(draws.stream_level),
        "stream_index": arrow.numeric(draws.stream_index),
        "fidelity": arrow.repeated(unit.fidelity, n),
        "controller": arrow.repeated(unit.controller, n),
    }
    for k, v in parameter_columns(params).items():
        data[k] = arrow.numeric(np.asarray(v, np.float64))
    for k, v in cols.items():
        if k == "status":
            data["sim_status"] = sim_status_array(v)
        elif k not in data:
            data[METRIC_COLUMNS.get(k, k)] = arrow.numeric(v)
    data["passed"] = arrow.numeric(passed)
    data["failed_criterion"] = arrow.strings(failed)
    data["limit_ratio"] = arrow.numeric(severity)
    return pa.table(data)


def _solve(problem: LmiProblem, tol: float) -> dict:
    from bpicert.shared.lmi.result import NOTIONS, AzimuthLoop, LmiStatus

    loop = AzimuthLoop(
        build_rate=problem.build_rate,
        kpa=problem.kpa,
        kia=problem.kia,
        controller=problem.controller,
        compensator_terms=problem.compensator_terms,
    )
    module, func = NOTIONS[problem.notion].split(":")
    fn = getattr(importlib.import_module(module), func)
    options: dict = {"tol": tol}
    if is_delay_notion(problem.notion):
        options["beta_max"] = problem.beta_query
    try:
        row = fn(loop, **options).to_row()
    except SolverFailure as exc:  # solver trouble is a status, never a pass
        row = {"status": LmiStatus.SOLVER_ERROR.value, "message": str(exc)}
    return row


def _compute_lmi(spec: JobSpec, unit: Unit) -> pa.Table:
    if unit.notion:  # a refined job's unit: one problem, at one corner of a cell
        cell = tree_of(spec).cell(unit.cell_id)
        probs = [cell_problems(spec, cell, unit.controller, unit.notion)[unit.corner]]
        index = [-1]  # numbered by the merge, once every problem of the job is known
    else:
        probs = problems_of(spec)
        index = list(unit.problems)
    rows = []
    for i in index:
        p = probs[i]
        head = {
            "problem": i,
            "notion": p.notion,
            "controller": p.controller,
            "build_rate_rad_per_min": p.build_rate,
            "kpa": p.kpa,
            "kia": p.kia,
            "compensator_terms": p.compensator_terms,
            "beta_query_rad": p.beta_query,
        }
        row = _solve(p, spec.lmi.tol)
        row = head | {k: v for k, v in row.items() if k not in head}
        rows.append({LMI_COLUMNS.get(k, k): v for k, v in row.items()})
    return rows_to_table(rows)


def rows_to_table(rows: list[dict]) -> pa.Table:
    """A table from dicts with possibly different keys (union, first-seen order; missing
    values are null). Columns of only nulls get type null."""
    keys: dict[str, None] = {}
    for r in rows:
        keys.update(dict.fromkeys(r))
    cols = {}
    for k in keys:
        vals = [r.get(k) for r in rows]
        if any(isinstance(v, float) for v in vals) and all(
            v is None or isinstance(v, int | float) and not isinstance(v, bool) for v in vals
        ):
            vals = [None if v is None else float(v) for v in vals]
        cols[k] = pa.array(vals)
    if not rows:
        return pa.table({"problem": pa.array([], pa.int64())})
    return pa.table(cols)
