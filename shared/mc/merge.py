"""Merge unit results into a certificate: samples, per-cell verdicts, LMI rows.

Merging needs exactly the planned units, concatenates them in plan order (so the
mapping's order never matters) and a unit given twice under one id counts once by
construction. Regions rows are one per cell × fidelity × controller (plan order).
:func:`merge_samples` takes the samples already assembled in plan order instead of one
table per unit (checked row by row), for results held in large batches.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from bpicert.shared.errors import SchemaError, SpecError
from bpicert.shared.mc.envelope import PARAMETERS
from bpicert.shared.mc.lmicells import (
    NOT_CERTIFICATES,
    cell_geometry,
    cell_lmi_verdict,
    cell_problem,
    is_delay_notion,
)
from bpicert.shared.mc.spec import JobSpec
from bpicert.shared.mc.verdict import cell_verdict, clopper_pearson
from bpicert.shared.mc.work import cells_of, plan_groups, plan_units, problems_of, rows_to_table

__all__ = ["Certificate", "merge_units", "merge_samples"]


@dataclass(frozen=True)
class Certificate:
    """A complete certificate in memory: the spec and three Arrow tables."""

    spec: JobSpec
    samples: pa.Table
    regions: pa.Table
    lmi: pa.Table

    @property
    def n_samples(self) -> int:
        """Trajectories in the certificate (all cells × fidelities × controllers)."""
        return self.samples.num_rows


def merge_units(spec: JobSpec, results: Mapping[str, pa.Table]) -> Certificate:
    """Build the certificate from every planned unit's table.

    Raises
    ------
    SpecError
        On field ``units`` when units are missing or not part of the plan (both listed).
    SchemaError
        When a unit's table does not have the rows or columns its unit implies.
    """
    plan = plan_units(spec)
    planned = {u.unit_id for u in plan}
    missing = [u.unit_id for u in plan if u.unit_id not in results]
    extra = sorted(set(results) - planned)
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)}: {', '.join(missing[:20])}")
        if extra:
            parts.append(f"not in the plan {len(extra)}: {', '.join(extra[:20])}")
        raise SpecError("units", "; ".join(parts), "exactly the units of plan_units(spec)")

    sims = [u for u in plan if u.kind == "sim"]
    tables = []
    for u in sims:
        t = results[u.unit_id]
        if t.num_rows != u.n_samples:
            raise SchemaError(f"unit {u.unit_id}: {t.num_rows} rows, expected {u.n_samples}")
        if tables and not t.schema.equals(tables[0].schema):
            raise SchemaError(f"unit {u.unit_id}: columns differ from {sims[0].unit_id}")
        tables.append(t)
    # one chunk: a chunk per unit makes every later pass (regions, Parquet) slow
    samples = pa.concat_tables(tables).combine_chunks() if tables else _empty_samples()
    lmi = [results[u.unit_id] for u in plan if u.kind == "lmi"]
    return _certificate(spec, samples, lmi)


def merge_samples(
    spec: JobSpec, samples: pa.Table, lmi_results: Mapping[str, pa.Table]
) -> Certificate:
    """Build the certificate from the whole samples table and every LMI unit's table.

    For callers that hold results in large batches rather than one table per unit (the
    service's aggregator: a million one-row tables would take gigabytes as Arrow
    objects). ``samples`` must already be in plan order — one block of
    ``samples_per_cell`` rows per cell × fidelity × controller (plan order), each in
    sample order — which is checked, as is that ``lmi_results`` holds exactly the
    planned LMI units.

    Raises
    ------
    SpecError
        On field ``units`` when LMI units are missing or not part of the plan.
    SchemaError
        When the samples are not exactly the plan's, in plan order.
    """
    planned = [u.unit_id for g in plan_groups(spec) if g.kind == "lmi" for u in g.units()]
    missing = [u for u in planned if u not in lmi_results]
    extra = sorted(set(lmi_results) - set(planned))
    if missing or extra:
        raise SpecError(
            "units",
            f"LMI units missing {missing[:20]}, not in the plan {extra[:20]}",
            "exactly the LMI units of plan_units(spec)",
        )
    _check_plan_order(spec, samples)
    samples = samples.combine_chunks() if samples.num_rows else _empty_samples()
    return _certificate(spec, samples, [lmi_results[u] for u in planned])


def _check_plan_order(spec: JobSpec, samples: pa.Table) -> None:
    """Every planned (cell, fidelity, controller, sample) row exactly once, in plan order."""
    import pyarrow.compute as pc

    n = spec.samples_per_cell
    n_fid, n_ctrl = len(spec.fidelity), len(spec.controller)
    blocks = len(cells_of(spec)) * n_fid * n_ctrl
    if samples.num_rows != blocks * n:
        raise SchemaError(f"samples: {samples.num_rows} rows, the plan has {blocks * n}")
    if not n:
        return
    block = np.arange(blocks).repeat(n)
    expected = {
        "cell": block // (n_fid * n_ctrl),
        "fidelity": block // n_ctrl % n_fid,
        "controller": block % n_ctrl,
        "sample": np.tile(np.arange(n), blocks),
    }
    names = {"fidelity": spec.fidelity, "controller": spec.controller}
    for col, want in expected.items():
        if col not in samples.column_names:
            raise SchemaError(f"samples: no column {col!r}")
        got = samples.column(col)
        if col in names:
            got = pc.index_in(got, value_set=pa.array(list(names[col]), pa.string()))
        values = got.to_numpy(zero_copy_only=False)
        if not np.array_equal(values, want):
            raise SchemaError(f"samples: column {col!r} is not in plan order")


def _certificate(spec: JobSpec, samples: pa.Table, lmi_tables: list[pa.Table]) -> Certificate:
    rows = [r for t in lmi_tables for r in t.to_pylist()]
    rows.sort(key=lambda r: r["problem"])
    if [r["problem"] for r in rows] != list(range(len(problems_of(spec)))):
        raise SchemaError("LMI units do not hold every problem exactly once")
    lmi = rows_to_table(rows)
    regions = _regions(spec, samples, rows)
    return Certificate(spec=spec, samples=samples, regions=regions, lmi=lmi)


def _empty_samples() -> pa.Table:
    """The samples table of a job without samples (e.g. an LMI-only job)."""
    cols: dict[str, pa.Array] = {
        "cell": pa.array([], pa.int32()),
        "sample": pa.array([], pa.int32()),
        "fidelity": pa.array([], pa.string()),
        "controller": pa.array([], pa.string()),
    }
    cols |= {p.column: pa.array([], pa.float64()) for p in PARAMETERS.values()}
    cols |= {
        "passed": pa.array([], pa.bool_()),
        "failed_criterion": pa.array([], pa.string()),
        "severity": pa.array([], pa.float64()),
    }
    return pa.table(cols)


def _regions(spec: JobSpec, samples: pa.Table, lmi_rows: list[dict]) -> pa.Table:
    cells = cells_of(spec)
    problems = problems_of(spec)
    by_problem = {problems[r["problem"]]: r for r in lmi_rows}
    sample_col = samples.column("sample").to_numpy()
    cell_col = samples.column("cell").to_numpy()
    n_cell = spec.samples_per_cell
    fid_col = samples.column("fidelity").to_pylist()
    ctrl_col = samples.column("controller").to_pylist()
    passed = samples.column("passed").to_numpy(zero_copy_only=False)
    severity = samples.column("severity").to_numpy()
    max_err = (
        samples.column("max_abs_err_rad").to_numpy()
        if "max_abs_err_rad" in samples.column_names
        else np.zeros(len(severity))
    )
    failed = samples.column("failed_criterion").to_pylist()
    param_cols = [p.column for p in PARAMETERS.values()]
    params = {c: samples.column(c).to_numpy() for c in param_cols}
    level = 1.0 - spec.delta_cell
    out: list[dict] = []
    block = 0
    for cell in cells:
        geo = cell_geometry(spec, cell)
        for fid in spec.fidelity:
            for ctrl in spec.controller:
                # samples are concatenated in plan order: each cell × fidelity × controller
                # is one contiguous block of n_cell rows
                idx = np.arange(block * n_cell, (block + 1) * n_cell)
                block += 1
                if n_cell and not (
                    (cell_col[idx] == cell.index).all()
                    and fid_col[idx[0]] == fid == fid_col[idx[-1]]
                    and ctrl_col[idx[0]] == ctrl == ctrl_col[idx[-1]]
                ):
                    where = f"{cell.cell_id}/{fid}/{ctrl}"
                    raise SchemaError(f"samples of {where} are not in plan order")
                k = int(np.count_nonzero(~passed[idx]))
                lo, hi = clopper_pearson(k, len(idx), level)
                row: dict = {"cell": cell.index, "fidelity": fid, "controller": ctrl}
                for axis, a_lo, a_hi in cell.bounds:
                    col = PARAMETERS[axis].column
                    row[f"{col}_lo"], row[f"{col}_hi"] = a_lo, a_hi
                row |= {
                    "n": len(idx),
                    "failures": k,
                    "fail_rate_lo": lo,
                    "fail_rate_hi": hi,
                    "ci_level": level,
                    "epsilon": spec.certify.epsilon,
                    "delta_cell": spec.delta_cell,
                    "n_required": spec.n_required,
                    "verdict": cell_verdict(
                        len(idx), k, spec.certify.epsilon, spec.delta_cell
                    ).value,
                }
                worst = None
                if k:
                    bad = idx[~passed[idx]]
                    # largest severity, then largest error, then lowest sample index
                    e = np.where(np.isnan(max_err[bad]), np.inf, max_err[bad])
                    worst = int(bad[np.lexsort((sample_col[bad], -e, -severity[bad]))[0]])
                row["worst_sample"] = None if worst is None else int(sample_col[worst])
                row["worst_failed_criterion"] = None if worst is None else failed[worst]
                row["worst_severity"] = None if worst is None else float(severity[worst])
                for c in param_cols:
                    row[f"worst_{c}"] = None if worst is None else float(params[c][worst])
                row |= {
                    "inc_lo_rad": geo.inc_lo,
                    "inc_hi_rad": geo.inc_hi,
                    "beta_need_rad": geo.beta_need,
                    "delay_hi_min": geo.delay_hi,
                    "build_rate_hi_rad_per_min": geo.build_rate_hi,
                }
                any_ok = False
                for notion in spec.lmi.notions:
                    r = by_problem[cell_problem(spec, cell, ctrl, notion)]
                    ok, beta, delay = cell_lmi_verdict(geo, notion, r)
                    key = f"lmi_{notion.replace('-', '_')}"
                    row[f"{key}_certified"] = ok
                    row[f"{key}_beta_max_rad"] = beta
                    row[f"{key}_delay_max_min"] = delay
                    # a delay-free notion proves nothing about a loop with delay
                    counts = is_delay_notion(notion) or geo.delay_hi == 0
                    if notion not in NOT_CERTIFICATES and counts:
                        any_ok = any_ok or ok
                row["lmi_certified"] = any_ok if spec.lmi.notions else None
                out.append(row)
    table = rows_to_table(out)
    # columns that are null in every row still get their real type (a stable schema)
    for i, f in enumerate(table.schema):
        if pa.types.is_null(f.type):
            typ = _NULL_TYPES.get(f.name, pa.float64())
            table = table.set_column(i, f.name, table.column(i).cast(typ))
    return table


_NULL_TYPES = {
    "worst_sample": pa.int64(),
    "worst_failed_criterion": pa.string(),
    "lmi_certified": pa.bool_(),
}
