"""Arrays built from their buffers equal pyarrow.array's, and a unit's computation (what a
worker does before its first result) no longer imports pandas or scipy.stats."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from bpicert.shared.mc import arrow

DTYPES = [np.float64, np.float32, np.int64, np.int32, np.int16, np.int8, np.uint8, np.bool_]


@pytest.mark.parametrize("dtype", DTYPES)
@given(data=st.data())
@settings(deadline=None)  # the first example's to_numpy imports pandas (0.2-0.3 s)
def test_numeric_equals_pyarrow_array(dtype: type, data: st.DataObject) -> None:
    values = data.draw(hnp.arrays(dtype, st.integers(0, 70)))
    got, want = arrow.numeric(values), pa.array(values)
    got.validate(full=True)
    assert got.type == want.type
    assert got.null_count == want.null_count == 0
    # bit for bit (NaN is not equal to itself for Array.equals)
    assert got.to_numpy(zero_copy_only=False).tobytes() == values.tobytes()
    assert want.to_numpy(zero_copy_only=False).tobytes() == values.tobytes()


def test_numeric_of_a_strided_or_foreign_array() -> None:
    a = np.arange(20.0)[::3]  # not contiguous
    assert arrow.numeric(a).equals(pa.array(a))
    b = np.arange(5, dtype=">i4")  # not native byte order: left to pyarrow.array
    assert arrow.numeric(b).to_pylist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="1-D"):
        arrow.numeric(np.zeros((2, 2)))


@given(st.lists(st.one_of(st.none(), st.text(max_size=12)), max_size=60))
def test_strings_equal_pyarrow_array(values: list[str | None]) -> None:
    got, want = arrow.strings(values), pa.array(values, pa.string())
    got.validate(full=True)
    assert got.equals(want)
    assert got.null_count == want.null_count


@given(st.text(max_size=20), st.integers(0, 50))
def test_repeated_equals_pyarrow_array(value: str, n: int) -> None:
    got = arrow.repeated(value, n)
    got.validate(full=True)
    assert got.equals(pa.array([value] * n, pa.string()))


@given(st.lists(st.lists(st.booleans(), max_size=30), max_size=4), st.integers(0, 9))
def test_bools_equal_to_numpy(chunks: list[list[bool]], cut: int) -> None:
    column = pa.chunked_array([arrow.numeric(np.array(c, np.bool_)) for c in chunks], pa.bool_())
    sliced = column.slice(min(cut, len(column)))  # chunks that start inside a byte
    for col in (column, sliced, column.combine_chunks()):
        got = arrow.bools(col)
        assert got.dtype == np.bool_
        assert got.tolist() == col.to_pylist()


def test_bools_leaves_nulls_and_other_types_to_pyarrow() -> None:
    with_null = pa.array([True, None, False])
    assert arrow.bools(with_null).tolist() == with_null.to_numpy(zero_copy_only=False).tolist()
    assert arrow.bools(pa.array([1, 0], pa.int8())).tolist() == [1, 0]


def test_counting_a_results_failures_does_not_import_pandas() -> None:
    # the aggregator counts each result's failures as it arrives (services/aggregator.py)
    code = (
        "import sys, numpy as np, pyarrow as pa\n"
        "from bpicert.shared.mc import arrow\n"
        "t = pa.table({'passed': arrow.numeric(np.array([True, False, True]))})\n"
        "assert arrow.bools(t.column('passed').slice(1)).tolist() == [False, True]\n"
        "print('pandas' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_computing_a_unit_imports_neither_pandas_nor_scipy_stats() -> None:
    # pyarrow.array imports pandas on first use; scipy.stats takes a second to import:
    # a fresh worker paid both before its first result
    code = (
        "import json, sys\n"
        "from bpicert.services.worker import _warm_up_spec, load_compute, DEFAULT_COMPUTE\n"
        "fn = load_compute(DEFAULT_COMPUTE)\n"
        "t = fn(_warm_up_spec(), 'sim/c000/lfm/bpi/k00')\n"
        "from bpicert.services import messages\n"
        "messages.encode_table(t)\n"
        "print(json.dumps([t.num_rows, sorted(m for m in ('pandas', 'scipy.stats')"
        " if m in sys.modules)]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    rows, imported = json.loads(out.stdout)
    assert rows == 1
    assert imported == []
