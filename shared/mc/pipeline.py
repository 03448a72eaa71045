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
from bpicert.shared.mc.merge import merge_units
from bpicert.shared.mc.spec import JobSpec, load_spec, parse_spec
from bpicert.shared.mc.work import Unit, compute_unit, plan_units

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
    spec: JobSpec, *, progress: Callable[[Unit, int, int], Any] | None = None
) -> Certificate:
    """Compute every unit in this process and merge; ``progress(unit, done, total)``
    is called after each unit."""
    units = plan_units(spec)
    results: dict[str, pa.Table] = {}
    for i, unit in enumerate(units, 1):
        results[unit.unit_id] = compute_unit(spec, unit.unit_id)
        if progress is not None:
            progress(unit, i, len(units))
    return merge_units(spec, results)


def _frames(cert: Certificate) -> dict[str, Any]:
    if cert.path is None:
        # in memory: through Parquet's type mapping, so that it compares with one read back
        import io

        import pyarrow.parquet as pq

        out = {}
        for name in ("samples", "regions", "lmi"):
            buf = io.BytesIO()
            pq.write_table(getattr(cert, name), buf)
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
