"""Units of work: plan a job into units and compute one unit (a pure function).

A *sim* unit is (cell, fidelity, controller, chunk of the cell's samples), id
``sim/c007/lfm/bpi/k00``; an *lmi* unit is a batch of the job's distinct LMI problems,
id ``lmi/b000``. :func:`compute_unit` depends only on the spec and the unit id, so any
process computes the same table for it (LMI solve times aside).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from bpicert.shared.errors import SolverFailure, SpecError
from bpicert.shared.mc.criteria import evaluate
from bpicert.shared.mc.envelope import Cell, region_cells
from bpicert.shared.mc.lmicells import LmiProblem, is_delay_notion, lmi_problems
from bpicert.shared.mc.sampling import cell_samples, parameter_columns, to_batch
from bpicert.shared.mc.spec import FIDELITY_COST, JobSpec

__all__ = ["Unit", "plan_units", "compute_unit", "cells_of", "problems_of", "sim_options"]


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


_LMI_COST = 2000.0


def _memo(spec: JobSpec, key: str, make):
    # JobSpec is frozen and holds mappings (not hashable): memoise in its instance dict
    cache = spec.__dict__.setdefault("_memo", {})
    if key not in cache:
        cache[key] = make()
    return cache[key]


def cells_of(spec: JobSpec) -> list[Cell]:
    """The job's cells in flat-index order."""
    return list(
        _memo(spec, "cells", lambda: tuple(region_cells(dict(spec.envelope), spec.regions)))
    )


def problems_of(spec: JobSpec) -> list[LmiProblem]:
    """The job's distinct LMI problems, sorted."""
    return list(_memo(spec, "problems", lambda: tuple(lmi_problems(spec, cells_of(spec)))))


def plan_units(spec: JobSpec) -> list[Unit]:
    """Every unit of the job in a deterministic order (cells, fidelities, controllers,
    chunks; then the LMI batches)."""
    units: list[Unit] = []
    n = spec.samples_per_cell
    chunk = spec.certify.chunk
    steps = spec.horizon / spec.dt_out
    for cell in cells_of(spec):
        for fid in spec.fidelity:
            for ctrl in spec.controller:
                for k, start in enumerate(range(0, n, chunk)):
                    stop = min(start + chunk, n)
                    units.append(
                        Unit(
                            unit_id=f"sim/{cell.cell_id}/{fid}/{ctrl}/k{k:02d}",
                            kind="sim",
                            n_samples=stop - start,
                            cost=(stop - start) * steps * FIDELITY_COST[fid],
                            cell=cell.index,
                            fidelity=fid,
                            controller=ctrl,
                            start=start,
                            stop=stop,
                        )
                    )
    probs = problems_of(spec)
    b = spec.lmi.batch
    for j, first in enumerate(range(0, len(probs), b)):
        idx = tuple(range(first, min(first + b, len(probs))))
        units.append(Unit(f"lmi/b{j:03d}", "lmi", 0, _LMI_COST * len(idx), problems=idx))
    return units


def _unit(spec: JobSpec, unit_id: str) -> Unit:
    for u in plan_units(spec):
        if u.unit_id == unit_id:
            return u
    raise SpecError("unit_id", unit_id, f"not a unit of job {spec.name!r} (see plan_units)")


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
    )


def compute_unit(spec: JobSpec, unit_id: str) -> pa.Table:
    """Compute one unit. Pure: the same spec and id give the same table.

    A sim unit returns one row per sample (cell, sample, fidelity, controller, the
    parameters, the metrics, passed, failed_criterion, severity); an lmi unit one row
    per LMI problem. An unknown id is a :class:`SpecError`.
    """
    unit = _unit(spec, unit_id)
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
    cell = cells_of(spec)[unit.cell]
    params = cell_samples(spec, cell, unit.start, unit.stop)
    cols = simulate_metrics(spec, unit.fidelity, unit.controller, params)
    passed, failed, severity = evaluate(cols, spec.criteria)
    n = unit.n_samples
    data: dict[str, pa.Array] = {
        "cell": pa.array(np.full(n, cell.index, np.int32)),
        "sample": pa.array(np.arange(unit.start, unit.stop, dtype=np.int32)),
        "fidelity": pa.array([unit.fidelity] * n, pa.string()),
        "controller": pa.array([unit.controller] * n, pa.string()),
    }
    for k, v in parameter_columns(params).items():
        data[k] = pa.array(np.asarray(v, np.float64))
    for k, v in cols.items():
        if k not in data:
            data[k] = pa.array(v)
    data["passed"] = pa.array(passed)
    data["failed_criterion"] = pa.array(failed, pa.string())
    data["severity"] = pa.array(severity)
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
    probs = problems_of(spec)
    rows = []
    for i in unit.problems:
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
        rows.append(head | {k: v for k, v in row.items() if k not in head})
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
