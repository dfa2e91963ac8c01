"""The synthetic Structured3D release: layout and encodings of §2, and images that agree with the poses and boxes.

These checks decode the files with the dataset's own conventions written out here (not through our reader).
"""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
from PIL import Image

from g3dlf_data.scan.labels import NYU40_PALETTE
from g3dlf_data.synth.structured3d import write_structured3d


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    out = tmp_path_factory.mktemp("s3d")
    started = time.perf_counter()
    gt = write_structured3d(out, scenes=2, rooms=2, views_per_room=2, empty=True, errata=True, seed=4)
    return gt, time.perf_counter() - started


def _rooms(gt):
    return [(scene, room) for scene in gt.scenes for room in scene.rooms]


def test_layout_is_the_release_layout(release):
    gt, seconds = release
    assert seconds < 10
    assert gt.root.name == "Structured3D" and gt.metadata == gt.root.parent / "metadata"
    for scene in gt.scenes:
        assert (scene.folder / "bbox_3d.json").is_file() and (scene.folder / "annotation_3d.json").is_file()
        semantics_ids = {
            item["ID"] for item in json.loads((scene.folder / "annotation_3d.json").read_text())["semantics"]
        }
        room_folders = sorted(p.name for p in (scene.folder / "2D_rendering").iterdir())
        assert all(name.isdigit() for name in room_folders)
        assert {int(name) for name in room_folders} == semantics_ids == {room.room_id for room in scene.rooms}
    for scene, room in _rooms(gt):
        room_dir = scene.folder / "2D_rendering" / str(room.room_id)
        assert sorted(p.name for p in (room_dir / "perspective").iterdir()) == ["empty", "full"]  # no simple/
        assert {"camera_xyz.txt", "layout.txt", "full", "empty"} <= {p.name for p in (room_dir / "panorama").iterdir()}
        for view in sorted((room_dir / "perspective" / "full").iterdir()):
            assert sorted(p.name for p in view.iterdir()) == sorted(
                [
                    "rgb_rawlight.png",
                    "semantic.png",
                    "instance.png",
                    "albedo.png",
                    "depth.png",
                    "normal.png",
                    "layout.json",
                    "camera_pose.txt",
                ]
            )
            assert not (room_dir / "perspective" / "empty" / view.name / "instance.png").exists()  # full only
        assert {"rgb_coldlight.png", "rgb_rawlight.png", "rgb_warmlight.png", "instance.png"} <= {
            p.name for p in (room_dir / "panorama" / "full").iterdir()
        }
        assert not (room_dir / "panorama" / "empty" / "instance.png").exists()


def test_metadata_files(release):
    gt, _ = release
    raw = (gt.metadata / "labelids.txt").read_bytes()
    assert not raw.endswith(b"\n")
    lines = raw.decode().split("\n")
    assert (
        len(lines) == 40 and lines[0] == "1\twall" and lines[23] == "24\trefrigerator" and lines[39] == "40\totherprop"
    )
    errata = (gt.metadata / "errata.txt").read_text().splitlines()
    assert gt.errata_scenes == [gt.scenes[-1].scene_id]
    assert (
        f"{gt.scenes[0].scene_id}_room_{gt.scenes[0].rooms[-1].room_id}" in errata and gt.scenes[-1].scene_id in errata
    )


def test_encodings(release):
    gt, _ = release
    scene, room = _rooms(gt)[0]
    view = room.views[1].folder
    semantic = Image.open(view / "semantic.png")
    assert semantic.mode == "P"
    np.testing.assert_array_equal(np.array(semantic.getpalette()[: 41 * 3]).reshape(41, 3), NYU40_PALETTE)
    ids = np.array(semantic)
    assert ids.dtype == np.uint8 and set(np.unique(ids)) <= set(range(41)) and {1, 2} <= set(np.unique(ids))
    assert cv2.imread(str(view / "semantic.png"), cv2.IMREAD_COLOR).shape[2] == 3  # what a cv2 reader would wrongly get
    for name in ("depth.png", "instance.png"):
        image = cv2.imread(str(view / name), cv2.IMREAD_UNCHANGED)
        assert image.dtype == np.uint16 and image.shape == (90, 160)
    instance = cv2.imread(str(view / "instance.png"), cv2.IMREAD_UNCHANGED)
    assert 65535 in instance and set(np.unique(instance)) - {65535} <= {o.instance_id for o in scene.objects}
    rgb = cv2.imread(str(view / "rgb_rawlight.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (90, 160, 4) and (rgb[:, :, 3] == 255).all()
    normal = cv2.imread(str(view / "normal.png"))[:, :, ::-1].astype(np.float64) / 128 - 1
    np.testing.assert_allclose(np.linalg.norm(normal, axis=2), 1, atol=0.02)
    pose = (view / "camera_pose.txt").read_text().split()
    assert len(pose) == 12 and pose[-1] == "1"
    toward, up = np.array(pose[3:6], float), np.array(pose[6:9], float)
    assert np.linalg.norm(toward) > 10 and abs(toward @ up) > 0  # not unit, up not orthogonal to the tilted view


def _perspective_points(view_dir):
    """World points (mm) of the depth pixels, decoded with the dataset's parse_camera_info + the OpenCV y flip."""
    values = np.array((view_dir / "camera_pose.txt").read_text().split(), float)
    depth = cv2.imread(str(view_dir / "depth.png"), cv2.IMREAD_UNCHANGED).astype(float)
    h, w = depth.shape
    forward = values[3:6] / np.linalg.norm(values[3:6])
    right = np.cross(forward, values[6:9] / np.linalg.norm(values[6:9]))
    right /= np.linalg.norm(right)
    dataset_up = -np.cross(forward, right)  # the dataset's V
    fx, fy = (w / 2) / np.tan(values[9]), (h / 2) / np.tan(values[10])
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    x_cam = (cols - w / 2) / fx * depth
    y_up = -(rows - h / 2) / fy * depth  # image rows grow downwards, V points up
    points = values[:3] + x_cam[..., None] * right + y_up[..., None] * dataset_up + depth[..., None] * forward
    return points, depth


def _panorama_points(folder, camera):
    depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED).astype(float)
    h, w = depth.shape
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    u = (cols / w - 0.5) * 2 * np.pi  # inverse of col = (u/2pi + 0.5) W
    v = (rows / h - 0.5) * np.pi  # inverse of row = (v/pi + 0.5) H, v = -atan(z / r)
    direction = np.stack([np.cos(v) * np.sin(u), np.cos(v) * np.cos(u), -np.sin(v)], -1)
    return camera + depth[..., None] * direction, depth


def test_images_agree_with_poses_and_boxes(release):
    gt, _ = release
    for scene, room in _rooms(gt):
        room_dir = scene.folder / "2D_rendering" / str(room.room_id)
        lo, hi = room.bounds_min * 1000, room.bounds_max * 1000
        objects = {o.instance_id: o for o in scene.objects if o.room_id == room.room_id}
        camera = np.array((room_dir / "panorama" / "camera_xyz.txt").read_text().split(), float)
        folders = [(room_dir / "panorama" / "full", _panorama_points(room_dir / "panorama" / "full", camera))]
        folders += [
            (view.folder, _perspective_points(view.folder)) for view in room.views if view.kind == "perspective"
        ]
        for folder, (points, depth) in folders:
            hit = depth > 0
            assert hit.mean() > 0.99
            semantic = np.array(Image.open(folder / "semantic.png"))
            instance = cv2.imread(str(folder / "instance.png"), cv2.IMREAD_UNCHANGED)
            np.testing.assert_allclose(points[hit & (semantic == 2)][:, 2], 0, atol=2.0)  # floor at z = 0
            np.testing.assert_allclose(points[hit & (semantic == 22)][:, 2], hi[2], atol=3.0)  # ceiling
            inside = (points[hit] >= lo - 3).all(1) & (points[hit] <= hi + 3).all(1)
            assert inside.all()
            for instance_id, obj in objects.items():
                mask = hit & (instance == instance_id)
                if mask.any():
                    assert (semantic[mask] == obj.nyu40_id).all()
                    assert (points[mask] >= obj.aabb_min * 1000 - 3).all() and (
                        points[mask] <= obj.aabb_max * 1000 + 3
                    ).all()
            assert np.isin(semantic[hit & (instance == 65535)], [1, 2, 22]).all()  # background = wall/floor/ceiling


def test_empty_configuration_has_no_furniture_and_same_camera(release):
    gt, _ = release
    scene, room = _rooms(gt)[0]
    full, empty = room.views[1].folder, room.views[1].folder.parent.parent / "empty" / room.views[1].folder.name
    assert (full / "camera_pose.txt").read_text() == (empty / "camera_pose.txt").read_text()
    assert set(np.unique(np.array(Image.open(empty / "semantic.png")))) <= {1, 2, 22}


def test_seed_makes_it_reproducible(tmp_path):
    first = write_structured3d(tmp_path / "a", rooms=1, views_per_room=1, panorama=False, seed=7)
    write_structured3d(tmp_path / "b", rooms=1, views_per_room=1, panorama=False, seed=7)
    view = first.scenes[0].rooms[0].views[0].folder.relative_to(tmp_path / "a")
    for name in ("depth.png", "instance.png", "semantic.png", "camera_pose.txt"):
        assert (tmp_path / "a" / view / name).read_bytes() == (tmp_path / "b" / view / name).read_bytes()
    assert not (tmp_path / "a" / view.parent.parent.parent / "panorama").exists()
    with pytest.raises(ValueError, match="objects_per_room"):
        write_structured3d(tmp_path / "c", objects_per_room=5)
