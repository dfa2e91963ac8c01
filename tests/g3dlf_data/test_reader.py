import numpy as np
import pytest

from g3dlf_data.errors import DatasetError
from g3dlf_data.imaging import decode_depth
import pyarrow.parquet as pq

from g3dlf_data.catalog import build_catalog
from g3dlf_data.reader import DatasetReader
from g3dlf_data.shards import write_scene
from tests.conftest import chair_front_depth, camera_looking_plus_y, make_scene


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
    write_scene(tmp_path, make_scene("scene0000_00"), [], frames_per_row_group=1)  # frames 0, 10, 20: one row group each
    build_catalog(tmp_path)
    reader = DatasetReader(tmp_path)
    read = []
    original = pq.ParquetFile.read_row_groups
    monkeypatch.setattr(pq.ParquetFile, "read_row_groups", lambda self, groups, **kw: read.append(list(groups)) or original(self, groups, **kw))
    table = reader.read_frame_table("scene0000_00", [20, 0], ("pose_valid", "depth_width"))
    assert read == [[0, 2]]
    assert table["frame_index"].to_pylist() == [20, 0] and table["pose_valid"].to_pylist() == [True, True]  # in the order asked
    assert list(reader.read_frames("scene0000_00", [10], ("depth_width",))) == [10]
    assert read[-1] == [1]


def test_frame_columns_of_many_scenes_in_one_scan(tiny_dataset):
    reader = DatasetReader(tiny_dataset)
    tables = reader.frame_columns(["scene0001_00", "scene0000_00"], ("pose_valid",))
    assert list(tables) == ["scene0001_00", "scene0000_00"]
    assert tables["scene0000_00"]["frame_index"].to_pylist() == [0, 10, 20]
    assert tables["scene0000_00"]["pose_valid"].to_pylist() == [True, False, True]
    assert set(tables["scene0001_00"]["scene_id"].to_pylist()) == {"scene0001_00"}
