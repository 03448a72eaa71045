"""The merge is linear in the job and bounded in memory: it reads each unit's table a
fixed number of times, holds at most one grid cell × map of them at once, and streams the
samples into Parquet row groups (never one whole-job table).

Counted, not timed: a results mapping that reads Arrow IPC files on demand (as the
aggregator's files are) records every read and how many of its tables are alive.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import bpicert.shared.mc.work as work
from bpicert.shared.mc.pipeline import (
    compute_unit,
    merge_units,
    parse_spec,
    plan_units,
    read_certificate,
    run_local,
    tables_equal,
    write_certificate,
)

SPEC = """
name = "big"
seed = 11
fidelity = "lfm"
controller = ["bpi", "pi"]

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}

[regions]
delay = {cells}

[certify]
epsilon = 0.1
delta = 0.05
samples_per_cell = {n}
chunk = {chunk}

[refine]
levels = {levels}
"""


def _fast(spec, fidelity, controller, params):
    d = params["delay"]
    status = (d > (5.0 if controller == "bpi" else 4.0)).astype(np.int8)
    n = d.shape[0]
    return {
        "status": status,
        "max_abs_err_rad": 0.01 + 0.1 * status,
        "settle_min": np.full(n, 20.0),
        "overshoot": np.zeros(n),
        "saturated_min": np.zeros(n),
    }


@pytest.fixture(autouse=True)
def fast_simulator(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setattr(work, "simulate_metrics", _fast)
    yield


class OnDisk(Mapping):
    """Unit results as IPC files, read on every access; counts reads and live tables."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.ids: list[str] = []
        self.reads: dict[str, int] = {}
        self.alive = 0
        self.peak = 0

    def put(self, uid: str, table: pa.Table) -> None:
        with pa.OSFile(str(self._path(uid)), "wb") as f, pa.ipc.new_file(f, table.schema) as w:
            w.write_table(table)
        self.ids.append(uid)

    def _path(self, uid: str) -> Path:
        return self.root / (uid.replace("/", "~") + ".arrow")

    def _gone(self) -> None:
        self.alive -= 1

    def __getitem__(self, uid: str) -> pa.Table:
        if uid not in self.ids:
            raise KeyError(uid)
        self.reads[uid] = self.reads.get(uid, 0) + 1
        with pa.memory_map(str(self._path(uid))) as src:
            table = pa.ipc.open_file(src).read_all()
        self.alive += 1
        self.peak = max(self.peak, self.alive)
        weakref.finalize(table, self._gone)
        return table

    def __iter__(self):
        return iter(self.ids)

    def __len__(self) -> int:
        return len(self.ids)


def _job(tmp: Path, cells: int, n: int, chunk: int, levels: int = 0):
    """The spec, its unit results on disk, and (refined) the in-process certificate."""
    spec = parse_spec(SPEC.format(cells=cells, n=n, chunk=chunk, levels=levels))
    store = OnDisk(tmp)
    cert = None
    if levels:  # the units the refinement asked for, as run_local ran them
        ids: list[str] = []
        cert = run_local(spec, progress=lambda u, done, total: ids.append(u.unit_id))
        for uid in ids:
            store.put(uid, compute_unit(spec, uid))
        return spec, store, cert
    # one-sample units: each cell × map computed once as one unit of a chunk = n job and
    # sliced (a unit's table is the same whatever the chunking, test_mc_pipeline.py)
    whole = parse_spec(SPEC.format(cells=cells, n=n, chunk=n, levels=0))
    tables = {
        (u.cell, u.fidelity, u.controller): compute_unit(whole, u.unit_id)
        for u in plan_units(whole)
    }
    for u in plan_units(spec):
        store.put(u.unit_id, tables[u.cell, u.fidelity, u.controller].slice(u.start, 1))
    return spec, store, cert


@pytest.mark.parametrize("scale", [1, 10])
def test_merge_reads_each_unit_a_fixed_number_of_times_and_holds_few(
    tmp_path, scale, monkeypatch
) -> None:
    """100 and 1,000 one-sample units: the same reads per unit and the same peak."""
    import bpicert.shared.mc.merge as merge

    monkeypatch.setattr(merge, "SAMPLE_ROW_GROUP", 40)  # several row groups even here
    spec, store, _ = _job(tmp_path, cells=2, n=25 * scale, chunk=1)
    assert len(store) == 2 * 2 * 25 * scale
    cert = merge_units(spec, store, stream=True)
    # the aggregates: one pass, plus one read per violated cell for its worst sample
    violated = int((cert.regions.column("verdict").to_numpy(zero_copy_only=False)
                    == "violated").sum())  # fmt: skip
    assert violated and sum(store.reads.values()) == len(store) + violated
    before = dict(store.reads)
    out = write_certificate(cert, tmp_path / "cert", job_id="j")
    assert all(store.reads[u] - before.get(u, 0) == 1 for u in store.ids)  # the samples
    assert store.peak <= 3 + 40, store.peak  # a row group's units, never the job's
    back = read_certificate(out)
    assert back.n_samples == len(store) and back.regions_df.n.sum() == len(store)
    # row groups of about SAMPLE_ROW_GROUP rows: not one block, not one per unit
    groups = pq.ParquetFile(out / "samples.parquet").metadata.num_row_groups
    assert groups == -(-len(store) // 40)
    # the streamed certificate is the in-memory one
    assert tables_equal(back, merge_units(spec, {u: store[u] for u in store.ids}))


def test_refined_merge_holds_one_tree_at_a_time(tmp_path) -> None:
    spec, store, cert = _job(tmp_path, cells=4, n=40, chunk=4, levels=2)
    streamed = merge_units(spec, store, stream=True)
    rows = streamed.regions.num_rows
    assert sum(store.reads.values()) <= len(store) + rows
    out = write_certificate(streamed, tmp_path / "cert", job_id="j")
    assert sum(store.reads.values()) <= 2 * len(store) + rows
    per_tree = max(
        sum(1 for u in store.ids if u.startswith(f"sim/c{i:03d}") and f"/{c}/" in u)
        for i in range(4)
        for c in ("bpi", "pi")
    )
    assert store.peak <= per_tree + 2, (store.peak, per_tree)
    assert tables_equal(read_certificate(out), cert)
