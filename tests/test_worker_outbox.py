"""A worker's outbox (services/worker.py), without a session: what one result message
carries. A part from the pool goes as its servant encoded it; tables computed in the
process share a stream; and a backlog of large units (an aggregator that was away) is
cut into messages the aggregator accepts, not one message over its limit."""

from __future__ import annotations

import io
import threading

import pyarrow as pa

from bpicert.services import messages as m
from bpicert.services import worker as w
from bpicert.services.config import Settings
from bpicert.services.logs import Log

JOB = "outbox-01234567-abc123"


def _worker() -> w.Worker:
    options = w.WorkerOptions(send_delay=0.0)
    log = Log("worker", stream=io.StringIO())
    return w.Worker(Settings(), options, None, threading.Event(), log)  # type: ignore[arg-type]


def _grant(k: int) -> m.Grant:
    return m.Grant(lease_id=f"{k:016x}", job_id=JOB, unit_id=f"sim/c000/lfm/bpi/k{k:02d}")


def _table(start: int, rows: int) -> pa.Table:
    return pa.table({"sample": pa.array(range(start, start + rows), pa.int64())})


def _decode(payload: bytes, header: bytes) -> list[tuple[list[tuple[str, int]], pa.Table]]:
    """The message as the aggregator reads it: each part's units and table."""
    head = m.decode(header, m.ResultHeader, max_bytes=m.MAX_HEADER_BYTES)
    out, at = [], 0
    for part in head.parts:
        table = m.decode_table(payload[at : at + part.size])
        at += part.size
        out.append(([(u.unit_id, u.rows) for u in part.units], table))
    assert at == len(payload)
    return out


def test_a_pool_part_goes_as_it_came_and_tables_share_a_stream():
    worker = _worker()
    data = m.encode_table(_table(0, 5))  # two units of 2 and 3 rows, from a servant
    batch = [
        w._Result((_grant(0), _grant(1)), (2, 3), data=data),
        w._Result((_grant(2),), (4,), table=_table(5, 4)),
        w._Result((_grant(3),), (1,), table=_table(9, 1)),
    ]
    payload, header, sent = worker._encode(batch)
    assert sent == batch
    assert payload.startswith(data)  # not decoded, not re-encoded
    (units_a, table_a), (units_b, table_b) = _decode(payload, header)
    assert units_a == [(_grant(0).unit_id, 2), (_grant(1).unit_id, 3)]
    assert table_a.equals(_table(0, 5))
    assert units_b == [(_grant(2).unit_id, 4), (_grant(3).unit_id, 1)]
    assert table_b.equals(_table(5, 5))


def test_a_backlog_of_large_units_is_cut_below_the_aggregators_limit(monkeypatch):
    """Each message's Arrow bytes stay under SEND_BYTES (half the aggregator's limit);
    a unit is never split, and every unit goes exactly once, in order."""
    monkeypatch.setattr(w, "SEND_BYTES", 10_000)
    worker = _worker()
    results = [
        w._Result((_grant(k),), (1,), data=m.encode_table(_table(k, 400)))  # ~3.6 kB each
        for k in range(10)
    ]
    assert all(3_000 < r.size < 5_000 for r in results)
    worker.outbox.extend(results)
    batches = []
    while worker.outbox:
        batch = worker._take_batch()
        assert batch is not None
        batches.append(batch)
    assert [len(b) for b in batches] == [2, 2, 2, 2, 2]
    assert [r for b in batches for r in b] == results
    assert all(sum(r.size for r in b) <= 10_000 for b in batches)
