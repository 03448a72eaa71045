"""The aggregator's durable side without a network: the segment log keeps every record
it acknowledged, cuts a torn tail, refuses damage it cannot explain; and the merge from
batched records — any split, any order, units twice — is the pipeline's certificate."""

from __future__ import annotations

import random
from pathlib import Path

import pyarrow as pa
import pytest

import bpicert.services.segments as seg
from bpicert.services import messages as m
from bpicert.services.segments import SegmentLog

REPO = Path(__file__).resolve().parent.parent


def _record(i: int, n: int = 3) -> tuple[list[tuple[str, int]], bytes]:
    table = pa.table({"unit": [i] * n, "x": [float(i + j) for j in range(n)]})
    return [(f"u{i}", n)], m.encode_table(table)


def _read(log_dir: Path) -> list[tuple[list[tuple[str, int]], list[float]]]:
    out = []
    for units, payload in SegmentLog(log_dir).records():
        out.append((units, m.decode_table(payload).column("x").to_pylist()))
    return out


def test_records_survive_a_reopen_in_order_across_segments(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(seg, "SEGMENT_BYTES", 1000)  # a new segment every 3 records
    log = SegmentLog(tmp_path / "job")
    for i in range(10):
        log.append(*_record(i))
        if i % 3 == 2:
            log.sync()
    log.close()
    assert len(list((tmp_path / "job").glob("seg-*.log"))) > 2
    again = SegmentLog(tmp_path / "job")
    assert again.open() == [[(f"u{i}", 3)] for i in range(10)]
    again.append(*_record(10))  # appends continue after a restart
    again.close()
    got = _read(tmp_path / "job")
    assert [u for u, _ in got] == [[(f"u{i}", 3)] for i in range(11)]
    assert got[4][1] == [4.0, 5.0, 6.0]


def test_a_torn_tail_is_cut_and_later_appends_are_readable(tmp_path: Path) -> None:
    log = SegmentLog(tmp_path / "job")
    for i in range(3):
        log.append(*_record(i))
    log.close()
    (path,) = (tmp_path / "job").glob("seg-*.log")
    whole = path.stat().st_size
    units, payload = _record(3)
    log = SegmentLog(tmp_path / "job")
    log.open()
    log.append(units, payload)
    log.close()
    with open(path, "r+b") as fh:  # the crash: the last append only half written
        fh.truncate(path.stat().st_size - len(payload) // 2)
    reopened = SegmentLog(tmp_path / "job")
    assert reopened.open() == [[("u0", 3)], [("u1", 3)], [("u2", 3)]]
    assert path.stat().st_size == whole
    reopened.append(*_record(4))
    reopened.close()
    assert [u for u, _ in _read(tmp_path / "job")][-1] == [("u4", 3)]


def test_damage_before_the_last_segment_is_refused(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(seg, "SEGMENT_BYTES", 1500)
    log = SegmentLog(tmp_path / "job")
    for i in range(6):
        log.append(*_record(i))
    log.close()
    first = sorted((tmp_path / "job").glob("seg-*.log"))[0]
    data = bytearray(first.read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte inside an acknowledged record
    first.write_bytes(bytes(data))
    with pytest.raises(OSError, match="damaged record"):
        SegmentLog(tmp_path / "job").open()


def test_merging_batched_records_gives_the_pipelines_certificate() -> None:
    """Results as the aggregator holds them (records of several units in arrival order,
    one unit twice) merged equal merge_units of one table per unit; a unit missing is
    named."""
    from bpicert.services.aggregator import _UnitTables
    from bpicert.shared.mc.pipeline import (
        compute_unit,
        load_spec,
        merge_units,
        plan_units,
        tables_equal,
    )

    spec = load_spec(REPO / "jobs" / "smoke.toml")
    results = {u.unit_id: compute_unit(spec, u.unit_id) for u in plan_units(spec)}
    ids = list(results)
    rng = random.Random(3)
    rng.shuffle(ids)
    ids.append(ids[0])  # a retry: the same unit's rows again

    def record(chunk):
        return [(u, results[u].num_rows) for u in chunk], pa.concat_tables(
            [results[u] for u in chunk]
        )

    by_kind = {k: [u for u in ids if u.startswith(k)] for k in ("sim/", "lmi/")}
    records = [record(c[i : i + 3]) for c in by_kind.values() for i in range(0, len(c), 3)]
    merged = merge_units(spec, _UnitTables(records), stream=True)
    assert tables_equal(merged, merge_units(spec, results))
    with pytest.raises(Exception, match="missing 1: " + by_kind["sim/"][0]):
        merge_units(spec, _UnitTables([record(by_kind["sim/"][1:-1])] + records[-1:]))
