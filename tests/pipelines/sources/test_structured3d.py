"""Structured3D reader: a hand-written view with known numbers, the synthetic release, bad input and the SceneVerse
join."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from g3dlf_data.dataset.report import SceneReport
from g3dlf_data.errors import InputError, SceneSkipped
from g3dlf_data.scan.geometry import project_points
from g3dlf_data.scan.scene import UNANNOTATED, Description
from g3dlf_data.synth.structured3d import write_structured3d
from pipelines.sources import structured3d as s3d
from tests.conftest import joined_by_scene

ROOM = 485142
EYE_M = np.array([1.0, 2.0, 1.5])


def _palette_png(path: Path, ids: np.ndarray) -> None:
    image = Image.fromarray(ids.astype(np.uint8), mode="P")
    image.putpalette([(i * 37) % 256 for i in range(256 * 3)])
    image.save(path)


def _png(path: Path, image: np.ndarray) -> None:
    assert cv2.imwrite(str(path), image)


def _hand_scene(root: Path) -> Path:
    """scene_03100 with one 8x6 perspective view and one 4x2 panorama, written byte by byte as the release does."""
    scene = root / "scene_03100"
    view = scene / "2D_rendering" / str(ROOM) / "perspective" / "full" / "0"
    pano = scene / "2D_rendering" / str(ROOM) / "panorama"
    view.mkdir(parents=True)
    (pano / "full").mkdir(parents=True)
    boxes = [
        {
            "ID": "7",
            "basis": np.eye(3).tolist(),
            "coeffs": [100, 100, 100],
            "centroid": [0, 4000, 2500],
        },  # ID as a string
        {"ID": 8, "basis": np.eye(3).tolist(), "coeffs": [50, 50, 50], "centroid": [0, 4000, 2000]},
        {"ID": 12, "basis": np.eye(3).tolist(), "coeffs": [50, 50, 50], "centroid": [9000, 9000, 0]},  # never seen
    ]
    (scene / "bbox_3d.json").write_text(json.dumps(boxes))
    annotation = {
        "junctions": [],
        "lines": [],
        "planes": [],
        "semantics": [{"ID": ROOM, "type": "bedroom", "planeID": []}],
        "planeLineMatrix": [],
        "lineJunctionMatrix": [],
        "cuboids": [],
        "manhattan": [],
    }
    (scene / "annotation_3d.json").write_text(json.dumps(annotation))
    # eye (1000, 2000, 1500) mm looking along +y (length 2), up +z (length 3), xfov 0.6, yfov 0.5, CRLF.
    (view / "camera_pose.txt").write_bytes(b"1000 2000 1500 0 2 0 0 0 3 0.6 0.5 1\r\n")
    depth = np.full((6, 8), 2000, np.uint16)
    depth[5, 7] = 0  # no reading
    _png(view / "depth.png", depth)
    flat = np.arange(48)
    rgb = np.stack([np.full(48, 200), np.full(48, 100), flat * 5, np.full(48, 255)], 1).reshape(
        6, 8, 4
    )  # BGRA, alpha present
    _png(view / "rgb_rawlight.png", rgb.astype(np.uint8))
    _palette_png(view / "semantic.png", (flat % 41).reshape(6, 8))  # every NYU40 id 0..40 occurs
    instance = np.full(48, 65535, np.uint16)
    instance[[3, 5, 46]] = 7  # semantic ids 3, 5, 5 -> chair
    instance[10] = 8  # semantic id 10 -> bookshelf
    instance[[20, 21]] = 99  # not in bbox_3d.json
    _png(view / "instance.png", instance.reshape(6, 8))
    (pano / "camera_xyz.txt").write_bytes(b"1000 2000 1500\r\n")
    _png(pano / "full" / "depth.png", np.full((2, 4), 2000, np.uint16))
    _png(pano / "full" / "rgb_rawlight.png", np.full((2, 4, 3), 90, np.uint8))
    _palette_png(pano / "full" / "semantic.png", np.ones((2, 4)))
    _png(pano / "full" / "instance.png", np.full((2, 4), 65535, np.uint16))
    return scene


def _point_at(cloud, xyz):
    distance = np.linalg.norm(cloud.xyz - np.asarray(xyz, np.float32), axis=1)
    assert distance.min() < 1e-5, f"no fused point at {xyz}"
    return int(distance.argmin())


@pytest.fixture
def hand(tmp_path):
    _hand_scene(tmp_path)
    report = SceneReport("scene_03100")
    scene = s3d.read_scene(tmp_path, "scene_03100", s3d.Options(voxel_size=0.001), report)
    return tmp_path, scene, report


def test_hand_view_camera_is_exact(hand):
    root, scene, _ = hand
    frames = list(scene.frames())
    assert [f.view_name for f in frames] == [f"{ROOM}/panorama", f"{ROOM}/perspective/0"]
    perspective = frames[1]
    k = perspective.color_intrinsics
    assert (k.width, k.height, k.cx, k.cy, k.model) == (8, 6, 4.0, 3.0, "pinhole")
    assert k.fx == 4.0 / np.tan(0.6) and k.fy == 3.0 / np.tan(0.5)  # floats, not truncated to 5
    assert perspective.depth_intrinsics == k
    # R_world->cam rows [U; WxU; W] = [(1,0,0); (0,0,-1); (0,1,0)]: camera x = world +x, camera y (down) = world -z.
    expected = np.array([[1, 0, 0, 1.0], [0, 0, 1, 2.0], [0, -1, 0, 1.5], [0, 0, 0, 1]])
    np.testing.assert_allclose(perspective.camera_to_world, expected, atol=1e-15)
    assert perspective.pose_valid and perspective.depth_kind == "z" and perspective.depth_scale == 1000.0


def test_hand_view_is_not_upside_down(hand):
    _, scene, _ = hand
    frame = list(scene.frames())[1]
    above = EYE_M + [0, 2.0, 0.5]  # 2 m ahead, 0.5 m above the camera centre
    below = EYE_M + [0, 2.0, -0.5]
    col, row, z = project_points(np.array([above, below]), frame.color_intrinsics, frame.camera_to_world)
    assert (z > 0).all() and col.tolist() == [4, 4]
    assert row[0] < frame.color_intrinsics.cy < row[1]


def test_hand_view_bytes_stay_verbatim(hand):
    root, scene, _ = hand
    view = root / "scene_03100" / "2D_rendering" / str(ROOM) / "perspective" / "full" / "0"
    frame = list(scene.frames())[1]
    assert frame.color == (view / "rgb_rawlight.png").read_bytes() and frame.color_encoding == "png"
    assert frame.depth == (view / "depth.png").read_bytes() and frame.depth_encoding == "png_u16"
    assert frame.instance == (view / "instance.png").read_bytes()


def test_hand_view_points_labels_and_instances(hand):
    root, scene, report = hand
    cloud = scene.points
    assert len(cloud) == 47 + 8  # 48 perspective pixels less one without depth, 8 panorama pixels
    # Pixel (row 0, col 0) at 2 m z-depth: camera (-4/fx*2, -3/fy*2, 2) m.
    top_left = _point_at(cloud, [1.0 - 2 * np.tan(0.6), 4.0, 1.5 + 2 * np.tan(0.5)])
    assert cloud.instance_id[top_left] == UNANNOTATED and cloud.nyu40_id[top_left] == 0
    np.testing.assert_array_equal(cloud.rgb[top_left], [0, 100, 200])  # BGRA written, RGB read, alpha dropped
    # Pixel 5 (row 0, col 5): instance 7, semantic 5, colour blue channel 25.
    pixel5 = _point_at(cloud, [1.0 + 2 * (5 - 4) * np.tan(0.6) / 4, 4.0, 1.5 + 2 * np.tan(0.5)])
    assert cloud.instance_id[pixel5] == 7 and cloud.nyu40_id[pixel5] == 5
    np.testing.assert_array_equal(cloud.rgb[pixel5], [25, 100, 200])
    perspective = cloud.nyu40_id[np.isclose(cloud.xyz[:, 1], 4.0)]
    assert sorted(set(perspective.tolist())) == list(range(41))  # palette indices, not RGB
    assert (cloud.room_id == ROOM).all()
    assert (cloud.instance_id == 7).sum() == 3 and (cloud.instance_id == 8).sum() == 1
    assert (cloud.instance_id == UNANNOTATED).sum() == 55 - 4  # the two pixels of id 99 included
    assert [
        (i.instance_id, i.category, i.nyu40_id, i.nyu40_class, i.room_id, i.source_instance_id) for i in scene.instances
    ] == [
        (7, "chair", 5, "chair", ROOM, "7"),
        (8, "bookshelf", 10, "bookshelf", ROOM, "8"),
    ]
    unknown = [e for e in report.entries if e.reason == "unknown_instance"]
    assert len(unknown) == 1 and unknown[0].count == 2 and "99" in unknown[0].detail
    assert unknown[0].file == f"scene_03100/2D_rendering/{ROOM}/perspective/full/0/instance.png"
    unseen = [e for e in report.entries if e.reason == "no_points"]
    assert len(unseen) == 1 and unseen[0].count == 1 and "12" in unseen[0].detail
    assert {e.reason for e in report.entries} == {"unknown_instance", "no_points"}


def test_hand_panorama_back_projection(hand):
    _, scene, _ = hand
    frame = list(scene.frames())[0]
    k = frame.color_intrinsics
    assert (k.model, k.width, k.height) == ("equirectangular", 4, 2) and np.isnan([k.fx, k.fy, k.cx, k.cy]).all()
    assert frame.depth_kind == "range" and frame.depth_scale == 1000.0
    expected = np.eye(4)
    expected[:3, 3] = EYE_M
    np.testing.assert_array_equal(frame.camera_to_world, expected)
    # Pixel (col 2, row 0): lon = 2pi(2.5/4 - 0.5) = pi/4, lat = pi(0.5 - 0.5/2) = pi/4, range 2 m.
    point = _point_at(scene.points, EYE_M + [1.0, 1.0, np.sqrt(2)])
    assert scene.points.nyu40_id[point] == 1
    # Every ray maps back to its own pixel centre through §2.3's forward mapping.
    rays = s3d.equirect_rays(16, 8).reshape(-1, 3)
    u = np.arctan2(rays[:, 0], rays[:, 1])
    v = -np.arctan(rays[:, 2] / np.hypot(rays[:, 0], rays[:, 1]))
    cols, rows = np.meshgrid(np.arange(16) + 0.5, np.arange(8) + 0.5)
    np.testing.assert_allclose((u / (2 * np.pi) + 0.5) * 16, cols.reshape(-1), atol=1e-9)
    np.testing.assert_allclose((v / np.pi + 0.5) * 8, rows.reshape(-1), atol=1e-9)


def test_hand_scene_metadata(hand):
    root, scene, _ = hand
    assert scene.scene_id == "scene_03100" and scene.source == "structured3d" and scene.split == "val"
    np.testing.assert_array_equal(scene.transforms["raw_to_world"], np.diag([0.001, 0.001, 0.001, 1.0]))
    assert json.loads(scene.metadata["room_types"]) == {str(ROOM): "bedroom"}
    assert all((root / path).is_file() for path in scene.raw_files)
    assert (
        "scene_03100/bbox_3d.json" in scene.raw_files
        and f"scene_03100/2D_rendering/{ROOM}/panorama/camera_xyz.txt" in scene.raw_files
    )
    assert sorted(str(p.relative_to(root)) for p in s3d.required_files(root, "scene_03100", s3d.Options())) == sorted(
        scene.raw_files
    )


def test_semantic_read_as_rgb_is_refused(tmp_path):
    scene = _hand_scene(tmp_path)
    semantic = scene / "2D_rendering" / str(ROOM) / "perspective" / "full" / "0" / "semantic.png"
    rgb = cv2.imread(str(semantic), cv2.IMREAD_COLOR)  # the palette expanded to colours, as cv2/imageio do
    assert rgb.ndim == 3
    _png(semantic, rgb)
    report = SceneReport("scene_03100")
    scene_read = s3d.read_scene(tmp_path, "scene_03100", s3d.Options(), report)
    skipped = [e for e in report.entries if e.action == "skipped"]
    assert [(e.reason, e.file) for e in skipped] == [("semantic_not_palette", str(semantic.relative_to(tmp_path)))]
    assert "mode RGB" in skipped[0].detail
    assert [f.view_name for f in scene_read.frames()] == [f"{ROOM}/panorama"]


def test_semantic_ids_above_40_read_as_void(tmp_path):
    scene = _hand_scene(tmp_path)
    semantic = scene / "2D_rendering" / str(ROOM) / "perspective" / "full" / "0" / "semantic.png"
    ids = np.array(Image.open(semantic))
    ids[0, 1] = 77
    _palette_png(semantic, ids)
    report = SceneReport("scene_03100")
    cloud = s3d.read_scene(tmp_path, "scene_03100", s3d.Options(voxel_size=0.001), report).points
    flagged = [e for e in report.entries if e.reason == "semantic_out_of_range"]
    assert [(e.count, e.file) for e in flagged] == [(1, str(semantic.relative_to(tmp_path)))]
    pixel1 = _point_at(cloud, [1.0 + 2 * (1 - 4) * np.tan(0.6) / 4, 4.0, 1.5 + 2 * np.tan(0.5)])
    assert cloud.nyu40_id[pixel1] == 0


def test_split_from_scene_number(tmp_path):
    assert [s3d.split_of(f"scene_{n:05d}") for n in (0, 2999, 3000, 3249, 3250, 3499, 3500)] == [
        "train",
        "train",
        "val",
        "val",
        "test",
        "test",
        "",
    ]
    assert s3d.scene_split(tmp_path, "scene_03250", s3d.Options()) == "test"  # no file is read


# ---------------------------------------------------------------------------------------------- synthetic release


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    out = tmp_path_factory.mktemp("release")
    return out, write_structured3d(out, scenes=1, rooms=2, views_per_room=2, empty=True, seed=11)


def test_reads_the_synthetic_release(release):
    out, gt = release
    expected = gt.scenes[0]
    assert (
        s3d.discover_scenes(out, s3d.Options())
        == s3d.discover_scenes(out / "Structured3D", s3d.Options())
        == ["scene_00000"]
    )
    report = SceneReport("scene_00000")
    scene = s3d.read_scene(out, "scene_00000", s3d.Options(voxel_size=0.02), report)
    assert report.entries == []
    frames = list(scene.frames())
    assert len(frames) == 2 * (1 + 2)  # 'empty' renderings are not read
    assert [f.frame_index for f in frames] == list(range(6))
    truth = {
        (v.room_id, v.folder.name if v.kind == "perspective" else "panorama"): v
        for room in expected.rooms
        for v in room.views
    }
    for frame in frames:
        room_id, *rest = frame.view_name.split("/")
        view = truth[(int(room_id), rest[-1])]
        np.testing.assert_allclose(frame.camera_to_world, view.camera_to_world, atol=1e-12)
        assert (frame.color_intrinsics.width, frame.color_intrinsics.height) == (view.width, view.height)
    assert [f.color for f in scene.frames()] == [f.color for f in frames]  # re-iterable
    revived = pickle.loads(pickle.dumps((scene.frames, s3d.Options())))[0]  # workers are spawned
    assert [f.depth for f in revived()] == [f.depth for f in frames]
    objects = {o.instance_id: o for o in expected.objects}
    assert {i.instance_id for i in scene.instances} == set(objects)
    for instance in scene.instances:
        obj = objects[instance.instance_id]
        assert instance.nyu40_id == obj.nyu40_id and instance.category == s3d.NYU40_CLASSES[obj.nyu40_id]
        assert instance.room_id == obj.room_id
        points = scene.points.xyz[scene.points.instance_id == instance.instance_id]
        assert len(points) > 20
        assert (points >= obj.aabb_min - 0.011).all() and (points <= obj.aabb_max + 0.011).all()
    rooms = {room.room_id: room for room in expected.rooms}
    for room_id in np.unique(scene.points.room_id):
        inside = scene.points.xyz[scene.points.room_id == room_id]
        assert (inside >= rooms[room_id].bounds_min - 0.011).all() and (
            inside <= rooms[room_id].bounds_max + 0.011
        ).all()
    floor = scene.points.xyz[scene.points.nyu40_id == 2]
    assert np.abs(floor[:, 2]).max() < 0.011


def test_view_selection_and_point_cap(release):
    out, _ = release
    report = SceneReport("scene_00000")
    only_perspective = s3d.read_scene(out, "scene_00000", s3d.Options(views=("perspective",), max_points=500), report)
    assert all("/perspective/" in f.view_name for f in only_perspective.frames())
    assert len(only_perspective.points) == 500
    capped = [e for e in report.entries if e.reason == "max_points"]
    assert len(capped) == 1 and capped[0].count > 0
    only_panorama = s3d.read_scene(out, "scene_00000", s3d.Options(views=("panorama",)), SceneReport("scene_00000"))
    assert [f.view_name.split("/")[1] for f in only_panorama.frames()] == ["panorama", "panorama"]


# ---------------------------------------------------------------------------------------------- bad input


@pytest.fixture
def small(tmp_path):
    gt = write_structured3d(tmp_path, rooms=1, views_per_room=2, size=(32, 18), panorama_size=(32, 16), seed=5)
    return tmp_path, gt.scenes[0].rooms[0].views[1].folder  # the first perspective view


def _read(root, options=None):
    report = SceneReport("scene_00000")
    return s3d.read_scene(root, "scene_00000", options or s3d.Options(), report), report


def _set_depth_size(view):
    _png(view / "depth.png", np.full((9, 16), 1000, np.uint16))


@pytest.mark.parametrize(
    ("damage", "reason", "file", "detail"),
    [
        (lambda view: (view / "camera_pose.txt").unlink(), "missing_camera_pose", "camera_pose.txt", "file not found"),
        (
            lambda view: (view / "camera_pose.txt").write_text("1000 2000 1500"),
            "bad_camera_pose",
            "camera_pose.txt",
            "found 3",
        ),
        (
            lambda view: (view / "camera_pose.txt").write_text("0 0 0 0 0 1 0 0 1 0.7 0.4 1"),
            "bad_camera_pose",
            "camera_pose.txt",
            "parallel",
        ),
        (_set_depth_size, "image_size_mismatch", "depth.png", "16x9 but rgb_rawlight.png is 32x18"),
        (
            lambda view: _png(view / "depth.png", np.zeros((18, 32), np.uint16)),
            "empty_depth",
            "depth.png",
            "every depth pixel is 0",
        ),
        (
            lambda view: _png(view / "depth.png", np.full((18, 32), 9, np.uint8)),
            "bad_image_format",
            "depth.png",
            "16-bit",
        ),
        (
            lambda view: (view / "rgb_rawlight.png").write_bytes(b"\x89PNG\r\n\x1a\n broken"),
            "undecodable_image",
            "rgb_rawlight.png",
            "not a readable PNG",
        ),
        (
            lambda view: (view / "semantic.png").write_bytes(b"garbage"),
            "undecodable_image",
            "semantic.png",
            "not a readable PNG",
        ),
        (lambda view: (view / "instance.png").unlink(), "missing_image", "instance.png", "file not found"),
    ],
)
def test_broken_view_is_skipped_and_reported(small, damage, reason, file, detail):
    root, view = small
    damage(view)
    scene, report = _read(root)
    assert [(e.item, e.action, e.reason) for e in report.entries] == [("frame", "skipped", reason)]
    assert report.entries[0].file == str((view / file).relative_to(root)) and detail in report.entries[0].detail
    names = [f.view_name for f in scene.frames()]
    assert len(names) == 2 and f"/perspective/{view.name}" not in " ".join(names)
    assert not any(str(view.relative_to(root)) in path for path in scene.raw_files)


def test_panorama_without_instance_image_is_kept_without_instance_votes(small):
    root, view = small
    panorama = view.parent.parent.parent / "panorama" / "full"
    with_instances, _ = _read(root)
    (panorama / "instance.png").unlink()
    scene, report = _read(root)
    flagged = [
        (e.action, e.reason, e.file) for e in report.entries if e.reason != "no_points"
    ]  # objects only the panorama saw
    assert flagged == [("flagged", "no_instance_image", str((panorama / "instance.png").relative_to(root)))]
    frames = list(scene.frames())
    assert len(frames) == 3 and frames[0].instance is None and frames[1].instance is not None
    assert str((panorama / "instance.png").relative_to(root)) not in scene.raw_files
    assert str((panorama / "depth.png").relative_to(root)) in scene.raw_files
    assert len(scene.points) == len(with_instances.points)
    # Object points seen only by the panorama lose their id; none gains a wrong one.
    same = {tuple(p) for p in with_instances.points.xyz.round(4)}
    assert len(same) == len(scene.points)
    assert set(np.unique(scene.points.instance_id)) <= set(np.unique(with_instances.points.instance_id))


def test_scene_without_usable_views_raises(small):
    root, view = small
    for folder in view.parent.parent.parent.parent.rglob("depth.png"):
        _png(folder, np.zeros((2, 2), np.uint16))
    with pytest.raises(InputError, match="none of the 3 views is usable") as error:
        _read(root)
    assert error.value.path.endswith("scene_00000/2D_rendering")


def test_missing_or_broken_scene_files_raise(small, tmp_path_factory):
    root, _ = small
    scene = root / "Structured3D" / "scene_00000"
    (scene / "bbox_3d.json").write_text('[{"ID": 1, "basis": [[1, 0, 0]], "coeffs": [1, 1, 1], "centroid": [0, 0, 0]}]')
    with pytest.raises(InputError, match="bbox_3d.json: not a list of") as error:
        _read(root)
    assert "basis 3x3" in str(error.value)
    (scene / "bbox_3d.json").unlink()
    with pytest.raises(InputError, match="bbox_3d.json: file not found"):
        _read(root)
    with pytest.raises(InputError, match="scene_00009: scene folder not found"):
        s3d.read_scene(root, "scene_00009", s3d.Options(), SceneReport("scene_00009"))
    empty = tmp_path_factory.mktemp("empty")
    assert s3d.discover_scenes(empty, s3d.Options()) == []
    with pytest.raises(InputError, match="no scene_XXXXX folders") as error:
        s3d.required_files(empty, "scene_00000", s3d.Options())
    assert error.value.path == str(empty)


def test_missing_annotation_and_unknown_room_are_flagged(small):
    root, view = small
    scene_dir = root / "Structured3D" / "scene_00000"
    annotation = json.loads((scene_dir / "annotation_3d.json").read_text())
    annotation["semantics"] = []
    (scene_dir / "annotation_3d.json").write_text(json.dumps(annotation))
    _, report = _read(root)
    assert [(e.action, e.reason, e.count) for e in report.entries] == [("flagged", "unknown_room", 3)]
    (scene_dir / "annotation_3d.json").unlink()
    scene, report = _read(root)
    assert [(e.reason, e.file) for e in report.entries] == [
        ("missing_annotation_3d", "Structured3D/scene_00000/annotation_3d.json")
    ]
    assert "room_types" not in scene.metadata and len(list(scene.frames())) == 3


def test_errata_rooms_and_scenes_are_honoured(tmp_path):
    gt = write_structured3d(
        tmp_path, scenes=2, rooms=2, views_per_room=1, size=(32, 18), panorama_size=(32, 16), errata=True
    )
    ((scene_id, room_id),) = gt.errata_rooms
    scene, report = _read(tmp_path / "Structured3D")  # metadata/ is found next to the Structured3D folder
    errata = [e for e in report.entries if e.reason == "errata"]
    assert [(e.action, e.count, e.file) for e in errata] == [("skipped", 2, f"scene_00000/2D_rendering/{room_id}")]
    assert all(not f.view_name.startswith(str(room_id)) for f in scene.frames()) and len(list(scene.frames())) == 2
    assert room_id not in scene.points.room_id
    assert not any(f"/{room_id}/" in str(p) for p in s3d.required_files(tmp_path, "scene_00000", s3d.Options()))
    report = SceneReport(gt.errata_scenes[0])
    with pytest.raises(SceneSkipped, match=f"errata.txt: {gt.errata_scenes[0]} is listed as an invalid scene"):
        s3d.read_scene(tmp_path, gt.errata_scenes[0], s3d.Options(), report)
    assert [(e.item, e.action, e.reason) for e in report.entries] == [("scene", "skipped", "errata")]


def test_errata_parsing_is_tolerant_and_can_be_given_explicitly(small, tmp_path_factory):
    root, view = small
    room_id = int(view.parent.parent.parent.name)
    errata = tmp_path_factory.mktemp("meta") / "my_errata.txt"
    errata.write_bytes(
        f"# invalid scene\r\nscene_01155\r\n\r\nscene_00000/{room_id}  # trailing comment\r\n"
        "not an entry\r\nscene_00043_room_1518".encode()
    )
    parsed = s3d.read_errata(errata)
    assert parsed.scenes == {"scene_01155"} and parsed.rooms == {("scene_00000", room_id), ("scene_00043", 1518)}
    assert parsed.unparsed_lines == ("not an entry",)
    assert s3d.read_errata(None) == s3d.Errata()
    report = SceneReport("scene_00000")
    with pytest.raises(InputError, match="none of the 3 views is usable") as error:
        s3d.read_scene(root, "scene_00000", s3d.Options(errata=str(errata)), report)
    assert error.value.path.endswith("scene_00000/2D_rendering")
    assert [(e.reason, e.count) for e in report.entries] == [("errata_unparsed_line", 1), ("errata", 3)]
    with pytest.raises(InputError, match="missing.txt: errata file not found"):
        _read(root, s3d.Options(errata=str(errata.parent / "missing.txt")))


# ---------------------------------------------------------------------------------------------- SceneVerse


def _description(item, target, anchors=(), source="sceneverse/ssg_ref_rel2_template"):
    return Description(item, f"text {item}", "referral", source, target, list(anchors), "chair")


@pytest.fixture
def two_rooms(tmp_path):
    gt = write_structured3d(tmp_path, rooms=2, views_per_room=1, size=(32, 18), panorama=False, seed=2)
    return tmp_path, [room.room_id for room in gt.scenes[0].rooms]


def test_sceneverse_join_regroups_rooms_and_flags_unverified_box_indices(two_rooms):
    root, (room_a, room_b) = two_rooms
    report = SceneReport("sceneverse")
    joined = joined_by_scene(
        s3d.sceneverse_join(
            {
                f"scene_00000_{room_a}": [_description("a", 3, [1])],
                f"Structured3D_scene_00000_room_{room_b}": [_description("b", 3), _description("s", None)],
                "scene_00000_4242": [_description("c", 0)],  # no such room folder
                "scene_00077_1": [_description("d", 0)],  # no such scene
                "3RScan_abc": [_description("e", 1)],
            },
            root,
            s3d.Options(),
            report,
        )
    )
    assert list(joined) == ["scene_00000"]
    assert sorted((d.description_id, d.instance_id, d.anchor_instance_ids) for d in joined["scene_00000"]) == [
        ("a", 3, [1]),
        ("b", 3, []),
        ("c", 0, []),
        ("s", None, []),
    ]
    reasons = [(e.action, e.reason, e.count) for e in report.entries]
    assert ("skipped", "unknown_scan_id", 1) in reasons and ("skipped", "unknown_scene", 1) in reasons
    assert ("flagged", "unknown_room", 1) in reasons
    assert sorted(count for action, reason, count in reasons if reason == "unverified_box_index") == [1, 1, 2]
    ambiguous = [e for e in report.entries if e.reason == "ambiguous_box_index"]
    assert len(ambiguous) == 1 and ambiguous[0].file == "scene_00000" and "[3]" in ambiguous[0].detail


def test_sceneverse_join_translates_box_indices_with_a_box_map(two_rooms, tmp_path_factory):
    root, (room_a, _) = two_rooms
    box_map = tmp_path_factory.mktemp("map") / "boxes.json"
    box_map.write_text(json.dumps({f"scene_00000_{room_a}": {"0": 40, "1": 41}}))
    report = SceneReport("sceneverse")
    joined = joined_by_scene(
        s3d.sceneverse_join(
            {f"scene_00000_{room_a}": [_description("a", 0, [1]), _description("b", 2), _description("s", None)]},
            root,
            s3d.Options(sceneverse_box_map=str(box_map)),
            report,
        )
    )
    assert [(d.description_id, d.instance_id, d.anchor_instance_ids) for d in joined["scene_00000"]] == [
        ("a", 40, [41]),
        ("s", None, []),
    ]
    assert [(e.action, e.reason) for e in report.entries] == [("skipped", "unplaced_instance")]
    assert "[2]" in report.entries[0].detail
    box_map.write_text("[1, 2]")
    with pytest.raises(InputError, match="boxes.json: not a {scan_id"):
        joined_by_scene(s3d.sceneverse_join({}, root, s3d.Options(sceneverse_box_map=str(box_map)), report))
    with pytest.raises(InputError, match="nope.json: file not found"):
        joined_by_scene(
            s3d.sceneverse_join({}, root, s3d.Options(sceneverse_box_map=str(box_map.parent / "nope.json")), report)
        )
