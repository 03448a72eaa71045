"""Arrow arrays built from their buffers, for the columns a simulation unit returns.

``pyarrow.array`` asks, on its first call in a process, whether pandas is installed — by
importing it (0.2-0.3 s of CPU, with pandas' own imports): every worker paid that before
its first result, for columns that are plain numpy arrays and strings. Building the
arrays from their buffers gives the same arrays (``tests/test_mc_arrow.py`` compares them
with ``pyarrow.array``'s) without that import; anything else still goes to
``pyarrow.array``. The way back is the same: ``to_numpy`` imports pandas too, so a
boolean column without nulls is read from its bitmap (:func:`bools`; the aggregator's
count of each result's failures).

>>> import numpy as np
>>> numeric(np.array([1.5, 2.0])).to_pylist(), strings(["a", None]).to_pylist()
([1.5, 2.0], ['a', None])
>>> bools(pa.chunked_array([numeric(np.array([True, False])), numeric(np.array([True]))]))
array([ True, False,  True])
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa

__all__ = ["bools", "numeric", "strings", "repeated"]

_TYPES = {
    np.dtype(np.float64): pa.float64(),
    np.dtype(np.float32): pa.float32(),
    np.dtype(np.int64): pa.int64(),
    np.dtype(np.int32): pa.int32(),
    np.dtype(np.int16): pa.int16(),
    np.dtype(np.int8): pa.int8(),
    np.dtype(np.uint8): pa.uint8(),
}


def _bits(mask: np.ndarray) -> pa.Buffer:
    return pa.py_buffer(np.packbits(mask, bitorder="little"))


def numeric(values: np.ndarray) -> pa.Array:
    """A 1-D numpy array of a fixed-width number type or bool, without nulls."""
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"a 1-D array is needed, not shape {a.shape}")
    if a.dtype == np.bool_:
        return pa.Array.from_buffers(pa.bool_(), len(a), [None, _bits(a)])
    if not a.dtype.isnative:
        a = a.astype(a.dtype.newbyteorder("="))
    typ = _TYPES.get(a.dtype)
    if typ is None:
        return pa.array(a)
    return pa.Array.from_buffers(typ, len(a), [None, pa.py_buffer(np.ascontiguousarray(a))])


def strings(values: Sequence[str | None]) -> pa.Array:
    """UTF-8 strings, ``None`` for null."""
    encoded = [b"" if v is None else v.encode() for v in values]
    lengths = np.fromiter(map(len, encoded), np.int64, len(encoded))
    offsets = np.zeros(len(encoded) + 1, np.int64)
    np.cumsum(lengths, out=offsets[1:])
    if offsets[-1] >= 2**31:
        return pa.array(list(values), pa.string())
    nulls = np.fromiter((v is None for v in values), np.bool_, len(encoded))
    validity = _bits(~nulls) if nulls.any() else None
    return pa.Array.from_buffers(
        pa.string(),
        len(encoded),
        [validity, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(b"".join(encoded))],
        null_count=int(nulls.sum()),
    )


def repeated(value: str, n: int) -> pa.Array:
    """``value`` ``n`` times."""
    data = value.encode()
    if len(data) * n >= 2**31:
        return pa.array([value] * n, pa.string())
    offsets = np.arange(n + 1, dtype=np.int32) * len(data)
    return pa.Array.from_buffers(
        pa.string(), n, [None, pa.py_buffer(offsets), pa.py_buffer(data * n)]
    )


def bools(column: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """A boolean column as a numpy array, read from its bitmaps when it has no nulls
    (anything else: ``to_numpy``)."""
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    if column.type != pa.bool_() or column.null_count:
        return column.to_numpy(zero_copy_only=False)
    out = np.empty(len(column), np.bool_)
    at = 0
    for chunk in chunks:
        n, offset = len(chunk), chunk.offset
        if n:
            bitmap = np.frombuffer(chunk.buffers()[1], np.uint8)
            bits = np.unpackbits(bitmap, count=offset + n, bitorder="little")
            out[at : at + n] = bits[offset:]
        at += n
    return out
