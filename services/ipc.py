"""How many bytes an Arrow IPC stream expands to, read before anything is decompressed.

An Arrow IPC record batch may carry LZ4- or ZSTD-compressed buffers, and pyarrow
decompresses them on read without any limit: 16 kB of ZSTD-compressed zeros decode into
500 MB (measured). A payload-size limit alone therefore does not bound a receiver's
memory. :func:`decoded_size` walks the stream's messages (pyarrow frames and verifies
them; bodies stay compressed), reads each batch's buffer table from its flatbuffer
header and, for a compressed body, the uncompressed length every buffer is prefixed
with, and returns the total — so the caller can refuse a stream before decoding it.

The flatbuffer layout read here is Arrow's ``Message.fbs`` / ``Schema.fbs`` (format
version 5): ``Message{version, header_type, header, bodyLength}``,
``RecordBatch{length, nodes, buffers, compression}``, ``DictionaryBatch{id, data}``.
"""

from __future__ import annotations

import struct

__all__ = ["decoded_size"]

_RECORD_BATCH = 3
_DICTIONARY_BATCH = 2
_BUFFER = struct.Struct("<qq")  # Buffer{offset: long, length: long}
_UNCOMPRESSED = -1  # a compressed body's buffer stored as is


class _Table:
    """One flatbuffer table: fields by index through its vtable."""

    def __init__(self, buf: bytes, pos: int) -> None:
        self.buf = buf
        self.pos = pos
        self.vtable = pos - struct.unpack_from("<i", buf, pos)[0]
        self.vlen = struct.unpack_from("<H", buf, self.vtable)[0]

    def _field(self, index: int) -> int | None:
        slot = 4 + 2 * index
        if slot + 2 > self.vlen:
            return None
        off = struct.unpack_from("<H", self.buf, self.vtable + slot)[0]
        return self.pos + off if off else None

    def scalar(self, index: int, fmt: str, default: int = 0) -> int:
        at = self._field(index)
        return default if at is None else int(struct.unpack_from(fmt, self.buf, at)[0])

    def _target(self, index: int) -> int | None:
        at = self._field(index)
        return None if at is None else at + struct.unpack_from("<I", self.buf, at)[0]

    def table(self, index: int) -> _Table | None:
        at = self._target(index)
        return None if at is None else _Table(self.buf, at)

    def structs(self, index: int, item: struct.Struct) -> list[tuple[int, ...]]:
        at = self._target(index)
        if at is None:
            return []
        (n,) = struct.unpack_from("<I", self.buf, at)
        return [item.unpack_from(self.buf, at + 4 + i * item.size) for i in range(n)]


def _batch_size(batch: _Table, body: memoryview) -> int:
    buffers = batch.structs(2, _BUFFER)
    compressed = batch.table(3) is not None
    total = 0
    for offset, length in buffers:
        if offset < 0 or length < 0 or offset + length > len(body):
            raise ValueError(f"buffer [{offset}, +{length}] outside a {len(body)}-byte body")
        if not compressed or length == 0:
            total += length
            continue
        if length < 8:
            raise ValueError(f"compressed buffer of {length} bytes has no length prefix")
        (raw,) = struct.unpack_from("<q", body, offset)
        if raw == _UNCOMPRESSED:
            raw = length - 8
        if raw < 0:
            raise ValueError(f"compressed buffer claims {raw} bytes")
        total += raw
    return total


def decoded_size(data: bytes | memoryview) -> int:
    """Bytes of buffers the record and dictionary batches of ``data`` decode into.

    Raises ``ValueError`` (or a pyarrow error) when the stream is malformed.
    """
    import pyarrow as pa

    reader = pa.ipc.MessageReader.open_stream(pa.py_buffer(data))
    total = 0
    while True:
        try:
            msg = reader.read_next_message()
        except StopIteration:
            return total
        meta = msg.metadata.to_pybytes()
        root = _Table(meta, struct.unpack_from("<I", meta, 0)[0])
        kind = root.scalar(1, "<B")
        header = root.table(2)
        if kind == _DICTIONARY_BATCH and header is not None:
            header = header.table(1)
        elif kind != _RECORD_BATCH:
            continue  # the schema: no body
        if header is None:
            raise ValueError("a batch message without its header")
        body = memoryview(msg.body) if msg.body is not None else memoryview(b"")
        total += _batch_size(header, body)
