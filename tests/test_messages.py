"""Wire messages: round trips, strict field-by-field validation, size limits, Arrow IPC."""

from __future__ import annotations

import json

import pytest
from hypothesis import event, given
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


# ---------------------------------------------------------------------------------------------
# Fuzz: what decodes is what was encoded. The strategies below describe the messages of
# docs/service.md §3.2 in their own terms (ids composed the way the daemons make them,
# ranges from the schema table), not through the module's validators.

_HEX = "0123456789abcdef"
_hex = lambda n: st.text(_HEX, min_size=n, max_size=n)  # noqa: E731
_slug = st.from_regex(r"[a-z0-9][a-z0-9_-]{0,20}", fullmatch=True)
_job = st.builds(lambda s, a, b: f"{s}-{a}-{b}", _slug, _hex(8), _hex(6))
_lease = _hex(16)
_worker = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,20}", fullmatch=True).filter(
    lambda w: ".." not in w
)
_unit = st.one_of(
    st.builds(
        lambda c, f, ctrl, k: f"sim/c{c:03d}/{f}/{ctrl}/k{k:02d}",
        st.integers(0, 999),
        st.sampled_from(["lfm", "hfm"]),
        st.sampled_from(["bpi", "pi"]),
        st.integers(0, 99),
    ),
    st.builds(lambda b: f"lmi/b{b:03d}", st.integers(0, 999)),
    st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_:=+/-]{0,40}", fullmatch=True),
)
_state = st.sampled_from(["running", "merging", "done", "failed", "canceled"])
_count = st.integers(0, 2**53)
_text = lambda n: st.text(max_size=n)  # noqa: E731  any unicode, escapes included
_time = st.floats(0, 1e12)
_few = lambda s, n=3: st.lists(s, max_size=n).map(tuple)  # noqa: E731


def _msg(cls: type[m.Message], required: dict, optional: dict | None = None):
    """``cls`` built from the required fields and any subset of the defaulted ones."""
    return st.fixed_dictionaries(required, optional=optional or {}).map(lambda kw: cls(**kw))


_grant = _msg(
    m.Grant, {"lease_id": _lease, "job_id": _job, "unit_id": _unit}, {"n_samples": _count}
)
_range = _msg(
    m.UnitRange,
    {
        "kind": st.sampled_from(["sim", "lmi", "x-1_y"]),
        "id_prefix": _unit,
        "id_width": st.integers(1, 12),
    },
    {
        "first": st.integers(0, 1 << 40),
        "count": st.integers(1, 1 << 40),
        "samples": _count,
        "per_unit": _count,
    },
)
_counts = {
    f"units_{s}": _count for s in ("total", "queued", "leased", "done", "failed", "canceled")
} | {"units_skipped": _count, "samples_total": _count, "samples_done": _count}
_job_status = _msg(
    m.JobStatus,
    {"job_id": _job, "name": _text(30), "state": _state},
    {
        "reason": st.none() | _text(30),
        "created": _time,
        "finished": st.none() | _time,
        "certificate": st.none() | _text(30),
        **_counts,
    },
)
_result_part = _msg(
    m.ResultPart,
    {
        "job_id": _job,
        "size": st.integers(1, m.MAX_RESULT_BYTES),
        "units": _few(_msg(m.ResultUnit, {"unit_id": _unit, "lease_id": _lease, "rows": _count})),
    },
)
MESSAGES = st.one_of(
    _msg(m.Submit, {"spec": _text(200)}, {"source": _text(40)}),
    _msg(
        m.SubmitReply, {"job_id": _job, "name": _text(30), "n_units": _count, "n_samples": _count}
    ),
    _msg(m.StatusRequest, {}, {"job_id": st.none() | _job}),
    _msg(m.StatusReply, {}, {"jobs": _few(_job_status), "workers": _count}),
    _msg(m.Cancel, {"job_id": _job}),
    _msg(m.CancelReply, {"job_id": _job, "state": _state}, {"changed": st.booleans()}),
    _msg(m.Lease, {"worker_id": _worker}, {"max_units": st.integers(1, 1024), "have": _few(_job)}),
    _msg(
        m.LeaseReply,
        {},
        {
            "leases": _few(_grant),
            "specs": st.dictionaries(_job, _text(40), max_size=2),
            "lease_seconds": st.floats(0.01, 86400.0),
        },
    ),
    _msg(m.Renew, {"worker_id": _worker}, {"lease_ids": _few(_lease)}),
    _msg(m.RenewReply, {}, {"valid": _few(_lease), "revoked": _few(_lease)}),
    _msg(
        m.Release,
        {"worker_id": _worker, "lease_id": _lease, "job_id": _job, "unit_id": _unit},
        {"error": st.none() | _text(60)},
    ),
    _msg(
        m.UnitsDone,
        {"job_id": _job},
        {"units": _few(_unit), "add": _few(_range), "skip": _few(_unit)},
    ),
    _msg(m.JobDone, {"job_id": _job, "certificate": _text(60)}),
    _msg(m.JobFailed, {"job_id": _job, "error": _text(60)}),
    _msg(
        m.DoneReply,
        {"job_id": _job, "state": _state},
        {
            "ignored": _count,
            "unknown": _few(_unit),
            "complete": st.booleans(),
            "spec": st.none() | _text(60),
        },
    ),
    _msg(m.Ack, {}, {"duplicate": st.booleans()}),
    _msg(m.ErrorReply, {"error": _text(60)}),
    _msg(m.ResultHeader, {"worker_id": _worker, "parts": _few(_result_part)}),
    _msg(m.ResultAck, {}, {"persisted": _count, "duplicates": _count}),
    _msg(
        m.Progress,
        {"job_id": _job, "state": _state},
        {
            "name": _text(30),
            "reason": st.none() | _text(30),
            "workers": _count,
            "seq": _count,
            "ts": _time,
            **_counts,
        },
    ),
)
ALL_TYPES = tuple(
    c for c in vars(m).values() if isinstance(c, type) and issubclass(c, m.Message) and c.TYPE
)


def _says(msg: m.Message, obj: dict) -> None:
    """``msg`` holds exactly what the JSON object ``obj`` says (fields ``obj`` leaves out
    are the defaults, which :meth:`to_obj` writes out)."""
    got = msg.to_obj()
    assert set(obj) <= set(got), sorted(set(obj) - set(got))
    assert {k: got[k] for k in obj} == obj


@given(MESSAGES)
def test_generated_messages_decode_to_what_was_encoded(msg: m.Message) -> None:
    data = msg.to_bytes()
    back = m.decode(data, type(msg))
    assert back == msg and type(back) is type(msg)
    assert back.to_bytes() == data  # one spelling per message
    assert m.decode_any(data, ALL_TYPES) == msg  # chosen by its type, among all of them


def _mutate(data: st.DataObject, raw: bytes) -> bytes:
    """Replace, insert or delete up to four bytes, then maybe cut the tail."""
    b = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 4), label="edits")):
        op = data.draw(st.sampled_from(["replace", "insert", "delete"]))
        i = data.draw(st.integers(0, max(0, len(b) - 1)))
        # printable JSON punctuation and digits find the interesting neighbours of a
        # valid message far more often than uniform bytes
        byte = data.draw(st.sampled_from(b'{}[]",:0123456789.eE-+ ntfu\\') | st.integers(0, 255))
        if op == "replace" and b:
            b[i] = byte
        elif op == "insert":
            b.insert(i, byte)
        elif b:
            del b[i]
    return bytes(b[: data.draw(st.integers(0, len(b)))]) if data.draw(st.booleans()) else bytes(b)


@given(MESSAGES, st.data())
def test_mutated_messages_are_refused_or_say_what_their_bytes_say(
    msg: m.Message, data: st.DataObject
) -> None:
    bad = _mutate(data, msg.to_bytes())
    try:
        got = m.decode(bad, type(msg))
    except m.MessageError:
        event("refused")
        return
    event("accepted")
    # accepted: it holds what the bytes say, field for field, and re-encodes to a
    # message that decodes to itself. (Not necessarily to the same bytes: JSON spells
    # one value several ways — 1e2 and 100.0, "\u0061" and "a".)
    _says(got, json.loads(bad))
    assert m.decode(got.to_bytes(), type(msg)) == got


@given(st.binary(max_size=300))
def test_arbitrary_bytes_are_refused_or_say_what_they_say(data: bytes) -> None:
    for cls in (m.Lease, m.Submit, m.UnitsDone, m.ResultHeader):
        try:
            got = m.decode(data, cls)
        except m.MessageError:
            continue
        _says(got, json.loads(data))


@given(
    st.sampled_from(["worker_id", "max_units", "have"]),
    st.recursive(
        st.none()
        | st.booleans()
        | st.integers()
        | st.floats(allow_nan=False)
        | st.text(max_size=20),
        lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=10), c, max_size=4),
        max_leaves=20,
    ),
)
def test_arbitrary_json_fields_are_refused_or_kept(field: str, value: object) -> None:
    obj = {"v": m.VERSION, "type": "lease", "worker_id": "w", field: value}
    try:
        got = m.decode(json.dumps(obj).encode(), m.Lease)
    except m.MessageError:
        return
    _says(got, obj)
    # and what was accepted is what the schema allows (docs/service.md §3.2)
    assert isinstance(got.max_units, int) and not isinstance(got.max_units, bool)
    assert 1 <= got.max_units <= 1024
    assert all(isinstance(j, str) and len(j) <= 64 for j in got.have)


@given(st.data())
def test_corrupted_ipc_streams_are_refused_or_decode_to_valid_tables(data: st.DataObject) -> None:
    import pyarrow as pa

    table = pa.table({"x": [1.0, 2.0, 3.0], "s": ["a", "bb", None]})
    good = bytearray(_ipc(table, data.draw(st.sampled_from([None, "lz4", "zstd"])), chunk=2))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(good) - 1))
        good[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(good)))
    try:
        got = m.decode_table(bytes(good[:cut]))
    except m.MessageError:
        return
    # Arrow IPC has no checksum: a flipped value byte decodes to another value, which is
    # the merge's problem (it checks the columns it needs). What must not come through
    # is a table whose buffers contradict its lengths and offsets: reading it would
    # touch memory outside them.
    got.validate(full=True)
    assert m.decode_table(m.encode_table(got)).equals(got)


def test_ipc_stream_with_offsets_past_its_buffer_is_refused() -> None:
    """The corrupted-stream fuzz's rare find, pinned: a string column whose last offset
    points 1 GiB past a 2-byte values buffer. The framing is intact (Arrow's reader
    accepts it); only a full validation sees that reading row 1 would leave the buffer."""
    import struct

    import pyarrow as pa

    data = m.encode_table(pa.table({"s": ["a", "b"]}))
    offsets = struct.pack("<3i", 0, 1, 2)
    at = data.rfind(offsets)  # the column's offsets buffer (the schema has no such run)
    assert at > 0 and data.count(offsets) <= 2
    bad = data[: at + 8] + struct.pack("<i", 1 << 30) + data[at + 12 :]
    with pytest.raises(m.MessageError, match=r"^result: not an Arrow IPC stream \(.*offsets"):
        m.decode_table(bad)
