"""The certificate schema's versions: column names, and reading an older version.

A certificate's files say which schema they were written with (``bpicert.schema_version``
in every Parquet file and in ``manifest.json``); docs/certificate.md describes the current
one column by column. A reader accepts every version up to :data:`SCHEMA_VERSION` and
upgrades older tables in memory with :func:`upgrade`, so that everything downstream
(``report``, ``verify`` against an old baseline) sees one schema:

schema 1 → 2
    - columns renamed so that the name carries the unit or the meaning (:data:`RENAMED`);
    - ``status`` (int8 codes of the simulator) became ``sim_status``, the names ``ok``,
      ``diverged``, ``singular``, ``nonfinite``;
    - ``fail_rate_lo``/``fail_rate_hi`` were a two-sided Clopper–Pearson interval at
      ``ci_level``; they are now each a one-sided bound at ``ci_level`` (so a certified
      cell's ``fail_rate_hi`` is ≤ ε). Both are recomputed from ``n``, ``failures`` and
      ``ci_level`` on reading;
    - ``manifest.json`` appeared (checked when present; a schema-1 certificate has none, so
      its bytes cannot be checked, only its values).

schema 2 → 3
    - the HFM's drilling-cycle length and toolface position-loop gain became parameters
      (``[hfm]``, and samplable): samples.parquet gained ``t_cycle_min`` and ``k_p_per_min``,
      regions.parquet ``worst_t_cycle_min`` and ``worst_k_p_per_min``. Every earlier run used
      Table 4's 10 s and 1 s⁻¹ (the LFM uses neither), which the upgrade fills in (null worst
      values where a cell has no counterexample);
    - the HFM gained the ``release`` neutral phase, now the default; every earlier HFM run
      rotated the tool in the neutral phase, so a spec read from an older certificate gets
      ``neutral = "rotate"`` (:func:`upgrade_spec`) — its results, re-simulated worst cases
      and comparisons then mean what they meant when it was written.

schema 3 → 4 (adaptive refinement, docs/statistics.md §4–§6)
    - regions.parquet rows are cells of a refinement tree: ``cell_id`` (path id, ``c003``
      at the grid), ``level``, ``leaf``, ``parent``; a split cell's verdict is ``split``;
    - samples.parquet: ``cell_id`` (the leaf holding the sample), ``stream_level`` and
      ``stream_index`` (where it was drawn);
    - δ is spread over every map of the certificate (δ / (maps · cells · …)); a schema-3 (or
      older) certificate's ``delta_cell`` was δ / cells, per map. Reading an older certificate
      adds the new columns (a grid of leaves at level 0, each sample drawn by its cell's
      own stream) and keeps its ``delta_cell``.

schema 4 → 5 (LMI at each notion's worst corners, docs/lmi.md §5)
    - a cell's LMI verdict of a notion is the worst over the corners of the cell's box where
      that notion's bound can be smallest (before: one *upper* corner, the largest build
      rate and gains, for every notion — optimistic for the delay-free notions in a cell
      spanning a range of build rate or gain scale). regions.parquet gained
      ``lmi_<notion>_problem``, the ``problem`` of lmi.parquet that decides the cell's
      verdict of that notion. An older certificate keeps the verdicts it was written with:
      the upgrade adds ``lmi_<notion>_problem`` as null, and its problems are counted by the
      old rule (one per cell, controller and notion at the upper corner).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from types import MappingProxyType

import numpy as np
import pyarrow as pa

from bpicert.shared import paper
from bpicert.shared.mc import arrow
from bpicert.shared.mc.spec import JobSpec
from bpicert.shared.sim.contract import SampleStatus

__all__ = [
    "SCHEMA_VERSION",
    "LMI_CORNERS",
    "METRIC_COLUMNS",
    "LMI_COLUMNS",
    "RENAMED",
    "ADDED",
    "SIM_STATUS",
    "sim_status_array",
    "fail_rate_bounds",
    "upgrade",
    "upgrade_spec",
]

#: the schema this bpicert writes
SCHEMA_VERSION = 5
#: the first schema whose LMI problems are at each notion's own corners (docs/lmi.md §5)
LMI_CORNERS = 5
#: the first schema whose δ ledger spans every map (and has refinement columns)
WHOLE_CERTIFICATE_LEDGER = 4

#: metric (:mod:`bpicert.shared.sim.metrics`) → samples.parquet column, where the metric's
#: name alone carries neither its unit nor its meaning
METRIC_COLUMNS: Mapping[str, str] = MappingProxyType(
    {"iae_inc": "iae_inc_rad_min", "iae_azi": "iae_azi_rad_min", "iae": "iae_rad_min"}
)
#: LMI result key → lmi.parquet column, for the same reason
LMI_COLUMNS: Mapping[str, str] = MappingProxyType(
    {
        "kia": "kia_per_min",
        "loop_kia": "loop_kia_per_min",
        "loop_build_rate": "loop_build_rate_rad_per_min",
    }
)

#: schema 2 → 3: the columns that appeared, with the value every earlier run had
ADDED: Mapping[str, float] = MappingProxyType(
    {"t_cycle_min": paper.T_CYCLE, "k_p_per_min": paper.K_P}
)

#: schema 1 → 2: file → {old column: new column}
RENAMED: Mapping[str, Mapping[str, str]] = MappingProxyType(
    {
        "samples": MappingProxyType(
            {
                **METRIC_COLUMNS,
                "kii": "kii_per_min",
                "kia": "kia_per_min",
                "severity": "limit_ratio",
                "status": "sim_status",
            }
        ),
        "regions": MappingProxyType(
            {
                "worst_severity": "worst_limit_ratio",
                "worst_kii": "worst_kii_per_min",
                "worst_kia": "worst_kia_per_min",
                "kii_lo": "kii_per_min_lo",
                "kii_hi": "kii_per_min_hi",
                "kia_lo": "kia_per_min_lo",
                "kia_hi": "kia_per_min_hi",
            }
        ),
        "lmi": LMI_COLUMNS,
    }
)

#: the names of the simulator's status codes (:class:`~bpicert.shared.sim.contract.SampleStatus`),
#: index = code: ok, diverged, singular, nonfinite
SIM_STATUS = tuple(s.name.lower() for s in sorted(SampleStatus))


def sim_status_array(codes: np.ndarray) -> pa.DictionaryArray:
    """Status codes, shape ``(n,)``, as their names (:data:`SIM_STATUS`), dictionary-encoded.

    Raises ``pyarrow.ArrowInvalid`` for a code that is not a status.
    """
    return pa.DictionaryArray.from_arrays(
        arrow.numeric(np.asarray(codes, np.int8)), arrow.strings(SIM_STATUS), safe=True
    )


def fail_rate_bounds(failures: int, n: int, level: float) -> tuple[float, float]:
    """(lower, upper) Clopper–Pearson bounds on a cell's failure rate, each one-sided at
    confidence ``level``: P(rate < lower) ≤ 1 − level and P(rate > upper) ≤ 1 − level.

    With no failure, upper = 1 − (1 − level)^(1/n), which is ≤ ε exactly when n reaches the
    zero-failure sample count at δ = 1 − level.
    """
    from bpicert.shared.mc.verdict import clopper_pearson

    # a two-sided interval at 2·level − 1 puts (1 − level) in each tail
    return clopper_pearson(failures, n, 2 * level - 1)


def upgrade(version: int, name: str, table: pa.Table) -> pa.Table:
    """``table`` (file ``name`` of a certificate written with schema ``version``) in the
    current schema."""
    if version >= SCHEMA_VERSION:
        return table
    out = _upgrade_1(name, table) if version < 2 else table
    if version < 3:
        out = _hfm_parameters(name, out)
    out = _grid_as_tree(name, out)
    return _upper_corner(name, out) if version < LMI_CORNERS else out


def _upper_corner(name: str, table: pa.Table) -> pa.Table:
    """Schema 4 → 5: a null ``lmi_<notion>_problem`` after each notion's columns (the old
    verdict came from the cell's one upper-corner problem; it is kept as written)."""
    have = table.column_names
    n = table.num_rows
    if name != "regions":
        return table
    for col in have:
        key = col[: -len("_certified")]
        if not (col.startswith("lmi_") and col.endswith("_certified")) or key == "lmi":
            continue
        if f"{key}_problem" in table.column_names:
            continue
        after = next(c for c in (f"{key}_delay_max_min", f"{key}_beta_max_rad", col)
                      if c in table.column_names)  # fmt: skip
        at = table.schema.get_field_index(after) + 1
        table = table.add_column(at, f"{key}_problem", pa.nulls(n, pa.int64()))
    return table


def _hfm_parameters(name: str, out: pa.Table) -> pa.Table:
    """Schema 2 → 3 (module docstring)."""
    # each new column where the writer puts it: after the previous parameter's
    after = {"samples": "gain_scale", "regions": "worst_gain_scale"}.get(name)
    for col, value in ADDED.items():
        key = col if name == "samples" else f"worst_{col}"
        if after is None or key in out.column_names or after not in out.column_names:
            continue
        if name == "samples":
            arr = pa.array(np.full(out.num_rows, value))
        else:
            has = out.column("worst_sample").to_pylist()
            arr = pa.array([None if w is None else value for w in has], pa.float64())
        out = out.add_column(out.schema.get_field_index(after) + 1, key, arr)
        after = key
    return out


def upgrade_spec(version: int, spec: JobSpec) -> JobSpec:
    """The job of a certificate written with schema ``version`` as it ran then: before
    schema 3 the HFM's neutral phase rotated the tool (an [hfm] section did not exist)."""
    if version >= 3:
        return spec
    return replace(spec, hfm=replace(spec.hfm, neutral="rotate"))


def _grid_as_tree(name: str, table: pa.Table) -> pa.Table:
    """Schema 3 → 4: an unrefined certificate as a tree of level-0 leaves."""
    n = table.num_rows
    have = table.column_names
    if name not in ("regions", "samples") or "cell" not in have or "cell_id" in have:
        return table
    cells = table.column("cell").to_numpy(zero_copy_only=False).astype(np.int64)
    ids = pa.array([f"c{c:03d}" for c in np.unique(cells).tolist()], pa.string())
    cell_id = pa.DictionaryArray.from_arrays(
        pa.array(np.searchsorted(np.unique(cells), cells).astype(np.int32)), ids
    ).cast(pa.string())
    at = table.schema.get_field_index("cell") + 1
    if name == "regions":
        table = table.add_column(at, "cell_id", cell_id)
        table = table.add_column(at + 1, "level", pa.array(np.zeros(n, np.int64)))
        table = table.add_column(at + 2, "leaf", pa.array(np.ones(n, bool)))
        return table.add_column(at + 3, "parent", pa.nulls(n, pa.string()))
    table = table.add_column(at, "cell_id", cell_id)
    i = table.schema.get_field_index("sample") + 1
    sample = table.column("sample").to_numpy(zero_copy_only=False).astype(np.int64)
    table = table.add_column(i, "stream_level", pa.array(np.zeros(n, np.int8)))
    return table.add_column(i + 1, "stream_index", pa.array(sample))


def _upgrade_1(name: str, table: pa.Table) -> pa.Table:
    """Schema 1 → 2: renamed columns, named statuses, one-sided bounds."""
    renames = RENAMED[name]
    cols = [renames.get(c, c) for c in table.column_names]
    out = table.rename_columns(cols)
    if name == "samples" and "sim_status" in out.column_names:
        i = out.schema.get_field_index("sim_status")
        codes = out.column(i).to_numpy()
        out = out.set_column(i, "sim_status", sim_status_array(codes))
    if name == "regions" and {"n", "failures", "ci_level"} <= set(out.column_names):
        bounds = [
            fail_rate_bounds(int(k), int(n), float(level))
            for k, n, level in zip(
                out.column("failures").to_pylist(),
                out.column("n").to_pylist(),
                out.column("ci_level").to_pylist(),
                strict=True,
            )
        ]
        for j, col in enumerate(("fail_rate_lo", "fail_rate_hi")):
            if col in out.column_names:
                i = out.schema.get_field_index(col)
                out = out.set_column(i, col, pa.array([b[j] for b in bounds], pa.float64()))
    return out
