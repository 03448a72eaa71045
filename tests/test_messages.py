"""Wire messages: round trips, strict field-by-field validation, size limits, Arrow IPC."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bpicert.services import messages as m

JOB = "smoke-0123abcd-00ff00"
LEASE = "0123456789abcdef"


def _obj(**kw: object) -> bytes:
    return json.dumps({"v": m.VERSION, **kw}).encode()


@pytest.mark.parametrize(
    "msg",
    [
        m.Submit(spec='name = "x"\n', source="a.toml"),
        m.SubmitReply(job_id=JOB, name="smoke", n_units=3, n_samples=90),
        m.StatusRequest(),
        m.StatusRequest(job_id=JOB),
        m.StatusReply(
            jobs=(m.JobStatus(job_id=JOB, name="s", state="done", certificate="/c"),), workers=2
        ),
        m.Cancel(job_id=JOB),
        m.CancelReply(job_id=JOB, state="done", changed=False),
        m.Lease(worker_id="host-1-ab12", max_units=4, have=(JOB,)),
        m.LeaseReply(
            leases=(
                m.Grant(lease_id=LEASE, job_id=JOB, unit_id="sim/c000/lfm/bpi/k00", n_samples=8),
            ),
            specs={JOB: "spec"},
            lease_seconds=2.5,
        ),
        m.Renew(worker_id="w", lease_ids=(LEASE,)),
        m.RenewReply(valid=(LEASE,), revoked=()),
        m.Release(
            worker_id="w", lease_id=LEASE, job_id=JOB, unit_id="lmi/b000", error="ValueError: x"
        ),
        m.UnitsDone(
            job_id=JOB,
            units=("lmi/b000", "sim/c000/lfm/bpi/k00"),
            add=(
                m.UnitRange(
                    kind="sim",
                    id_prefix="sim/c000/lfm/bpi/k",
                    id_width=2,
                    first=2,
                    count=3,
                    samples=25,
                    per_unit=10,
                ),
            ),
            skip=("sim/c000/lfm/bpi/k01",),
        ),  # fmt: skip
        m.JobDone(job_id=JOB, certificate="/out/x"),
        m.DoneReply(job_id=JOB, state="merging", complete=True, spec="s", unknown=("u",)),
        m.Ack(duplicate=True),
        m.ResultHeader(
            worker_id="w",
            parts=(
                m.ResultPart(
                    job_id=JOB,
                    size=100,
                    units=(m.ResultUnit(unit_id="u", lease_id=LEASE, rows=3),),
                ),
            ),
        ),
        m.ResultAck(persisted=3, duplicates=1),
        m.Progress(
            job_id=JOB, state="running", units_done=1, units_total=2, workers=2, seq=7, ts=1.5
        ),
    ],
)
def test_round_trip(msg: m.Message) -> None:
    data = msg.to_bytes()
    assert json.loads(data)["v"] == m.VERSION and json.loads(data)["type"] == msg.TYPE
    assert m.decode(data, type(msg)) == msg


@pytest.mark.parametrize(
    ("data", "error"),
    [
        (b'{"v": 1, "type": "lease", "worker_id": "w"}', "v: unsupported version 1"),
        (b'{"type": "lease", "worker_id": "w"}', "v: missing"),
        (b'{"v": true, "type": "lease", "worker_id": "w"}', "v: missing or not an integer"),
        (b'{"v": 2, "worker_id": "w"}', "type: missing"),
        (b'{"v": 2, "type": "renew", "worker_id": "w"}', "type: 'renew' not accepted"),
        (_obj(type="lease"), "worker_id: missing"),
        (_obj(type="lease", worker_id=3), "worker_id: expected a string"),
        (_obj(type="lease", worker_id="w/../x"), "worker_id: 'w/../x' is not a worker id"),
        (_obj(type="lease", worker_id="w", max_units=0), "max_units: 0 outside [1, 1024]"),
        (_obj(type="lease", worker_id="w", max_units=True), "max_units: expected an integer"),
        (_obj(type="lease", worker_id="w", max_units=2.0), "max_units: expected an integer"),
        (_obj(type="lease", worker_id="w", extra=1), "extra: unknown field"),
        (_obj(type="lease", worker_id="w", have="x"), "have: expected a list"),
        (_obj(type="lease", worker_id="w", have=["nope"]), "have[0]: 'nope' is not a job id"),
        (b'{"v": 2, "type": "lease", "worker_id": "w", "max_units": NaN}', "message: not JSON"),
        (b"\xff\xfe\x00", "message: not JSON"),
        (b"[]", "message: expected a JSON object"),
        (b"1" * (m.MAX_CONTROL_BYTES + 1), "message: 1048577 bytes exceeds the limit"),
    ],
)
def test_rejections_name_the_field(data: bytes, error: str) -> None:
    with pytest.raises(m.MessageError) as exc:
        m.decode(data, m.Lease)
    assert str(exc.value).startswith(error), str(exc.value)
    reply = json.loads(m.error_bytes(exc.value))
    assert reply == {"v": m.VERSION, "type": "error", "error": str(exc.value)}


def test_nested_records_are_validated() -> None:
    data = _obj(
        type="leased", leases=[{"lease_id": "xyz", "job_id": JOB, "unit_id": "u"}], specs={}
    )
    with pytest.raises(m.MessageError, match=r"^leases\[0\]\.lease_id: 'xyz' is not a lease id"):
        m.decode(data, m.LeaseReply)
    with pytest.raises(m.MessageError, match=r"^specs key: "):
        m.decode(_obj(type="leased", specs={"bad": "x"}), m.LeaseReply)


def test_spec_size_limit() -> None:
    with pytest.raises(m.MessageError, match="^spec: longer than"):
        m.decode(
            _obj(type="submit", spec="x" * (m.MAX_SPEC_BYTES + 1)),
            m.Submit,
            max_bytes=2 * m.MAX_SPEC_BYTES,
        )


def test_decode_any_picks_by_type() -> None:
    got = m.decode_any(m.JobDone(job_id=JOB, certificate="/c").to_bytes(), (m.UnitsDone, m.JobDone))
    assert isinstance(got, m.JobDone)


def test_job_id_format() -> None:
    sha = "89abcdef" + "0" * 56
    jid = m.make_job_id("Paper.Table-2", sha, "a1b2c3")
    assert jid == "paper-table-2-89abcdef-a1b2c3"
    assert m.JOB_ID_RE.match(jid)
    assert m.JOB_ID_RE.match(m.make_job_id("x" * 64, sha, "000000"))


def test_arrow_ipc_round_trip_and_garbage() -> None:
    import numpy as np
    import pyarrow as pa

    table = pa.table({"cell": pa.array([0, 1], pa.int32()), "x": [0.5, float("nan")]})
    back = m.decode_table(m.encode_table(table))
    assert back.schema == table.schema
    assert back.column("cell").to_pylist() == [0, 1]
    np.testing.assert_array_equal(back.column("x").to_numpy(), [0.5, np.nan])  # NaN kept
    with pytest.raises(m.MessageError, match="^result: not an Arrow IPC stream"):
        m.decode_table(b"PAR1 not arrow")
    with pytest.raises(m.MessageError, match="exceeds the limit"):
        m.decode_table(b"\0" * 100, max_bytes=10)


def test_decoded_size_is_what_the_stream_expands_to() -> None:
    import numpy as np
    import pyarrow as pa

    from bpicert.services.ipc import decoded_size

    n = 5000
    table = pa.table(
        {
            "x": np.linspace(0, 1, n),
            "i": pa.array(np.arange(n, dtype=np.int32)),
            "s": pa.array([f"row-{i}" * (i % 7) for i in range(n)]),
            "ok": pa.array([i % 3 == 0 for i in range(n)]),
            "maybe": pa.array([None if i % 5 else float(i) for i in range(n)]),
            "d": pa.array(["lfm", "hfm"] * (n // 2)).dictionary_encode(),
        }
    )
    plain = _ipc(table, None, chunk=1234)
    size = decoded_size(plain)
    # the buffers of 5 batches, each padded to 8 bytes, plus one dictionary batch
    padding = 5 * 12 * 8
    assert table.nbytes <= size <= table.nbytes + padding
    for compression in ("lz4", "zstd"):
        packed = _ipc(table, compression, chunk=1234)
        assert len(packed) < len(plain)
        # read from the compressed buffers' length prefixes, not from the metadata
        assert decoded_size(packed) == size
        assert m.decode_table(packed).equals(table)


def _ipc(table, compression: str | None, chunk: int) -> bytes:
    import pyarrow as pa

    sink = pa.BufferOutputStream()
    options = pa.ipc.IpcWriteOptions(compression=compression)
    with pa.ipc.new_stream(sink, table.schema, options=options) as writer:
        for batch in table.to_batches(max_chunksize=chunk):
            writer.write_batch(batch)
    return sink.getvalue().to_pybytes()


def test_compression_bomb_is_refused_before_decompressing() -> None:
    import numpy as np
    import pyarrow as pa

    bomb = _ipc(pa.table({"x": np.zeros(80 << 20, np.int8)}), "zstd", chunk=80 << 20)
    assert len(bomb) < 16 << 10  # 80 MiB in a few kB
    with pytest.raises(m.MessageError, match=r"^result: decodes into \d+ bytes, over the limit"):
        m.decode_table(bomb)  # default limit 64 MiB
    assert m.decode_table(bomb, max_bytes=100 << 20).num_rows == 80 << 20


@given(st.data())
def test_corrupted_ipc_streams_fail_as_message_errors(data: st.DataObject) -> None:
    import pyarrow as pa

    table = pa.table({"x": [1.0, 2.0, 3.0], "s": ["a", "bb", None]})
    good = bytearray(_ipc(table, data.draw(st.sampled_from([None, "lz4", "zstd"])), chunk=2))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(good) - 1))
        good[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(good)))
    try:
        m.decode_table(bytes(good[:cut]))
    except m.MessageError:
        pass


@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_escape_as_other_errors(data: bytes) -> None:
    for cls in (m.Lease, m.Submit, m.UnitsDone, m.ResultHeader):
        try:
            m.decode(data, cls)
        except m.MessageError:
            pass


@given(
    st.recursive(
        st.none()
        | st.booleans()
        | st.integers()
        | st.floats(allow_nan=False)
        | st.text(max_size=20),
        lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=10), c, max_size=4),
        max_leaves=20,
    )
)
def test_arbitrary_json_fields_never_escape(value: object) -> None:
    for field in ("worker_id", "max_units", "have"):
        data = json.dumps(
            {"v": m.VERSION, "type": "lease", "worker_id": "w", field: value}
        ).encode()
        try:
            m.decode(data, m.Lease)
        except m.MessageError:
            pass
