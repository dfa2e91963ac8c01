import numpy as np
import pytest

from g3dlf_data.errors import DatasetError
from g3dlf_data.imaging import decode_depth
from g3dlf_data.reader import DatasetReader
from tests.conftest import chair_front_depth, camera_looking_plus_y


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
