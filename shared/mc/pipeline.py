"""The public facade of Monte Carlo certification: split, compute, merge, write, read.

A job runs as pure functions, which the distributed service calls over Zenoh and
:func:`run_local` calls in one process::

    spec = load_spec("jobs/smoke.toml")
    results = {u.unit_id: compute_unit(spec, u.unit_id) for u in plan_units(spec)}
    cert = merge_units(spec, results)
    write_certificate(cert, "certificates/smoke", job_id="local")

Nothing here imports zenoh.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pyarrow as pa

from bpicert.shared.mc.certificate import Certificate, read_certificate, write_certificate
from bpicert.shared.mc.merge import merge_units, sample_table
from bpicert.shared.mc.spec import JobSpec, load_spec, parse_spec
from bpicert.shared.mc.work import Unit, compute_unit, job_trees, lmi_units, plan_units, sim_unit

__all__ = [
    "JobSpec",
    "Unit",
    "Certificate",
    "parse_spec",
    "load_spec",
    "plan_units",
    "compute_unit",
    "merge_units",
    "write_certificate",
    "read_certificate",
    "run_local",
    "tables_equal",
    "TIMING_COLUMNS",
]

#: LMI columns that hold wall-clock times; they differ between runs and are ignored
#: when certificates are compared
TIMING_COLUMNS = ("stat_solve_time_s", "stat_setup_time_s")


def run_local(
    spec: JobSpec,
    *,
    progress: Callable[[Unit, int, int], Any] | None = None,
    stream: bool = False,
    compute: Callable[[JobSpec, str], pa.Table] = compute_unit,
) -> Certificate:
    """Compute the job in this process and merge.

    Without refinement: every planned unit. With refinement the rule is applied as the
    results come (:class:`~bpicert.shared.mc.refine.MapTree`): each cell's next range is
    simulated only once the previous one is in, so nothing is simulated past a decision,
    then every leaf's LMI problems. ``progress(unit, done, total)`` is called after each
    unit (``total``: the units known so far). ``stream`` as in :func:`merge_units`.
    ``compute(spec, unit_id)`` computes one unit (:func:`compute_unit`, or a stand-in
    with its contract).
    """
    results: dict[str, pa.Table] = {}
    known = 0

    def run(unit: Unit) -> pa.Table:
        table = compute(spec, unit.unit_id)
        results[unit.unit_id] = table
        if progress is not None:
            progress(unit, len(results), known)
        return table

    if not spec.refine.levels:
        units = plan_units(spec)
        known = len(units)
        for unit in units:
            run(unit)
        return merge_units(spec, results, stream=stream)
    trees = job_trees(spec)
    while True:
        batch = [
            (tree, sim_unit(spec, c, fid, ctrl, a, b))
            for (_, fid, ctrl), tree in trees.items()
            for c, a, b in tree.take()
        ]
        if not batch:
            break
        known += len(batch)
        for tree, unit in batch:
            table = run(unit)
            passed = table.column("passed").to_numpy(zero_copy_only=False)
            tree.feed(unit.cell_id, unit.start, unit.stop, passed)
    lmi = [u for _, u in lmi_units(spec, trees)]
    known += len(lmi)
    for unit in lmi:
        run(unit)
    return merge_units(spec, results, stream=stream)


def _frames(cert: Certificate) -> dict[str, Any]:
    if cert.path is None:
        # in memory: through Parquet's type mapping, so that it compares with one read back
        import io

        import pyarrow.parquet as pq

        out = {}
        for name in ("samples", "regions", "lmi"):
            buf = io.BytesIO()
            table = sample_table(cert) if name == "samples" else getattr(cert, name)
            pq.write_table(table, buf)
            buf.seek(0)
            out[name] = pq.read_table(buf).to_pandas()
        return out
    return {"samples": cert.samples_df, "regions": cert.regions_df, "lmi": cert.lmi_df}


def tables_equal(a: Certificate, b: Certificate) -> bool:
    """True when samples, regions and lmi are identical (NaN equal to NaN), ignoring
    :data:`TIMING_COLUMNS` and the job-id metadata."""
    import pandas as pd

    fa, fb = _frames(a), _frames(b)
    for name in ("samples", "regions", "lmi"):
        x = fa[name].drop(
            columns=[c for c in fa[name].columns if "time_s" in c and c.startswith("stat_")]
        )
        y = fb[name].drop(
            columns=[c for c in fb[name].columns if "time_s" in c and c.startswith("stat_")]
        )
        try:
            pd.testing.assert_frame_equal(
                x.reset_index(drop=True), y.reset_index(drop=True), check_exact=True
            )
        except AssertionError:
            return False
    return True
