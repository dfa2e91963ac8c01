import dataclasses
import gc

import numpy as np
import pyarrow.parquet as pq
import pytest

from g3dlf_data.dataset.catalog import build_catalog
from g3dlf_data.dataset.manifest import write_manifest
from g3dlf_data.dataset.reader import DatasetReader, FramePart, run_here
from g3dlf_data.dataset.shards import write_scene
from g3dlf_data.dataset.validate import validate_dataset
from g3dlf_data.errors import DatasetError
from g3dlf_data.scan.imaging import decode_depth
from g3dlf_data.storage import PARQUET_OPENS, as_path
from tests.conftest import camera_looking_plus_y, chair_front_depth, make_scene


def test_reader_round_trips_scene_data(tiny_dataset):
    r = DatasetReader(tiny_dataset)
    assert r.scene_ids() == ["scene0000_00", "scene0001_00"]
    assert r.scene_ids(split="val") == []
    info = r.scene("scene0000_00")
    assert info["source"] == "scannet" and info["metadata"] == {"sceneType": "Office"}
    assert np.array_equal(info["transforms"]["raw_to_world"], np.eye(4))
    frames = r.frames("scene0000_00")
    assert frames.frame_index.tolist() == [0, 10, 20] and frames.pose_valid.tolist() == [True, False, True]
    assert np.allclose(frames.camera_to_world[2], camera_looking_plus_y((0.5, -2.0, 0.5)))
    k = frames.intrinsics(frames.row(20))
    assert (k.width, k.height, k.fx) == (80, 60, 60.0)
    got = r.read_frames("scene0000_00", [20], columns=("depth", "depth_encoding"))
    depth = decode_depth(got[20]["depth"], got[20]["depth_encoding"], 80, 60)
    assert np.array_equal(depth, chair_front_depth(camera_looking_plus_y((0.5, -2.0, 0.5))))
    pts = r.points("scene0000_00")
    assert len(pts["x"]) == len(pts["instance_id"]) and set(np.unique(pts["instance_id"])) == {-1, 3, 5, 7}
    assert {i["instance_id"] for i in r.instances("scene0000_00")} == {3, 5, 7}
    assert len(r.descriptions("scene0001_00")) == 4


def test_reader_errors(tiny_dataset):
    r = DatasetReader(tiny_dataset)
    with pytest.raises(DatasetError, match="near matches: scene0000_00"):
        r.points("scene0000_0")
    with pytest.raises(DatasetError, match=r"no frame\(s\) \[11\]"):
        r.read_frames("scene0000_00", [0, 11])


def test_frame_reads_touch_only_the_row_groups_holding_the_frames(tmp_path, monkeypatch):
    write_scene(
        tmp_path, make_scene("scene0000_00"), [], frames_per_row_group=1
    )  # frames 0, 10, 20: one row group each
    build_catalog(tmp_path)
    reader = DatasetReader(tmp_path)
    read = []
    original = pq.ParquetFile.read_row_groups
    monkeypatch.setattr(
        pq.ParquetFile,
        "read_row_groups",
        lambda self, groups, **kw: read.append(list(groups)) or original(self, groups, **kw),
    )
    table = reader.read_frame_table("scene0000_00", [20, 0], ("pose_valid", "depth_width"))
    assert read == [[0, 2]]
    assert table["frame_index"].to_pylist() == [20, 0] and table["pose_valid"].to_pylist() == [
        True,
        True,
    ]  # in the order asked
    assert list(reader.read_frames("scene0000_00", [10], ("depth_width",))) == [10]
    assert read[-1] == [1]


def test_frame_columns_of_many_scenes_in_one_scan(tiny_dataset):
    reader = DatasetReader(tiny_dataset)
    tables = reader.frame_columns(["scene0001_00", "scene0000_00"], ("pose_valid",))
    assert list(tables) == ["scene0001_00", "scene0000_00"]
    assert tables["scene0000_00"]["frame_index"].to_pylist() == [0, 10, 20]
    assert tables["scene0000_00"]["pose_valid"].to_pylist() == [True, False, True]
    assert set(tables["scene0001_00"]["scene_id"].to_pylist()) == {"scene0001_00"}


def scene_with_frames(count: int):
    """The test scene with ``count`` frames, each with its own colour bytes (so a wrong row cannot pass)."""
    base = make_scene("scene0000_00")
    first = next(base.frames())

    def frames():
        for i in range(count):
            yield dataclasses.replace(
                first,
                frame_index=i,
                camera_to_world=camera_looking_plus_y((0.5, -3.0 + 0.01 * i, 0.5)),
                color=first.color + bytes([i]) * (100 + i),
            )

    return dataclasses.replace(base, frames=frames)


def test_scattered_frames_from_a_bucket_equal_the_local_read_in_one_ranged_get_per_run(tmp_path, s3_bucket, s3_server):
    scene = scene_with_frames(24)
    local, remote = tmp_path / "ds", as_path(s3_bucket + "/ds")
    for dataset in (local, remote):
        write_scene(dataset, scene, [], frames_per_row_group=1)
        write_manifest(dataset)
    wanted = [20, 3, 4, 6, 15, 0]  # 4 and 6 are one frame apart: fetched with frame 5 as one range
    columns = ("color", "depth", "pose_valid", "camera_to_world")
    expected = DatasetReader(local).read_frame_table("scene0000_00", wanted, columns)
    reader = DatasetReader(remote)
    reader.read_frame_table("scene0000_00", [1])  # scene list and footer read (and cached) here
    (part,) = reader.frame_parts("scene0000_00")
    start = len(s3_server.requests)
    table = reader.read_frame_table("scene0000_00", wanted, columns)
    assert table.equals(expected) and table["frame_index"].to_pylist() == wanted
    requests = s3_server.requests_since(start)
    assert {r.method for r in requests} == {"GET"} and all(
        "/frames/scene0000_00/part-000.parquet" in r.path for r in requests
    )
    first_last = [(0, 0), (3, 6), (15, 15), (20, 20)]  # row groups (= frames) of each range
    asked = sorted(tuple(int(b) for b in r.headers["range"].removeprefix("bytes=").split("-")) for r in requests)
    assert asked == [(int(part.byte_start[a]), int(part.byte_end[b]) - 1) for a, b in first_last]


def five_scene_dataset(out) -> str:
    for n in range(5):
        write_scene(out, make_scene(f"scene{n:04d}_00"), [])
    build_catalog(out)
    return "scene0003_00"


def test_a_one_scene_read_opens_only_that_scenes_parts(tmp_path):
    """Every per-scene read checks the scene id against the manifest, not a scan of every scene's scenes part
    (which made every per-scene command, and every scene of a whole-corpus job, cost the whole corpus)."""
    scene_id = five_scene_dataset(tmp_path)
    reader = DatasetReader(tmp_path)
    PARQUET_OPENS.clear()
    assert reader.scene(scene_id)["scene_id"] == scene_id
    reader.points(scene_id), reader.instances(scene_id), reader.descriptions(scene_id), reader.frames(scene_id)
    reader.scene(scene_id)  # kept: no second read
    assert dict(PARQUET_OPENS) == {"file": 5}  # its scenes, points, instances, descriptions and frames part
    with pytest.raises(DatasetError, match="near matches: scene0003_00"):
        reader.points("scene0003_0")
    assert reader.scene_ids() == [f"scene{n:04d}_00" for n in range(5)]
    assert dict(PARQUET_OPENS) == {"file": 5}  # neither the error nor the scene list opened a file
    assert {path.parent.name for path in reader._digests} == {scene_id}  # paths made for this scene only


def test_a_reader_for_some_scenes_carries_only_their_manifest_entries(tmp_path):
    scene_id = five_scene_dataset(tmp_path)
    full = DatasetReader(tmp_path)
    part = full.for_scenes([scene_id])
    assert {f["scene_id"] for f in part.manifest["files"]} == {scene_id}
    assert len(part.manifest["files"]) == len(full.manifest["files"]) // 5
    assert part.scene_ids() == [scene_id] and part.scene_row(scene_id) == full.scene_row(scene_id)
    assert part.points(scene_id)["x"].tolist() == full.points(scene_id)["x"].tolist()
    with pytest.raises(DatasetError, match="unknown scene 'scene0000_00'"):
        part.points("scene0000_00")


def test_per_scene_units_keep_nothing_once_they_return(tmp_path):
    """`validate`'s per-scene units run here through the mapper: once a unit returns, no frames footer of its
    scene is left alive (every unit's reader kept its scene's footers while the call list lived: memory grew
    by a footer a scene, 1.5 GB at 1,000 scenes)."""
    five_scene_dataset(tmp_path)
    alive: list[int] = []

    def counting(function, calls):
        for result in run_here(function, calls):
            gc.collect()
            alive.append(  # this dataset's footers (a process may hold other datasets' open, e.g. curation's queries)
                sum(type(o) is FramePart and o.path.is_relative_to(tmp_path) for o in gc.get_objects())
            )
            yield result

    result = validate_dataset(tmp_path, sample_frames=2, mapper=counting)
    assert result.checked["reprojected scenes"] == 5 and len(alive) == 5 + 5  # file checks, then re-projection
    assert alive == [0] * 10
