import dataclasses
import hashlib
import json
import os
import threading

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import schemas
from g3dlf_data.dataset.shards import _LocalPartFile, instance_geometry, marker_path, write_scene
from tests.conftest import make_scene


def test_scene_tables_round_trip_with_checksums(tmp_path):
    marker = write_scene(tmp_path, make_scene(), [])
    by_table = {f["table"]: f for f in marker["files"]}
    assert set(by_table) == set(schemas.TABLES)
    for f in marker["files"]:
        path = tmp_path / f["path"]
        assert hashlib.sha256(path.read_bytes()).hexdigest() == f["sha256"]
        assert path.stat().st_size == f["bytes"]
        schemas.check_table(f["table"], pq.read_schema(path))
    frames = pq.read_table(tmp_path / by_table["frames"]["path"])
    assert frames["frame_index"].to_pylist() == [0, 10, 20]
    assert frames["pose_valid"].to_pylist() == [True, False, True]
    assert np.isnan(frames["camera_to_world"][1].as_py()).all()
    assert frames["color"][0].as_py().startswith(b"\xff\xd8")  # bytes kept verbatim
    inst = pq.read_table(tmp_path / by_table["instances"]["path"]).to_pylist()
    chair = next(i for i in inst if i["instance_id"] == 3)
    assert chair["point_count"] == 21**3
    assert (chair["xmin"], chair["xmax"], chair["cz"]) == pytest.approx((0.0, 1.0, 0.5), abs=1e-5)
    scene = pq.read_table(tmp_path / by_table["scenes"]["path"]).to_pylist()[0]
    assert scene["num_frames"] == 3 and scene["num_valid_frames"] == 2
    assert json.loads(scene["metadata_json"]) == {"sceneType": "Office"}
    assert marker_path(tmp_path, "scene0000_00").exists()


def test_frames_are_grouped_and_capped(tmp_path):
    scene = make_scene()
    base = scene.frames

    def many():
        for k in range(5):
            for f in base():
                f.frame_index += 100 * k
                yield f

    scene.frames = many
    marker = write_scene(tmp_path, scene, [], frames_per_row_group=4, max_file_bytes=3000)
    parts = [f for f in marker["files"] if f["table"] == "frames"]
    assert len(parts) > 1 and sum(p["rows"] for p in parts) == 15
    for p in parts:
        meta = pq.ParquetFile(tmp_path / p["path"]).metadata
        assert all(meta.row_group(i).num_rows <= 4 for i in range(meta.num_row_groups))


def test_periodic_data_sync_writes_the_same_bytes(tmp_path, monkeypatch):
    """Parts larger than the sync interval are synced as they are written (real parts are ~256 MB), on their own
    thread, so neither the writer nor the thread that hashes behind it waits for the disk; hashing in small
    chunks gives the digest of the whole file."""
    plain = write_scene(tmp_path / "plain", make_scene(), [])
    monkeypatch.setattr(_LocalPartFile, "SYNC_EVERY_BYTES", 1)
    monkeypatch.setattr(_LocalPartFile, "HASH_CHUNK_BYTES", 64)
    monkeypatch.setattr(_LocalPartFile, "BUFFER_BYTES", 64)
    synced_by: list[str] = []
    fdatasync = os.fdatasync

    def recorded_fdatasync(fd: int) -> None:
        synced_by.append(threading.current_thread().name)
        fdatasync(fd)

    monkeypatch.setattr(os, "fdatasync", recorded_fdatasync)
    synced = write_scene(tmp_path / "synced", make_scene(), [])
    assert synced_by and set(synced_by) == {"shard-sync"}, synced_by
    assert [f["sha256"] for f in synced["files"]] == [f["sha256"] for f in plain["files"]]
    for f in synced["files"]:
        assert hashlib.sha256((tmp_path / "synced" / f["path"]).read_bytes()).hexdigest() == f["sha256"]


def _row_group_ends(path) -> list[int]:
    """The byte offset where each row group of a Parquet file ends: the next one's first column chunk starts, or
    the footer does."""
    meta = pq.ParquetFile(path).metadata
    starts = [
        min(meta.row_group(i).column(j).data_page_offset for j in range(meta.num_columns))
        for i in range(meta.num_row_groups)
    ]
    footer = os.path.getsize(path) - 8 - meta.serialized_size
    return starts[1:] + [footer]


@pytest.mark.parametrize("frames_per_row_group", [1, 3])
def test_parts_close_at_the_row_group_that_reaches_the_cap(tmp_path, monkeypatch, frames_per_row_group):
    """Row groups go to the writer many per call, yet every part closes right after the row group that takes it to
    the size cap, as with a call per row group: each part but the last holds a row group ending under the cap,
    then one ending at or past it."""
    scene = make_scene()
    base = list(scene.frames())
    rng = np.random.default_rng(0)

    def many():  # 300 frames of 1-9 KB of colour each
        for k in range(100):
            for f in base:
                yield dataclasses.replace(
                    f, frame_index=f.frame_index + 100 * k, color=rng.bytes(int(rng.integers(1000, 9000)))
                )

    scene.frames = many
    calls = []
    write_table = pq.ParquetWriter.write_table
    monkeypatch.setattr(pq.ParquetWriter, "write_table", lambda w, t, **kw: calls.append(1) or write_table(w, t, **kw))
    cap = 200_000
    marker = write_scene(tmp_path, scene, [], frames_per_row_group=frames_per_row_group, max_file_bytes=cap)
    parts = [f for f in marker["files"] if f["table"] == "frames"]
    assert len(parts) > 3 and sum(p["rows"] for p in parts) == 300
    for index, p in enumerate(parts):
        ends = _row_group_ends(tmp_path / p["path"])
        assert all(end < cap for end in ends[:-1]), (index, ends)
        assert ends[-1] >= cap or index == len(parts) - 1, (index, ends)
    groups = sum(pq.ParquetFile(tmp_path / p["path"]).metadata.num_row_groups for p in parts)
    assert len(calls) < groups / 2, (len(calls), groups)  # 5 other tables: a call each
    frames = pq.read_table([tmp_path / p["path"] for p in parts])
    assert frames["frame_index"].to_pylist() == [f.frame_index + 100 * k for k in range(100) for f in base]


def test_failed_write_leaves_no_scene_behind(tmp_path):
    scene = make_scene()
    base = scene.frames

    def broken():
        yield from base()
        raise RuntimeError("disk full")

    scene.frames = broken
    with pytest.raises(RuntimeError):
        write_scene(tmp_path, scene, [])
    assert not marker_path(tmp_path, "scene0000_00").exists()
    assert not any(p.is_file() for p in tmp_path.rglob("*")), list(tmp_path.rglob("*"))


def test_schema_mismatch_is_rejected(tmp_path):
    with pytest.raises(schemas.SchemaError, match="frames.*missing columns"):
        schemas.check_table("frames", pa.table({"scene_id": ["x"]}))
    wrong = (
        schemas.table_schema("points")
        .empty_table()
        .cast(schemas.table_schema("points"))
        .set_column(2, "x", pa.array([], pa.float64()))
    )
    with pytest.raises(schemas.SchemaError, match="column x is double"):
        schemas.check_table("points", wrong)


def test_instance_geometry_handles_gaps_and_absent_ids():
    xyz = np.array([[0, 0, 0], [1, 1, 1], [5, 5, 5], [2, 0, 0]], dtype=np.float32)
    ids = np.array([4, 4, -1, 9], dtype=np.int32)
    g = instance_geometry(xyz, ids, np.array([9, 4, 6]))
    assert g["point_count"].tolist() == [1, 2, 0]
    assert g["xmax"][:2].tolist() == [2, 1] and np.isnan(g["xmax"][2])
    assert g["cx"][1] == 0.5
