"""Merge unit results into a certificate: samples, per-cell verdicts, LMI rows.

The merge *replays* the job: it drives a fresh refinement tree per grid cell × map
(:class:`~bpicert.shared.mc.refine.MapTree`) with the results, so it needs exactly the
units the job's rule asked for and reaches the same decisions whatever the order the
results came in (a unit given twice under one id counts once by construction; a unit
simulated past its cell's decision, as an eager scheduler may do, is dropped). Without
refinement that is every planned unit, as before.

Memory and time are linear in the job and bounded per grid cell: a first pass reads each
unit's ``passed``, ``limit_ratio`` and ``max_abs_err_rad`` columns (per-cell aggregates:
counts and the worst counterexample), and the samples are produced on demand, one grid
cell × map at a time (:class:`SampleStream`), so a certificate writer can stream them
into Parquet row groups without the whole job in memory. No step loops over rows in
Python.

Regions rows are one per evaluated cell × fidelity × controller: grid cells in plan
order, each followed by its refinement depth first.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from itertools import groupby

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from bpicert.shared.errors import SchemaError, SpecError
from bpicert.shared.mc.certificate import Certificate
from bpicert.shared.mc.envelope import PARAMETERS
from bpicert.shared.mc.lmicells import (
    NOT_CERTIFICATES,
    cell_geometry,
    cell_lmi_verdict,
    cell_problems,
    is_delay_notion,
)
from bpicert.shared.mc.refine import MapTree, Node
from bpicert.shared.mc.schema import fail_rate_bounds
from bpicert.shared.mc.spec import JobSpec
from bpicert.shared.mc.work import (
    Unit,
    job_trees,
    lmi_units,
    problems_of,
    rows_to_table,
    sim_unit,
    unit_of,
)

__all__ = ["SampleStream", "merge_units", "sample_table", "SAMPLE_ROW_GROUP"]

#: rows per batch (Parquet row group) when samples are streamed
SAMPLE_ROW_GROUP = 65_536


class SampleStream:
    """samples.parquet's rows, produced on demand from the unit results.

    Iterating yields :class:`pyarrow.RecordBatch` es in certificate order (one grid cell ×
    map at a time), reading the results mapping again; it may be iterated more than once.
    """

    def __init__(
        self, schema: pa.Schema, num_rows: int, source: Callable[[], Iterator[pa.RecordBatch]]
    ) -> None:
        self.schema = schema
        self.num_rows = num_rows
        self._source = source

    def __iter__(self) -> Iterator[pa.RecordBatch]:
        yield from self._source()

    def read_all(self) -> pa.Table:
        """The whole table in memory (small jobs, tests)."""
        return pa.Table.from_batches(list(self), schema=self.schema)


def sample_table(cert: Certificate) -> pa.Table:
    """A certificate's samples as one table (read into memory if streamed)."""
    s = cert.samples
    return s if isinstance(s, pa.Table) else s.read_all()


@dataclass
class _Fed:
    """What the merge knows of one tree: its fed units and its failures (by gid)."""

    tree: MapTree
    fid: str
    ctrl: str
    units: list[Unit] = field(default_factory=list)
    first_gid: list[int] = field(default_factory=list)
    fail_gid: list[np.ndarray] = field(default_factory=list)
    fail_sev: list[np.ndarray] = field(default_factory=list)
    fail_err: list[np.ndarray] = field(default_factory=list)

    def locate(self, gid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(index into :attr:`units`, row in that unit's table) of each gid."""
        starts = np.asarray(self.first_gid, np.int64)
        u = np.searchsorted(starts, gid, side="right") - 1
        return u, gid - starts[u]

    def failures(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(gid, limit_ratio, max_abs_err_rad) of every failed sample, by gid."""

        def cat(xs: list[np.ndarray], t: type) -> np.ndarray:
            return np.concatenate(xs) if xs else np.zeros(0, t)

        gid = cat(self.fail_gid, np.int64)
        order = np.argsort(gid, kind="stable")
        return (
            gid[order],
            cat(self.fail_sev, np.float64)[order],
            cat(self.fail_err, np.float64)[order],
        )


def _bad_units(missing: list[str], extra: list[str]) -> SpecError:
    parts = []
    if missing:
        parts.append(f"missing {len(missing)}: {', '.join(missing[:20])}")
    if extra:
        parts.append(f"not in the plan {len(extra)}: {', '.join(extra[:20])}")
    return SpecError("units", "; ".join(parts), "exactly the units of the job's plan")


#: units checked and fed at once: from a mapping that concatenates (views of stored
#: tables), and from any other (tables it may have read from disk, held meanwhile)
_BULK_PIECE = 65_536
_PIECE = 32


class _Replay:
    """Drive every tree with the results; collect aggregates and check the unit set."""

    def __init__(self, spec: JobSpec, results: Mapping[str, pa.Table]) -> None:
        self.spec = spec
        self.results = results
        self.schema: pa.Schema | None = None
        self.first_sim = ""
        self.handed: set[str] = set()
        self.missing: list[str] = []
        self.bulk = hasattr(results, "concat")
        self.piece = _BULK_PIECE if self.bulk else _PIECE
        self.fed = [_Fed(t, fid, ctrl) for (_, fid, ctrl), t in job_trees(spec).items()]
        for f in self.fed:
            self._drive(f)

    def _drive(self, f: _Fed) -> None:
        tree = f.tree
        while not tree.done:
            absent: list[Unit] = []
            # take() lists a cell's ranges together: each run of one cell is checked and
            # fed at once, so a cell of a million one-sample units costs a few µs a unit
            for _, run in groupby(tree.take(eager=True), key=lambda t: id(t[0])):
                units = [sim_unit(self.spec, c, f.fid, f.ctrl, a, b) for c, a, b in run]
                self.handed.update(u.unit_id for u in units)
                for i in range(0, len(units), self.piece):
                    absent += self._feed_piece(f, units[i : i + self.piece])
            still = [u.unit_id for u in absent if not tree.nodes[u.cell_id].decision]
            if still:
                self.missing += still
                return

    def _feed_piece(self, f: _Fed, units: list[Unit]) -> list[Unit]:
        """Feed the units of ``units`` that have results; return the others. A mapping
        that concatenates (many units per stored table) is asked for presence and then
        for the rows at once; any other is read once per unit (it may read from disk)."""
        present: list[Unit] = []
        absent: list[Unit] = []
        tables: list[pa.Table] = []
        for u in units:
            if self.bulk:
                there = u.unit_id in self.results
            else:
                table = self.results.get(u.unit_id)
                there = table is not None
                if there:
                    tables.append(table)
            (present if there else absent).append(u)
        if present:
            self._feed(f, present, None if self.bulk else tables)
        return absent

    def _feed(self, f: _Fed, units: list[Unit], tables: list[pa.Table] | None) -> None:
        """Check the results of consecutive units of one cell (``tables``: theirs, or
        None to ask the mapping) and feed them to the tree."""
        whole = self._rows(units, tables)
        u0 = units[0]
        passed = whole.column("passed").to_numpy(zero_copy_only=False).astype(bool)
        counted, first = f.tree.feed_run(u0.cell_id, [(u.start, u.stop) for u in units], passed)
        gid = first
        for u, c in zip(units, counted, strict=True):
            if c:  # else simulated past the cell's decision: not part of it
                f.units.append(u)
                f.first_gid.append(gid)
                gid += u.n_samples
        rows = np.repeat(np.asarray(counted, bool), [u.n_samples for u in units])
        bad = np.flatnonzero(rows & ~passed)
        if bad.size:
            # counted rows are numbered consecutively from `first`
            f.fail_gid.append(first + np.cumsum(rows)[bad] - 1)
            f.fail_sev.append(whole.column("limit_ratio").to_numpy()[bad])
            f.fail_err.append(
                whole.column("max_abs_err_rad").to_numpy()[bad]
                if "max_abs_err_rad" in whole.column_names
                else np.zeros(bad.size)
            )

    def _rows(self, units: list[Unit], tables: list[pa.Table] | None) -> pa.Table:
        """The units' rows concatenated, checked: each unit holds its own positions of
        its cell's sequence (the ``sample`` column), of one map, with the job's columns.
        The checks run on the whole run; a unit at fault is then looked for and named."""
        ids = [u.unit_id for u in units]
        try:
            whole = _concat(self.results, ids, None) if tables is None else pa.concat_tables(tables)
        except pa.ArrowInvalid:  # columns differ between the units
            whole = None
        if whole is not None and self.schema is None:
            self.schema, self.first_sim = whole.schema, ids[0]
        want = {"cell_id": units[0].cell_id, "fidelity": units[0].fidelity,
                "controller": units[0].controller}  # fmt: skip
        positions = np.concatenate([np.arange(u.start, u.stop) for u in units])
        if (
            whole is not None
            and whole.schema.equals(self.schema)
            and whole.num_rows == len(positions)
            and np.array_equal(whole.column("sample").to_numpy(), positions)
            and all(pc.all(pc.equal(whole.column(k), v)).as_py() for k, v in want.items())
        ):
            return whole
        for k, u in enumerate(units):  # something is wrong: name the first unit at fault
            table = self.results[u.unit_id] if tables is None else tables[k]
            if table.num_rows != u.n_samples:
                n = table.num_rows
                raise SchemaError(f"unit {u.unit_id}: {n} rows, expected {u.n_samples}")
            if self.schema is None:
                self.schema, self.first_sim = table.schema, u.unit_id
            elif not table.schema.equals(self.schema):
                raise SchemaError(f"unit {u.unit_id}: columns differ from {self.first_sim}")
            for name, v in want.items():
                if not pc.all(pc.equal(table.column(name), v)).as_py():
                    raise SchemaError(f"unit {u.unit_id}: its rows are not {name} {v}")
            if not np.array_equal(table.column("sample").to_numpy(), np.arange(u.start, u.stop)):
                raise SchemaError(f"unit {u.unit_id}: its rows are not samples {u.start}–{u.stop}")
        raise SchemaError(f"units {ids[0]} … {ids[-1]}: their rows do not concatenate")


def merge_units(
    spec: JobSpec, results: Mapping[str, pa.Table], *, stream: bool = False
) -> Certificate:
    """Build the certificate from the unit tables of a job.

    ``results`` maps unit id → table; it is read once for the aggregates and, with
    ``stream=True``, again whenever the returned :class:`SampleStream` is iterated (so it
    may read each table from disk on demand). ``stream=False`` puts the samples in one
    in-memory table (one chunk).

    Raises
    ------
    SpecError
        On field ``units`` when units are missing or not part of the plan (both listed).
    SchemaError
        When a unit's table does not have the rows or columns its unit implies.
    """
    rep = _Replay(spec, results)
    extra = []
    trees = {(f.tree.root.cell.index, f.fid, f.ctrl): f.tree for f in rep.fed}
    lmi_wanted = [] if rep.missing else lmi_units(spec, trees)
    lmi_ids = {u.unit_id for _, u in lmi_wanted}
    for uid in results:
        if uid in rep.handed or uid in lmi_ids:
            continue
        try:
            u = unit_of(spec, uid)
        except SpecError:
            extra.append(uid)
            continue
        # a range of a cell the replay created, past its decision, is dropped; else extra
        known = u.kind == "sim" and any(
            u.cell_id in f.tree.nodes and f.fid == u.fidelity and f.ctrl == u.controller
            for f in rep.fed
        )
        if not known:
            extra.append(uid)
    missing = rep.missing + [uid for uid in sorted(lmi_ids) if uid not in results]
    if missing or extra:
        raise _bad_units(missing, sorted(extra))

    lmi_rows, by_problem = _lmi(spec, results, lmi_wanted)
    regions = _regions(spec, rep, results, by_problem)
    schema = rep.schema if rep.schema is not None else _empty_samples().schema
    total = sum(n.held for f in rep.fed for n in f.tree.leaves())
    samples = SampleStream(schema, total, lambda: _sample_batches(rep, results, schema))
    return Certificate(
        spec=spec,
        samples=samples if stream else samples.read_all().combine_chunks(),
        regions=regions,
        lmi=lmi_rows,
    )


def _lmi(spec, results, wanted) -> tuple[pa.Table, dict]:
    """lmi.parquet's rows (by problem number) and problem → row."""
    if not spec.refine.levels:
        rows = [r for _, u in wanted for r in results[u.unit_id].to_pylist()]
        rows.sort(key=lambda r: r["problem"])
        if [r["problem"] for r in rows] != list(range(len(problems_of(spec)))):
            raise SchemaError("LMI units do not hold every problem exactly once")
        probs = problems_of(spec)
        return rows_to_table(rows), {probs[r["problem"]]: r for r in rows}
    rows, by_problem = [], {}
    for i, (problem, u) in enumerate(wanted):
        got = results[u.unit_id].to_pylist()
        if len(got) != 1:
            raise SchemaError(f"unit {u.unit_id}: {len(got)} rows, expected 1")
        row = got[0] | {"problem": i}
        rows.append(row)
        by_problem[problem] = row
    return rows_to_table(rows), by_problem


def _empty_samples() -> pa.Table:
    """The samples table of a job without samples (e.g. an LMI-only job)."""
    cols: dict[str, pa.Array] = {
        "cell": pa.array([], pa.int32()),
        "cell_id": pa.array([], pa.string()),
        "sample": pa.array([], pa.int32()),
        "stream_level": pa.array([], pa.int8()),
        "stream_index": pa.array([], pa.int64()),
        "fidelity": pa.array([], pa.string()),
        "controller": pa.array([], pa.string()),
    }
    cols |= {p.column: pa.array([], pa.float64()) for p in PARAMETERS.values()}
    cols |= {
        "passed": pa.array([], pa.bool_()),
        "failed_criterion": pa.array([], pa.string()),
        "limit_ratio": pa.array([], pa.float64()),
    }
    return pa.table(cols)


def _worst(f: _Fed, node: Node, fails: tuple) -> tuple[int | None, int | None]:
    """(position in the node's sequence, gid) of its worst failed sample, or Nones:
    largest limit ratio, then largest error (NaN counts as infinite), then lowest position."""
    fail_gid, sev, err = fails
    gids = node.gid
    if not fail_gid.size:
        return None, None
    hit = np.isin(gids, fail_gid)
    pos = np.flatnonzero(hit)
    if not pos.size:
        return None, None
    at = np.searchsorted(fail_gid, gids[pos])
    e = np.where(np.isnan(err[at]), np.inf, err[at])
    best = pos[np.lexsort((pos, -e, -sev[at]))[0]]
    return int(best), int(gids[best])


def _regions(spec: JobSpec, rep: _Replay, results, by_problem: dict) -> pa.Table:
    param_cols = [p.column for p in PARAMETERS.values()]
    out: list[dict] = []
    for f in rep.fed:
        fails = f.failures()
        for node in f.tree.walk():
            out.append(_row(spec, f, node, fails, results, by_problem, param_cols))
    table = rows_to_table(out)
    # columns that are null in every row still get their real type (a stable schema)
    for i, fld in enumerate(table.schema):
        if pa.types.is_null(fld.type):
            typ = _NULL_TYPES.get(fld.name, pa.float64())
            if fld.name.endswith("_certified"):
                typ = pa.bool_()
            elif fld.name.startswith("lmi_") and fld.name.endswith("_problem"):
                typ = pa.int64()
            table = table.set_column(i, fld.name, table.column(i).cast(typ))
    return table


def _row(spec, f: _Fed, node: Node, fails, results, by_problem, param_cols) -> dict:
    cell = node.cell
    level = cell.level
    delta = spec.delta_at(level)
    n = node.held
    k = int(n - np.count_nonzero(f.tree.passed[node.gid]))
    level_ = 1.0 - delta
    lo, hi = fail_rate_bounds(k, n, level_)
    row: dict = {
        "cell": cell.index,
        "cell_id": cell.cell_id,
        "level": level,
        "leaf": node.leaf,
        "parent": cell.parent_id,
        "fidelity": f.fid,
        "controller": f.ctrl,
    }
    for axis, a_lo, a_hi in cell.bounds:
        col = PARAMETERS[axis].column
        row[f"{col}_lo"], row[f"{col}_hi"] = a_lo, a_hi
    row |= {
        "n": n,
        "failures": k,
        # one-sided Clopper–Pearson bounds, each at confidence 1 − δ_cell
        "fail_rate_lo": lo,
        "fail_rate_hi": hi,
        "ci_level": level_,
        "epsilon": spec.certify.epsilon,
        "delta_cell": delta,
        "n_required": spec.n_required_at(level),
        "verdict": node.verdict.value,
    }
    pos, gid = _worst(f, node, fails) if k else (None, None)
    worst: dict | None = None
    if gid is not None:
        u, r = f.locate(np.array([gid]))
        t = results[f.units[int(u[0])].unit_id].slice(int(r[0]), 1).to_pylist()[0]
        worst = t
    row["worst_sample"] = pos
    row["worst_failed_criterion"] = None if worst is None else worst["failed_criterion"]
    row["worst_limit_ratio"] = None if worst is None else float(worst["limit_ratio"])
    for c in param_cols:
        row[f"worst_{c}"] = None if worst is None else float(worst[c])
    geo = cell_geometry(spec, cell)
    row |= {
        "inc_lo_rad": geo.inc_lo,
        "inc_hi_rad": geo.inc_hi,
        "beta_need_rad": geo.beta_need,
        "delay_hi_min": geo.delay_hi,
        "build_rate_hi_rad_per_min": geo.build_rate_hi,
    }
    any_ok = False
    for notion in spec.lmi.notions:
        key = f"lmi_{notion.replace('-', '_')}"
        if not node.leaf:  # LMI verdicts are per leaf
            row[f"{key}_certified"] = None
            row[f"{key}_beta_max_rad"] = None
            row[f"{key}_delay_max_min"] = None
            row[f"{key}_problem"] = None
            continue
        # the worst over the cell's corners for this notion (docs/lmi.md §5)
        rows = [by_problem[p] for p in cell_problems(spec, cell, f.ctrl, notion)]
        v = cell_lmi_verdict(geo, notion, rows)
        ok = v.certified
        row[f"{key}_certified"] = ok
        row[f"{key}_beta_max_rad"] = v.beta_max_rad
        row[f"{key}_delay_max_min"] = v.delay_max_min
        row[f"{key}_problem"] = int(rows[v.binding]["problem"])
        # a delay-free notion proves nothing about a loop with delay
        counts = is_delay_notion(notion) or geo.delay_hi == 0
        if notion not in NOT_CERTIFICATES and counts:
            any_ok = any_ok or ok
    row["lmi_certified"] = any_ok if spec.lmi.notions and node.leaf else None
    return row


def _sample_batches(rep: _Replay, results, schema: pa.Schema) -> Iterator[pa.RecordBatch]:
    """The samples in certificate order, in batches of about :data:`SAMPLE_ROW_GROUP`
    rows (a batch per unit would make a Parquet row group per unit: one-row units write
    100× slower)."""
    held: list[pa.RecordBatch] = []
    rows = 0
    for batch in _tree_batches(rep, results, schema):
        held.append(batch)
        rows += batch.num_rows
        if rows >= SAMPLE_ROW_GROUP:
            yield from pa.Table.from_batches(held, schema).combine_chunks().to_batches()
            held, rows = [], 0
    if held:
        yield from pa.Table.from_batches(held, schema).combine_chunks().to_batches()


def _concat(results, unit_ids: list[str], schema: pa.Schema) -> pa.Table:
    """The units' rows, in order, as one table. A results mapping that holds many units
    per stored table may offer ``concat(unit_ids)`` to do it in pieces of many units
    (the service's aggregator does: a million one-row tables would take minutes to
    concatenate)."""
    if not unit_ids:
        return _empty_samples().cast(schema)
    concat = getattr(results, "concat", None)
    if concat is not None:
        return concat(unit_ids)
    return pa.concat_tables([results[u] for u in unit_ids])


def _tree_batches(rep: _Replay, results, schema: pa.Schema) -> Iterator[pa.RecordBatch]:
    """Per tree, its leaves depth first, each leaf's samples by position in its sequence."""
    for f in rep.fed:
        leaves = list(f.tree.leaves())
        root = f.tree.root
        if root.leaf and sum(u.n_samples for u in f.units) == root.held:
            # the grid cell is its own leaf: its units, in order, are its samples
            ids = [u.unit_id for u in f.units]
            piece = _BULK_PIECE if hasattr(results, "concat") else _PIECE
            for i in range(0, len(ids), piece):
                yield from _concat(results, ids[i : i + piece], schema).to_batches(
                    SAMPLE_ROW_GROUP
                )
            continue
        where = [f.locate(leaf.gid) for leaf in leaves]
        used = np.unique(np.concatenate([u for u, _ in where])) if where else np.zeros(0, int)
        used_units = [f.units[int(i)] for i in used]
        # rows of the used units, concatenated: row j of unit used[i] is at base[i] + j
        base = np.cumsum([0] + [u.n_samples for u in used_units])[:-1]
        slot = np.full(len(f.units), -1, np.int64)
        slot[used] = np.arange(len(used))
        whole = _concat(results, [u.unit_id for u in used_units], schema)
        take = np.concatenate([base[slot[u]] + r for u, r in where]).astype(np.int64)
        rows = whole.take(pa.array(take))
        # each row under its leaf, at its position in the leaf's sequence
        leaf_of = np.repeat(np.arange(len(leaves), dtype=np.int32), [lf.held for lf in leaves])
        ids = pa.DictionaryArray.from_arrays(
            pa.array(leaf_of), pa.array([lf.cell.cell_id for lf in leaves], pa.string())
        ).cast(schema.field("cell_id").type)
        pos = [np.arange(lf.held, dtype=np.int32) for lf in leaves]
        rows = rows.set_column(rows.schema.get_field_index("cell_id"), schema.field("cell_id"), ids)
        rows = rows.set_column(
            rows.schema.get_field_index("sample"),
            schema.field("sample"),
            pa.array(np.concatenate(pos), schema.field("sample").type),
        )
        yield from rows.to_batches(SAMPLE_ROW_GROUP)


_NULL_TYPES = {
    "worst_sample": pa.int64(),
    "worst_failed_criterion": pa.string(),
    "lmi_certified": pa.bool_(),
    "parent": pa.string(),
}
