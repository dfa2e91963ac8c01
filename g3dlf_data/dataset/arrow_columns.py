"""Arrow arrays and tables built straight from their buffers, for the rows the shard writer makes.

In: a column's values (a Python list, or a numpy array for numbers) and the Arrow type the table schema gives
the column. Out: the `pa.Array` (`column`) or the `pa.Table` (`table`) that `pa.array` / `pa.table` would build
from them, value for value, nulls (``None``) included. Back the other way, `numpy_values` gives a numeric or
boolean column as numpy, and `value_bytes` the bytes each value of a column holds.

Why not `pa.array` (nor `to_numpy`, nor `take` with numpy indices): its first call in a process imports pandas
(to ask whether the values are a DataFrame or a Series), 0.2-0.4 s of a cold `g3dlf-data ingest` of a scene,
which never uses pandas. An array built from its buffers asks nothing. Binary and string values are joined in
one copy, not grown value by value (or none, when they are views lying end to end in one buffer already). The
types are the ones the table schemas use; any other is a `TypeError`.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import pyarrow as pa

_NUMPY_DTYPE = {
    pa.uint8(): np.uint8,
    pa.int16(): np.int16,
    pa.int32(): np.int32,
    pa.int64(): np.int64,
    pa.float32(): np.float32,
    pa.float64(): np.float64,
}
_MAX_OFFSET = np.iinfo(np.int32).max


def _validity(values: Sequence[Any] | np.ndarray) -> pa.Buffer | None:
    """The validity bitmap of ``values`` (bit set = not None), or None when nothing is null."""
    if isinstance(values, np.ndarray) and values.dtype != object:
        return None
    values = values if isinstance(values, list) else list(values)
    if values.count(None) == 0:  # a C loop: the common case costs no Python per value
        return None
    present = np.fromiter((v is not None for v in values), dtype=bool, count=len(values))
    return pa.py_buffer(np.packbits(present, bitorder="little"))


def _offsets(sizes: np.ndarray) -> pa.Buffer:
    """int32 offsets of consecutive values of ``sizes``; more than 2 GiB in one array is refused."""
    total = int(sizes.sum())
    if total > _MAX_OFFSET:
        raise ValueError(f"{total} bytes or items do not fit one Arrow array with 32-bit offsets")
    offsets = np.zeros(len(sizes) + 1, dtype=np.int32)
    np.cumsum(sizes, out=offsets[1:])
    return pa.py_buffer(offsets)


def _numbers(values: Sequence[Any] | np.ndarray, arrow_type: pa.DataType) -> pa.Array:
    dtype = _NUMPY_DTYPE[arrow_type]
    if isinstance(values, np.ndarray):
        return pa.Array.from_buffers(arrow_type, len(values), [None, pa.py_buffer(np.ascontiguousarray(values, dtype))])
    data = np.array([0 if v is None else v for v in values], dtype=dtype)
    return pa.Array.from_buffers(arrow_type, len(values), [_validity(values), pa.py_buffer(data)])


def _booleans(values: Sequence[Any]) -> pa.Array:
    bits = np.packbits(np.array([bool(v) for v in values], dtype=bool), bitorder="little")
    return pa.Array.from_buffers(pa.bool_(), len(values), [_validity(values), pa.py_buffer(bits)])


def _bytes_like(values: Sequence[Any], arrow_type: pa.DataType) -> pa.Array:
    validity = _validity(values)
    present = [v for v in values if v is not None] if validity is not None else values
    if arrow_type == pa.string():
        try:
            text = "".join(present)
        except TypeError:
            raise TypeError("bytes given for a string column") from None
        data = text.encode("utf-8")
        if len(data) != len(text):  # not all ASCII: characters are not bytes
            present = [v.encode("utf-8") for v in present]
            data = b"".join(present)
    else:
        data = _end_to_end(present)
    sizes = np.zeros(len(values), dtype=np.int64)
    lengths = np.fromiter(map(len, present), dtype=np.int64, count=len(present))
    if validity is None:
        sizes[:] = lengths
    else:
        sizes[[i for i, v in enumerate(values) if v is not None]] = lengths
    return pa.Array.from_buffers(arrow_type, len(values), [validity, _offsets(sizes), pa.py_buffer(data)])


def _end_to_end(values: Sequence[Any]) -> pa.Buffer | bytes:
    """Binary values joined end to end: when they are memoryviews that already lie end to end in one buffer (a
    reader's read buffer), that memory itself, kept alive by the views; else one copy of each."""
    if not values or any(type(v) is not memoryview for v in values):
        return b"".join(values)
    buffers = [pa.py_buffer(v) for v in values]
    start = end = buffers[0].address
    for buffer in buffers:
        if buffer.address != end:
            return b"".join(values)
        end += buffer.size
    return pa.foreign_buffer(start, end - start, base=values)


def _lists(values: Sequence[Any], arrow_type: pa.ListType) -> pa.Array:
    sizes = np.fromiter((0 if v is None else len(v) for v in values), dtype=np.int64, count=len(values))
    items = column([item for v in values if v is not None for item in v], arrow_type.value_type)
    return pa.Array.from_buffers(arrow_type, len(values), [_validity(values), _offsets(sizes)], children=[items])


def _fixed_size_lists(values: Sequence[Any] | np.ndarray, arrow_type: pa.FixedSizeListType) -> pa.Array:
    n = len(values)
    flat = np.asarray(values, dtype=_NUMPY_DTYPE[arrow_type.value_type]).reshape(n * arrow_type.list_size)
    return pa.Array.from_buffers(arrow_type, n, [None], children=[_numbers(flat, arrow_type.value_type)])


def column(values: Sequence[Any] | np.ndarray | pa.Array, arrow_type: pa.DataType) -> pa.Array:
    """``values`` as an Arrow array of ``arrow_type`` (an array of that type is returned as it is)."""
    if isinstance(values, pa.Array):
        if values.type != arrow_type:
            raise TypeError(f"an array of {values.type} given for a {arrow_type} column")
        return values
    if arrow_type in _NUMPY_DTYPE:
        return _numbers(values, arrow_type)
    if arrow_type == pa.bool_():
        return _booleans(values)
    if arrow_type in (pa.string(), pa.binary()):
        return _bytes_like(values, arrow_type)
    if pa.types.is_list(arrow_type):
        return _lists(values, arrow_type)
    if pa.types.is_fixed_size_list(arrow_type):
        return _fixed_size_lists(values, arrow_type)
    raise TypeError(f"no buffer builder for Arrow type {arrow_type}")


def table(columns: dict[str, Any], schema: pa.Schema) -> pa.Table:
    """A table of ``schema`` whose columns are ``columns[name]`` (each as `column` builds it)."""
    missing = [name for name in schema.names if name not in columns]
    extra = [name for name in columns if name not in schema.names]
    if missing or extra:
        raise ValueError(f"columns do not match the schema: missing {missing}, not in it {extra}")
    return pa.Table.from_arrays([column(columns[f.name], f.type) for f in schema], schema=schema)


def numpy_values(values: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """A numeric or boolean column without nulls as a numpy array, read from its buffers; any other column (with
    nulls, of another type) goes through `to_numpy`."""
    if values.null_count or not (values.type in _NUMPY_DTYPE or values.type == pa.bool_()):
        return values.to_numpy(zero_copy_only=False)
    dtype = np.dtype(bool if values.type == pa.bool_() else _NUMPY_DTYPE[values.type])
    parts = [np.empty(0, dtype)]
    for chunk in values.chunks if isinstance(values, pa.ChunkedArray) else [values]:
        if not len(chunk):
            continue
        data = np.frombuffer(chunk.buffers()[1], np.uint8)
        if values.type == pa.bool_():
            parts.append(np.unpackbits(data, bitorder="little")[chunk.offset : chunk.offset + len(chunk)].astype(bool))
        else:
            parts.append(data.view(dtype)[chunk.offset : chunk.offset + len(chunk)])
    return np.concatenate(parts)


def value_bytes(values: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """The bytes each value of a column holds in its buffers (int64): a binary or string value's length (0 for a
    null), a number's or boolean's width (a boolean counts 1), a fixed-size list's items' widths added; any other
    type is a `TypeError`."""
    arrow_type = values.type
    if arrow_type in (pa.string(), pa.binary()):
        sizes = [np.zeros(0, np.int64)]
        for chunk in values.chunks if isinstance(values, pa.ChunkedArray) else [values]:
            if len(chunk):
                offsets = np.frombuffer(chunk.buffers()[1], np.int32)[chunk.offset : chunk.offset + len(chunk) + 1]
                sizes.append(np.diff(offsets).astype(np.int64))
        return np.concatenate(sizes)
    count = 1
    if pa.types.is_fixed_size_list(arrow_type):
        count, arrow_type = arrow_type.list_size, arrow_type.value_type
    if arrow_type == pa.bool_():
        width = 1
    elif arrow_type in _NUMPY_DTYPE:
        width = np.dtype(_NUMPY_DTYPE[arrow_type]).itemsize
    else:
        raise TypeError(f"no byte size for values of Arrow type {values.type}")
    return np.full(len(values), count * width, np.int64)
