"""Arrays built from buffers equal `pa.array`'s for every column type the schemas use, and a whole ingest of a
scene, catalog included, never imports pandas."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import schemas
from g3dlf_data.dataset import arrow_columns
from g3dlf_data.dataset.shards import descriptions_to_table, frames_to_table, instances_to_table, points_to_table
from g3dlf_data.synth.scannet import write_scannet_release
from tests.conftest import make_scene

REPO = Path(__file__).resolve().parents[3]

CASES = [
    (pa.uint8(), np.array([0, 7, 255], dtype=np.uint8)),
    (pa.int16(), [3, None, -40]),
    (pa.int32(), np.arange(-2, 5, dtype=np.int64)),
    (pa.int32(), [None, None]),
    (pa.int64(), [2**40, 0]),
    (pa.float32(), np.array([0.5, np.nan, -1e30], dtype=np.float64)),
    (pa.float64(), [1.25, None, float("inf")]),
    (pa.bool_(), [True, False, None, True, True, False, True, False, True]),
    (pa.string(), ["", "chair", None, "ß é 椅子"]),
    (pa.binary(), [b"\x00\xff", None, b"", b"jpeg bytes"]),
    (pa.list_(pa.int32()), [[1, 2], [], None, [7]]),
    (pa.list_(pa.string()), [["a.sens", "b.ply"], []]),
    (pa.list_(pa.float64(), 16), [list(range(16)), [0.5] * 16]),
    (pa.list_(pa.float64(), 16), np.eye(4).reshape(1, 16)),
]


@pytest.mark.parametrize(("arrow_type", "values"), CASES, ids=[f"{t}-{i}" for i, (t, _) in enumerate(CASES)])
def test_column_equals_pa_array(arrow_type, values):
    built = arrow_columns.column(values, arrow_type)
    expected = pa.array(values.tolist() if getattr(values, "ndim", 1) > 1 else values, arrow_type)  # rows of a matrix
    built.validate(full=True)
    assert built.type == arrow_type and built.null_count == expected.null_count
    assert repr(built.to_pylist()) == repr(expected.to_pylist())  # repr: NaN equals NaN


@pytest.mark.parametrize("arrow_type", [t for t, _ in CASES])
def test_empty_columns(arrow_type):
    built = arrow_columns.column([], arrow_type)
    built.validate(full=True)
    assert len(built) == 0 and built.type == arrow_type


def test_shard_tables_equal_what_pa_table_builds():
    scene = make_scene()
    frames = list(scene.frames())
    for table, built in [
        ("frames", frames_to_table(scene.scene_id, frames)),
        ("points", points_to_table(scene)),
        ("instances", instances_to_table(scene)),
        ("descriptions", descriptions_to_table(scene)),
    ]:
        built.validate(full=True)
        assert built.schema.equals(schemas.table_schema(table), check_metadata=True)
        expected = pa.table(built.to_pydict(), schema=schemas.table_schema(table))
        for name in built.schema.names:  # repr: NaN (the pose of a frame without one) equals NaN
            assert repr(built[name].to_pylist()) == repr(expected[name].to_pylist()), (table, name)
    assert frames_to_table(scene.scene_id, frames).column("color").to_pylist() == [f.color for f in frames]


def test_wrong_input_is_refused():
    schema = pa.schema([("a", pa.int32()), ("b", pa.string())])
    with pytest.raises(ValueError, match=r"missing \['b'\], not in it \['c'\]"):
        arrow_columns.table({"a": [1], "c": ["x"]}, schema)
    with pytest.raises(TypeError, match="bytes given for a string column"):
        arrow_columns.column([b"x"], pa.string())
    with pytest.raises(TypeError, match="an array of int64 given for a int32 column"):
        arrow_columns.column(pa.array([1]), pa.int32())
    with pytest.raises(TypeError, match="no buffer builder"):
        arrow_columns.column([1], pa.date32())


@pytest.mark.parametrize(
    "arrow_type, values",
    [
        (pa.int32(), [5, -1, 7, 0, 9, 11, 2]),
        (pa.float64(), [0.5, -2.0, 3.25, 1e9, 0.0, 7.0, 8.0]),
        (pa.bool_(), [True, False, True, True, False, False, True]),
    ],
)
def test_numpy_values_equal_to_numpy_on_sliced_and_chunked_columns(arrow_type, values):
    """Read from the buffers, offsets of sliced arrays (bit offsets of booleans) and chunk seams included."""
    whole = pa.array(values, arrow_type)
    chunked = pa.chunked_array([whole.slice(1, 3), whole.slice(4), whole.slice(0, 0)])
    for column in (whole, whole.slice(3), chunked):
        got = arrow_columns.numpy_values(column)
        assert got.dtype == column.to_numpy(zero_copy_only=False).dtype
        assert np.array_equal(got, column.to_numpy(zero_copy_only=False))
    with_null = pa.array([1, None], pa.int32())
    assert np.isnan(arrow_columns.numpy_values(with_null)[1])  # nulls: through `to_numpy`


def test_a_cold_ingest_never_imports_pandas(tmp_path):
    """pyarrow imports pandas on its first `pa.array`, `pa.table` or `pq.read_table` (0.2 s or more): the whole
    `g3dlf-data ingest` of a scene, from the CLI, catalog and report included, must never get there."""
    write_scannet_release(tmp_path / "raw", scenes=1, frames=6, color_size=(64, 48), depth_size=(32, 24))
    code = f"""
import sys
sys.argv = ["g3dlf-data", "ingest", "scannet", {str(tmp_path / "raw")!r}, "--out", {str(tmp_path / "ds")!r},
            "--no-progress"]
from cli.data import main
try:
    main()
except SystemExit as done:
    assert not done.code, done.code
print("imported pandas:", "pandas" in sys.modules)
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "1 scene(s) written" in proc.stdout, proc.stdout
    assert "imported pandas: False" in proc.stdout, proc.stdout
