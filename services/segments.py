"""The aggregator's durable log of one job's results: append-only segment files.

A result message may carry hundreds of one-sample units; one file per unit (a rename
and two fsyncs each) would cost more than computing them, and a million files in a
directory more still. So each job has a directory of segments
``seg-000001.log``, ``seg-000002.log`` … of records appended in arrival order::

    b"BPR1" | header length (u32) | payload length (u64) | CRC-32 of both (u32)
    | header: JSON {"units": [[unit_id, rows], ...]} | payload: one Arrow IPC stream

(little-endian). The payload's table holds the listed units' rows in order. The
aggregator appends every record of a batch of messages, fsyncs the segment once and
only then acknowledges them, so an acknowledged result is on disk. A crash can leave a
torn record only at the end of the last segment, never acknowledged: :meth:`SegmentLog.
open` cuts it off. A unit may appear in more than one record (a retry after a lost
acknowledgement); readers keep the first.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["SegmentLog", "Record"]

_MAGIC = b"BPR1"
_HEAD = struct.Struct("<4sIQI")
#: a new segment once the current one is this big (the merge reads a segment at a time)
SEGMENT_BYTES = 256 << 20

Record = tuple[list[tuple[str, int]], memoryview]


class SegmentLog:
    """The segments of one job directory; appends go to the last one."""

    def __init__(self, job_dir: Path) -> None:
        self.dir = job_dir
        self._fh: Any = None
        self._size = 0
        self._seq = 0
        self._new_file = False
        self._dirty = False

    def _segments(self) -> list[Path]:
        return sorted(self.dir.glob("seg-*.log"))

    def open(self) -> list[list[tuple[str, int]]]:
        """Check the existing segments, cut a torn tail off the last one, and return the
        unit lists of every intact record (in order)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        headers: list[list[tuple[str, int]]] = []
        segments = self._segments()
        for i, path in enumerate(segments):
            good = 0
            data = _mapped(path)
            for end, units, _ in _scan(data, with_payload=False):
                headers.append(units)
                good = end
            size = len(data)
            del data
            if good < size:
                if i != len(segments) - 1:
                    raise OSError(f"{path}: damaged record at byte {good} (not the tail)")
                with open(path, "r+b") as fh:  # a torn, never acknowledged append
                    fh.truncate(good)
                    os.fsync(fh.fileno())
        if segments:
            self._seq = int(segments[-1].stem.split("-")[1])
            self._size = segments[-1].stat().st_size
        return headers

    def append(self, units: list[tuple[str, int]], payload: bytes | memoryview) -> int:
        """Append one record (buffered: durable after :meth:`sync`); returns its size."""
        if self._fh is None or self._size >= SEGMENT_BYTES:
            self._roll()
        header = json.dumps({"units": units}, separators=(",", ":")).encode()
        crc = zlib.crc32(payload, zlib.crc32(header))
        head = _HEAD.pack(_MAGIC, len(header), len(payload), crc)
        self._fh.write(head)
        self._fh.write(header)
        self._fh.write(payload)
        n = len(head) + len(header) + len(payload)
        self._size += n
        self._dirty = True
        return n

    def _roll(self) -> None:
        if self._fh is not None:
            self.sync()
            self._fh.close()
        if self._size >= SEGMENT_BYTES or self._seq == 0:
            self._seq += 1
            self._size = 0
            self._new_file = True
        self.dir.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.dir / f"seg-{self._seq:06d}.log", "ab")

    def sync(self) -> None:
        """Make every append so far durable (one fsync; the directory's on a new file)."""
        if self._fh is None or not self._dirty:
            return
        self._fh.flush()
        os.fsync(self._fh.fileno())
        if self._new_file:
            fsync_path(self.dir)
            self._new_file = False
        self._dirty = False

    def close(self) -> None:
        if self._fh is not None:
            self.sync()
            self._fh.close()
            self._fh = None

    def records(self) -> Iterator[Record]:
        """Every record, in order: (units with their row counts, payload)."""
        if self._fh is not None:
            self._fh.flush()
        for path in self._segments():
            for _, units, payload in _scan(_mapped(path), with_payload=True):
                yield units, payload  # a view of the mapped file: no copy in memory


def fsync_path(path: Path) -> None:
    """fsync a directory (so a file created in it is durable). Here rather than imported
    from the certificate code, which would pull the numerical stack into the
    aggregator's start-up."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _mapped(path: Path) -> memoryview:
    """The file, mapped read-only (an empty file as an empty view). The map lives as long
    as views of it do."""
    import mmap

    with open(path, "rb") as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            return memoryview(b"")
        return memoryview(mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ))


def _scan(
    data: memoryview, *, with_payload: bool
) -> Iterator[tuple[int, list[tuple[str, int]], Any]]:
    """Intact records of one segment: (end offset, units, payload); stops at the first
    record that is short, has a bad magic or checksum, or a header that is not JSON."""
    view = data
    at = 0
    while at + _HEAD.size <= len(data):
        magic, hlen, plen, crc = _HEAD.unpack_from(data, at)
        start = at + _HEAD.size
        end = start + hlen + plen
        if magic != _MAGIC or end > len(data):
            return
        header, payload = view[start : start + hlen], view[start + hlen : end]
        if zlib.crc32(payload, zlib.crc32(header)) != crc:
            return
        try:
            units = [(str(u), int(n)) for u, n in json.loads(bytes(header))["units"]]
        except (ValueError, KeyError, TypeError):
            return
        yield end, units, payload if with_payload else None
        at = end
