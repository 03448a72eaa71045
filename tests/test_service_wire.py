"""Wire safety over real Zenoh: malformed and oversized messages sent straight to the
daemons' key expressions get an error reply naming the problem, and the daemons keep
serving."""

from __future__ import annotations

import json
import os

import pyarrow as pa
import pytest

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

HUGE = 100 << 20  # 100 MiB


def _err(session, key: str, payload: bytes, attachment: bytes | None = None) -> str:
    import zenoh

    replies = list(
        session.get(
            key,
            payload=payload,
            attachment=attachment,
            timeout=30,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
    )
    assert len(replies) == 1, f"{key}: {len(replies)} replies"
    (reply,) = replies
    assert reply.ok is None and reply.err is not None, f"{key} accepted a bad message"
    body = json.loads(reply.err.payload.to_bytes())
    assert body["v"] == 2 and body["type"] == "error"
    return str(body["error"])


def _zstd_bomb(n_bytes: int) -> bytes:
    """A valid Arrow IPC stream: one ZSTD-compressed all-zero column of ``n_bytes``."""
    import numpy as np
    import pyarrow as pa

    table = pa.table({"x": np.zeros(n_bytes, np.int8)})
    sink = pa.BufferOutputStream()
    options = pa.ipc.IpcWriteOptions(compression="zstd")
    with pa.ipc.new_stream(sink, table.schema, options=options) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


def test_malformed_messages_are_rejected_and_daemons_keep_serving(cluster, procs):
    cluster.router()
    cluster.coordinator()
    cluster.aggregator()
    s, k = cluster.session, cluster.keys
    typed = {  # one message of the right kind per key, with a field of the wrong type
        k.submit: {"type": "submit", "spec": 42},
        k.status: {"type": "status", "job_id": ["x"]},
        k.cancel: {"type": "cancel", "job_id": 7},
        k.lease: {"type": "lease", "worker_id": "w-1", "max_units": "many"},
        k.renew: {"type": "renew", "worker_id": "w-1", "lease_ids": "abc"},
        k.release: {
            "type": "release",
            "worker_id": 5,
            "lease_id": "0" * 16,
            "job_id": "a-01234567-abcdef",
            "unit_id": "u",
        },
        k.done: {"type": "units-done", "job_id": "a-01234567-abcdef", "units": "u"},
    }
    bad_field = {
        k.submit: "spec",
        k.status: "job_id",
        k.cancel: "job_id",
        k.lease: "max_units",
        k.renew: "lease_ids",
        k.release: "worker_id",
        k.done: "units",
    }
    from bpicert.services import messages as m

    for key, msg in typed.items():
        wrong_version = json.dumps({**msg, "v": m.VERSION + 1}).encode()
        assert _err(s, key, wrong_version).startswith(f"v: unsupported version {m.VERSION + 1}")
        wrong_types = json.dumps({**msg, "v": m.VERSION}).encode()
        assert _err(s, key, wrong_types).startswith(bad_field[key] + ":")
        assert _err(s, key, os.urandom(512) + b"\xff").startswith("message: not JSON")
        assert _err(s, key, b'{"v": 2, "type": "nonsense"}').startswith("type:")
        assert _err(s, key, b"[1, 2, 3]").startswith("message: expected a JSON object")
    for key in (k.submit, k.lease):
        assert "exceeds the limit" in _err(s, key, b"{" + b" " * HUGE + b"}")

    # the aggregator's result key: header and table are both checked
    def header(size: int, rows: int = 1) -> bytes:
        return m.ResultHeader(
            worker_id="w-1",
            parts=(
                m.ResultPart(
                    job_id="a-01234567-abcdef",
                    size=size,
                    units=(
                        m.ResultUnit(unit_id="sim/c000/lfm/bpi/k00", lease_id="0" * 16, rows=rows),
                    ),
                ),
            ),
        ).to_bytes()

    assert _err(s, k.result, b"\x00" * 64, None).startswith("header.message: not JSON")
    assert _err(s, k.result, b"\x00" * 64, b"garbage").startswith("header.message: not JSON")
    assert _err(s, k.result, b"not arrow", header(9)).startswith("parts[0].result: not an Arrow")
    assert _err(s, k.result, b"not arrow", header(8)).startswith("header.parts: sizes do not")
    one_row = m.encode_table(pa.table({"x": [1.0]}))
    assert _err(s, k.result, one_row, header(len(one_row), rows=2)).startswith(
        "parts[0].units: 2 rows listed, the table has 1"
    )
    assert "exceeds the limit" in _err(s, k.result, b"\x00" * HUGE, header(8))
    # a few kB that decompress into 100 MiB: refused before anything is decompressed
    bomb = _zstd_bomb(HUGE)
    assert len(bomb) < 64 << 10
    assert "decodes into" in _err(s, k.result, bomb, header(len(bomb)))

    # still serving: a real status query works and nobody crashed
    from bpicert.services import client

    assert client.status(s, k) == ()
    for name in ("router", "coordinator", "aggregator"):
        assert procs.procs[name].poll() is None, procs.tail(name)
    rejected = [e for e in procs.events("coordinator") if e["event"] == "rejected"]
    assert len(rejected) >= 5 * len(typed)
    assert all("error" in e and "kind" in e for e in rejected)
    assert not any(e["event"] == "handler-crash" for e in procs.events("coordinator"))


def test_spec_rejected_by_coordinator_with_field_errors(cluster, procs, tmp_path):
    """A bad spec sent past the client-side check is rejected with the same errors."""
    from bpicert.services import client
    from bpicert.shared.errors import SpecErrors
    from bpicert.shared.mc.pipeline import parse_spec

    cluster.router()
    cluster.coordinator()
    bad = 'name = "x"\nseed = -1\nfidelity = ["lfm", "cfd"]\nbogus = 1\n'
    with pytest.raises(SpecErrors) as local:
        parse_spec(bad, source="bad.toml")
    with pytest.raises(SpecErrors) as remote:
        client.submit(cluster.session, cluster.keys, bad, source="bad.toml")
    assert [str(e) for e in remote.value.errors] == [str(e) for e in local.value.errors]
    assert [e.field for e in remote.value.errors] == [e.field for e in local.value.errors]
    # and the CLI rejects it client-side in one line per error, exit 2, no traceback
    p = tmp_path / "bad.toml"
    p.write_text(bad)
    res = procs.run("submit", str(p), "--connect", cluster.endpoint)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert res.stderr.splitlines() == [f"error: {e}" for e in local.value.errors]
