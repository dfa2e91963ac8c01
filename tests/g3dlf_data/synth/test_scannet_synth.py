"""The synthetic ScanNet release, parsed back with independent byte-level code (struct, zlib, cv2, json),
and the room / renderer / trajectory it is generated from."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from g3dlf_data.scan.geometry import backproject_depth, transform_points
from g3dlf_data.scan.labels import NYU40_PALETTE
from g3dlf_data.scan.scene import Intrinsics
from g3dlf_data.synth.room import CATALOGUE, NO_OBJECT, SCENE_TYPES, RoomRenderer, generate_room, scan_trajectory
from g3dlf_data.synth.scannet import write_scannet_release

FRAMES = 6
INVALID = (0, 3)
COLOR_SIZE, DEPTH_SIZE = (80, 60), (64, 48)
TXT_KEYS = {
    "axisAlignment",
    "colorHeight",
    "colorWidth",
    "depthHeight",
    "depthWidth",
    "fx_color",
    "fx_depth",
    "fy_color",
    "fy_depth",
    "mx_color",
    "mx_depth",
    "my_color",
    "my_depth",
    "numColorFrames",
    "numDepthFrames",
    "numIMUmeasurements",
    "sceneType",
}


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return write_scannet_release(
        tmp_path_factory.mktemp("scannet"),
        scenes=3,
        val_scenes=1,
        test_scenes=1,
        frames=FRAMES,
        color_size=COLOR_SIZE,
        depth_size=DEPTH_SIZE,
        seed=7,
        invalid_pose_frames=INVALID,
        imu_records=3,
    )


def scene_file(scene, suffix: str) -> Path:
    return scene.scene_dir / f"{scene.scene_id}{suffix}"


def read_sens(path: Path) -> dict:
    """Parse a .sens v4 file with struct only (docs/dataset-formats.md §1.2)."""
    data = path.read_bytes()
    version, name_length = struct.unpack_from("<IQ", data, 0)
    offset = 12 + name_length
    matrices = np.frombuffer(data, "<f4", 64, offset).reshape(4, 4, 4)
    offset += 256
    color_comp, depth_comp, cw, ch, dw, dh, shift, count = struct.unpack_from("<iiIIIIfQ", data, offset)
    assert offset == 268 + name_length
    offset += 36
    frames = []
    for _ in range(count):
        pose = np.frombuffer(data, "<f4", 16, offset).reshape(4, 4)
        t_color, t_depth, color_bytes, depth_bytes = struct.unpack_from("<QQQQ", data, offset + 64)
        offset += 96
        color = data[offset : offset + color_bytes]
        depth = data[offset + color_bytes : offset + color_bytes + depth_bytes]
        offset += color_bytes + depth_bytes
        frames.append({"pose": pose, "t_color": t_color, "t_depth": t_depth, "color": color, "depth": depth})
    (num_imu,) = struct.unpack_from("<Q", data, offset)
    imu = data[offset + 8 :]
    return {
        "version": version,
        "name": data[12 : 12 + name_length],
        "matrices": matrices,
        "compression": (color_comp, depth_comp),
        "sizes": (cw, ch, dw, dh),
        "depth_shift": shift,
        "frames": frames,
        "num_imu": num_imu,
        "imu": imu,
    }


def read_txt(path: Path) -> list[tuple[str, str]]:
    return [tuple(line.split(" = ", 1)) for line in path.read_text().splitlines()]


def read_ply(path: Path) -> tuple[list[str], bytes]:
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:end].decode("ascii").splitlines(), data[end:]


def intrinsics_of(matrix: np.ndarray, width: int, height: int) -> Intrinsics:
    return Intrinsics(width, height, float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]), float(matrix[1, 2]))


# ------------------------------------------------------------------------------------------------ .sens


def test_sens_header_frames_and_imu(release):
    for scene in release.scenes:
        sens = read_sens(scene_file(scene, ".sens"))
        assert sens["version"] == 4 and sens["name"] == b"StructureSensor"
        assert (
            sens["compression"] == (2, 1)
            and sens["sizes"] == (*COLOR_SIZE, *DEPTH_SIZE)
            and sens["depth_shift"] == 1000.0
        )
        color_k, color_ext, depth_k, depth_ext = sens["matrices"]
        np.testing.assert_array_equal(color_ext, np.eye(4))
        np.testing.assert_array_equal(depth_ext, np.eye(4))
        # ScanNet's principal points (647.75, 483.75) and (319.5, 239.5) scaled to the asked sizes
        np.testing.assert_allclose(color_k[:2, 2], [647.75 * 80 / 1296, 483.75 * 60 / 968], rtol=1e-6)
        np.testing.assert_allclose(depth_k[:2, 2], [319.5 * 64 / 640, 239.5 * 48 / 480], rtol=1e-6)
        assert 0.99 * 571.6 * 0.1 < depth_k[0, 0] < 1.01 * 571.7 * 0.1
        np.testing.assert_array_equal(depth_k[2:], np.eye(4)[2:])

        frames = sens["frames"]
        assert len(frames) == FRAMES
        invalid = [i for i, f in enumerate(frames) if np.isneginf(f["pose"]).all()]
        assert tuple(invalid) == INVALID == scene.invalid_pose_frames
        for i, frame in enumerate(frames):
            assert frame["color"][:2] == b"\xff\xd8" and frame["color"][-2:] == b"\xff\xd9"
            assert frame["depth"][:2] == b"\x78\x5e"
            assert len(zlib.decompress(frame["depth"])) == 64 * 48 * 2
            assert cv2.imdecode(np.frombuffer(frame["color"], np.uint8), cv2.IMREAD_COLOR).shape == (60, 80, 3)
            if i not in INVALID:
                rotation = frame["pose"][:3, :3].astype(np.float64)
                np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)
                np.testing.assert_allclose(frame["pose"][3], [0, 0, 0, 1])
        stamps = np.array([f["t_color"] for f in frames])
        assert (np.diff(stamps) == 33_333).all() and all(f["t_depth"] >= f["t_color"] for f in frames)
        assert sens["num_imu"] == 3 and len(sens["imu"]) == 3 * 128  # the file ends right after the IMU records
        imu = np.frombuffer(sens["imu"], dtype=[("values", "<f8", (15,)), ("timestamp", "<u8")])
        assert np.isfinite(imu["values"]).all() and (np.diff(imu["timestamp"].astype(np.int64)) >= 0).all()


def test_sens_poses_are_raw_frame_and_depth_lands_on_the_labelled_object(release):
    """Back-project stored depth through the stored raw pose and the txt's axisAlignment: every pixel must
    land on the object the id image (rendered from that same aligned pose) names."""
    for scene in release.scenes[:2]:
        sens = read_sens(scene_file(scene, ".sens"))
        alignment = np.array(
            dict(read_txt(scene_file(scene, ".txt")))["axisAlignment"].split(), dtype=np.float64
        ).reshape(4, 4)
        depth_k = intrinsics_of(sens["matrices"][2], *DEPTH_SIZE)
        renderer = RoomRenderer(scene.room)
        checked = 0
        for i, frame in enumerate(sens["frames"]):
            if i in INVALID:
                continue
            aligned_pose = alignment @ frame["pose"].astype(np.float64)
            np.testing.assert_allclose(aligned_pose, scene.aligned_poses[i], atol=1e-5)
            depth_m = np.frombuffer(zlib.decompress(frame["depth"]), "<u2").reshape(48, 64) / 1000.0
            object_id = renderer.render(depth_k, aligned_pose).object_id
            assert ((depth_m > 0) == (object_id != NO_OBJECT)).all()
            points, pixels = backproject_depth(depth_m, depth_k, aligned_pose)
            ids = object_id.reshape(-1)[pixels]
            for index in np.unique(ids):
                assert scene.room.objects[index].distance(points[ids == index]).max() < 0.01
            checked += len(pixels)
        assert checked > 1000


def test_colour_frames_are_the_rendered_views(release):
    scene = release.scenes[0]
    sens = read_sens(scene_file(scene, ".sens"))
    color_k = intrinsics_of(sens["matrices"][0], *COLOR_SIZE)
    renderer = RoomRenderer(scene.room)
    for i in (1, 4):
        decoded = cv2.imdecode(np.frombuffer(sens["frames"][i]["color"], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        rendered = renderer.render(color_k, scene.aligned_poses[i]).rgb
        assert np.abs(decoded.astype(int) - rendered).mean() < 6
        assert decoded.std() > 10  # textured, not flat colour


def test_distinct_views_cycle_payloads_and_imu_count_may_be_zero(tmp_path):
    small = write_scannet_release(
        tmp_path,
        scenes=1,
        frames=5,
        color_size=(32, 24),
        depth_size=(16, 12),
        distinct_views=2,
        imu_records=0,
        invalid_pose_frames=(4,),
    )
    scene = small.scenes[0]
    assert scene.split == "train" and small.scans_test_dir is None
    sens = read_sens(scene_file(scene, ".sens"))
    frames = sens["frames"]
    assert [f["color"] for f in frames[::2]] == [frames[0]["color"]] * 3 and frames[1]["depth"] == frames[3]["depth"]
    assert frames[0]["color"] != frames[1]["color"]
    assert not np.allclose(frames[0]["pose"], frames[2]["pose"]) and np.isneginf(frames[4]["pose"]).all()
    assert sens["num_imu"] == 0 and sens["imu"] == b""
    assert dict(read_txt(scene_file(scene, ".txt")))["numIMUmeasurements"] == "0"


def test_real_size_scene_weighs_what_scannet_does(tmp_path):
    """A ScanNet-sized mesh (80-150k vertices, 60-70 instances, a room-scale floor plan) and sensor-size frames
    of ~660 KB whose colour and depth carry sensor noise over the clean render."""
    real = write_scannet_release(tmp_path, scenes=1, frames=2, distinct_views=1, imu_records=0, real_size=True, seed=1)
    scene = real.scenes[0]
    assert 80_000 <= len(scene.room.vertices) <= 150_000 and 60 <= len(scene.objects) <= 70
    assert max(scene.room.width, scene.room.depth) > 4.0
    sens = read_sens(scene_file(scene, ".sens"))
    assert sens["sizes"] == (1296, 968, 640, 480)
    frame = sens["frames"][0]
    assert 550_000 < len(frame["color"]) + len(frame["depth"]) < 800_000
    rendered = RoomRenderer(scene.room)
    decoded = cv2.imdecode(np.frombuffer(frame["color"], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1].astype(int)
    grain = decoded - rendered.render(scene.color_intrinsics, scene.aligned_poses[0]).rgb
    assert abs(grain.mean()) < 1.0 and 3.0 < grain.std() < 7.0  # zero-mean grain of ~5 levels
    depth_mm = np.frombuffer(zlib.decompress(frame["depth"]), "<u2").reshape(480, 640).astype(int)
    clean_mm = np.rint(rendered.render(scene.depth_intrinsics, scene.aligned_poses[0]).depth * 1000).astype(int)
    hit = clean_mm > 0
    assert np.array_equal(depth_mm > 0, hit)
    error = (depth_mm - clean_mm)[hit]
    expected = 0.8 * (clean_mm[hit] / 1000.0) ** 2  # sigma in mm: 0.0008 m per m^2 of range
    assert abs(error.mean()) < 0.2 and 0.8 < error.std() / np.sqrt(np.mean(expected**2 + 1 / 12)) < 1.2


def test_bad_options_are_named(tmp_path):
    with pytest.raises(ValueError, match=r"invalid_pose_frames within \[0, 4\).*invalid_pose_frames=\(9,\)"):
        write_scannet_release(tmp_path, scenes=1, frames=4, invalid_pose_frames=(9,))
    for bad, named in (
        ({"scenes": 0}, "scenes=0"),
        ({"scenes": 2, "val_scenes": 3}, "val_scenes=3"),
        ({"distinct_views": 0}, "distinct_views=0"),
    ):
        with pytest.raises(ValueError, match=f"need scenes >= 1.*{named}"):
            write_scannet_release(tmp_path, frames=4, **bad)
    assert not any(tmp_path.iterdir())  # nothing written before the options were checked


# ------------------------------------------------------------------------------------------------ txt, meshes


def test_scene_txt(release):
    for index, scene in enumerate(release.scenes):
        lines = read_txt(scene_file(scene, ".txt"))
        keys = [key for key, _ in lines]
        assert keys == sorted(keys)
        info = dict(lines)
        expected = (TXT_KEYS - {"axisAlignment"} if scene.split == "test" else TXT_KEYS) | (
            {"colorToDepthExtrinsics"} if index % 2 == 0 else set()
        )
        assert set(info) == expected
        assert info["numColorFrames"] == info["numDepthFrames"] == str(FRAMES) and info["numIMUmeasurements"] == "3"
        assert (info["colorWidth"], info["colorHeight"], info["depthWidth"], info["depthHeight"]) == (
            "80",
            "60",
            "64",
            "48",
        )
        assert info["sceneType"] == scene.room.scene_type and info["sceneType"] in SCENE_TYPES
        sens = read_sens(scene_file(scene, ".sens"))
        assert float(info["fx_depth"]) == pytest.approx(float(sens["matrices"][2][0, 0]), abs=1e-5)
        if scene.split != "test":
            alignment = np.array(info["axisAlignment"].split(), dtype=np.float64).reshape(4, 4)
            np.testing.assert_array_equal(alignment, scene.axis_alignment)
            yaw = np.degrees(np.arctan2(alignment[1, 0], alignment[0, 0])) % 90
            assert 5 < yaw < 85 and np.linalg.norm(alignment[:2, 3]) > 1.0  # a real rotation and shift
            np.testing.assert_allclose(alignment[2, :3], [0, 0, 1], atol=1e-6)


def test_test_scenes_hold_only_sens_txt_and_mesh(release):
    test = [s for s in release.scenes if s.split == "test"]
    assert len(test) == 1 and test[0].scene_dir.parent == release.scans_test_dir
    assert sorted(p.name.removeprefix(test[0].scene_id) for p in test[0].scene_dir.iterdir()) == [
        ".sens",
        ".txt",
        "_vh_clean_2.ply",
    ]


def vertex_header(extra: list[str]) -> list[str]:
    return [
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property uchar alpha",
        *extra,
    ]


def test_ply_headers_layout_and_raw_frame(release):
    scene = release.scenes[0]
    n, f = len(scene.room.vertices), len(scene.room.triangles)
    header, body = read_ply(scene_file(scene, "_vh_clean_2.ply"))
    assert header == [
        "ply",
        "format binary_little_endian 1.0",
        "comment VCGLIB generated",
        f"element vertex {n}",
        *vertex_header([]),
        f"element face {f}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    assert len(body) == n * 16 + f * 13
    vertices = np.frombuffer(body, [("xyz", "<f4", 3), ("rgba", "u1", 4)], n)
    faces = np.frombuffer(body, [("count", "u1"), ("index", "<i4", 3)], f, n * 16)
    assert (faces["count"] == 3).all() and faces["index"].min() == 0 and faces["index"].max() < n
    assert (vertices["rgba"][:, 3] == 255).all()
    np.testing.assert_array_equal(vertices["rgba"][:, :3], scene.room.colors)

    aligned = transform_points(scene.axis_alignment, vertices["xyz"].astype(np.float64))
    np.testing.assert_allclose(aligned, scene.room.vertices, atol=2e-5)
    assert np.abs(vertices["xyz"].astype(np.float64) - scene.room.vertices).max() > 0.5  # stored raw, not aligned
    floor = scene.room.vertex_object == 0
    np.testing.assert_allclose(aligned[floor, 2], 0.0, atol=2e-5)

    header, body = read_ply(scene_file(scene, "_vh_clean_2.labels.ply"))
    assert header == [
        "ply",
        "format binary_little_endian 1.0",
        "comment MLIB generated",
        f"element vertex {n}",
        *vertex_header(["property ushort label"]),
        f"element face {f}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    assert len(body) == n * 18 + f * 13
    labelled = np.frombuffer(body, [("xyz", "<f4", 3), ("rgba", "u1", 4), ("label", "<u2")], n)
    np.testing.assert_array_equal(labelled["xyz"], vertices["xyz"])
    np.testing.assert_array_equal(labelled["rgba"][:, :3], NYU40_PALETTE[labelled["label"]])
    assert set(np.unique(labelled["label"])) >= {0, 1, 2}  # unlabelled, wall, floor
    assert (
        NYU40_PALETTE.shape == (41, 3)
        and tuple(NYU40_PALETTE[5]) == (188, 189, 34)
        and tuple(NYU40_PALETTE[40]) == (100, 85, 144)
    )


# ------------------------------------------------------------------------------------------------ segs, aggregation,
# tsv, splits


def test_segs_are_root_vertex_ids(release):
    scene = release.scenes[1]
    segs = json.loads(scene_file(scene, "_vh_clean_2.0.010000.segs.json").read_text())
    assert segs["sceneId"] == f"{scene.scene_id}_vh_clean_2"
    assert (
        segs["params"]
        and all(isinstance(v, str) for v in segs["params"].values())
        and segs["params"]["kThresh"] == "0.01"
    )
    seg = np.array(segs["segIndices"])
    assert len(seg) == len(scene.room.vertices)
    roots = np.unique(seg)
    np.testing.assert_array_equal(seg[roots], roots)  # each root is a vertex of its own segment
    assert 50 < len(roots) < len(seg) // 10 and roots[-1] > len(roots) and not (roots == np.arange(len(roots))).all()
    for root in roots[:50]:  # a segment never spans two objects
        assert len(np.unique(scene.room.vertex_object[seg == root])) == 1


def test_aggregation(release):
    scene = release.scenes[0]
    agg = json.loads(scene_file(scene, ".aggregation.json").read_text())
    assert agg["sceneId"] == f"scannet.{scene.scene_id}" and agg["appId"] == "Aggregator.v2"
    assert agg["segmentsFile"] == f"scannet.{scene.scene_id}_vh_clean_2.0.010000.segs.json"
    seg = np.array(json.loads(scene_file(scene, "_vh_clean_2.0.010000.segs.json").read_text())["segIndices"])
    groups = agg["segGroups"]
    assert [(g["id"], g["objectId"]) for g in groups] == [(i, i) for i in range(len(groups))]
    assert [g["label"] for g in groups] == [o.label for o in scene.objects]
    assert {"floor", "wall", "door"} <= {g["label"] for g in groups}
    instance = np.full(len(seg), -1)
    for group in groups:
        assert set(group["segments"]) <= set(seg.tolist())
        instance[np.isin(seg, group["segments"])] = group["objectId"]
    np.testing.assert_array_equal(instance, scene.room.vertex_instance())
    assert (instance == -1).sum() > 20  # the clutter nobody labelled
    raw_categories = {line.split("\t")[1] for line in release.label_tsv.read_text().splitlines()[1:]}
    assert {g["label"] for g in groups} <= raw_categories


def test_label_tsv(release):
    data = release.label_tsv.read_bytes()
    assert data.endswith(b"\r\n") and data.count(b"\n") == data.count(b"\r\n")
    rows = [line.split("\t") for line in data.decode().split("\r\n")[:-1]]
    assert rows[0] == [
        "id",
        "raw_category",
        "category",
        "count",
        "nyu40id",
        "eigen13id",
        "nyuClass",
        "nyu40class",
        "eigen13class",
        "ModelNet40",
        "ModelNet10",
        "ShapeNetCore55",
        "synsetoffset",
        "wnsynsetid",
        "wnsynsetkey",
        "mpcat40",
        "mpcat40index",
    ]
    assert all(len(row) == 17 for row in rows)
    assert any("" in row for row in rows[1:])
    assert all(1 <= int(row[4]) <= 40 for row in rows[1:]) and len({row[0] for row in rows[1:]}) == len(rows) - 1
    assert set(CATALOGUE) | {"wall", "floor"} < {row[1] for row in rows[1:]}  # every category a room can hold, and more
    by_raw = {row[1]: row for row in rows[1:]}
    assert by_raw["couch"][7] == "sofa" and by_raw["coffee table"][4] == "7"


def test_split_files(release):
    for split in ("train", "val", "test"):
        data = (release.split_dir / f"scannetv2_{split}.txt").read_bytes()
        assert data.endswith(b"\n") and b"\r" not in data
        ids = data.decode().splitlines()
        assert sorted(ids) == sorted(s.scene_id for s in release.scenes if s.split == split)
    train = (release.split_dir / "scannetv2_train.txt").read_text().splitlines()
    assert len(train) == 2 and train != sorted(train)


# ------------------------------------------------------------------------------------------------ ScanRefer, SceneVerse


def test_scanrefer(release):
    records = json.loads(release.scanrefer_file.read_text())
    truth = {s.scene_id: s for s in release.scenes}
    assert records and all(isinstance(v, str) for r in records for k, v in r.items() if k != "token")
    assert all(isinstance(t, str) for r in records for t in r["token"])
    assert set(records[0]) == {"scene_id", "object_id", "object_name", "ann_id", "description", "token"}
    per_object: dict[tuple[str, str], list[str]] = {}
    for record in records:
        scene = truth[record["scene_id"]]
        obj = scene.objects[int(record["object_id"])]
        assert record["object_name"] == obj.label.replace(" ", "_") and obj.label not in ("wall", "floor")
        assert obj.label in record["description"] and record["token"][:2] == record["description"].split()[:2]
        per_object.setdefault((record["scene_id"], record["object_id"]), []).append(record["ann_id"])
        if " on top of the " in record["description"]:
            anchor = record["description"].split(" on top of the ")[1].rstrip(".")
            assert any(o.label == anchor and abs(o.aabb[1, 2] - obj.aabb[0, 2]) < 0.03 for o in scene.objects)
    assert all(ann == ["0", "1"] for ann in per_object.values())
    assert any("_" in r["object_name"] for r in records) or not any(
        " " in o.label for s in release.scenes for o in s.objects
    )
    for split in ("train", "val"):
        part = json.loads((release.scanrefer_file.parent / f"ScanRefer_filtered_{split}.json").read_text())
        assert part and {r["scene_id"] for r in part} == {s.scene_id for s in release.scenes if s.split == split}
    assert len(records) == sum(
        len(json.loads((release.scanrefer_file.parent / f"ScanRefer_filtered_{s}.json").read_text()))
        for s in ("train", "val")
    )


NR3D_COLUMNS = [
    "assignmentid",
    "stimulus_id",
    "utterance",
    "correct_guess",
    "speaker_id",
    "listener_id",
    "scan_id",
    "instance_type",
    "target_id",
    "tokens",
    "dataset",
    "mentions_target_class",
    "uses_object_lang",
    "uses_spatial_lang",
    "uses_color_lang",
    "uses_shape_lang",
]
SR3D_COLUMNS = [
    "scan_id",
    "target_id",
    "distractor_ids",
    "utterance",
    "stimulus_id",
    "coarse_reference_type",
    "reference_type",
    "instance_type",
    "anchors_types",
    "anchor_ids",
    "tokens",
    "dataset",
    "mentions_target_class",
    "correct_guess",
]


def test_referit3d_csvs_have_the_released_columns_and_literal_lists(release):
    import ast
    import csv

    nr3d_path, sr3d_path = release.referit3d_files
    assert (nr3d_path.name, sr3d_path.name) == ("nr3d.csv", "sr3d.csv")
    truth = {s.scene_id: s for s in release.scenes}
    with open(nr3d_path, newline="") as f:
        assert next(csv.reader(f)) == NR3D_COLUMNS  # the release's column order (dataset-formats §5.2)
    with open(sr3d_path, newline="") as f:
        assert next(csv.reader(f)) == SR3D_COLUMNS
    nr3d, sr3d = (list(csv.DictReader(open(p, newline=""))) for p in release.referit3d_files)
    assert (
        nr3d
        and len(nr3d) == len(sr3d)
        and {r["dataset"] for r in nr3d} == {"nr3d"}
        and {r["dataset"] for r in sr3d} == {"sr3d"}
    )
    for row in nr3d + sr3d:
        scene = truth[row["scan_id"]]
        target = scene.objects[int(row["target_id"])]
        assert row["instance_type"] == target.label and target.label in row["utterance"]
        assert ast.literal_eval(row["tokens"])[:2] == row["utterance"].split()[:2]
        same = [o.object_id for o in scene.objects if o.label == target.label]
        head = f"{row['scan_id']}-{target.label.replace(' ', '_')}-{len(same)}-{target.object_id}"
        assert row["stimulus_id"].startswith(head)
    for row in sr3d:
        anchors = ast.literal_eval(row["anchor_ids"])
        scene = truth[row["scan_id"]]
        assert isinstance(anchors, list) and ast.literal_eval(row["anchors_types"]) == [scene.objects[anchors[0]].label]
        assert scene.objects[anchors[0]].label in row["utterance"]
        assert all(scene.objects[d].label == row["instance_type"] for d in ast.literal_eval(row["distractor_ids"]))


def load_numpy_pth(path: Path):
    """torch.load restricted to numpy's array/dtype globals (never weights_only=False on a .pth)."""
    allowed = [np._core.multiarray._reconstruct, np.ndarray, np.dtype, np.dtypes.Float64DType, np.dtypes.Int64DType]
    with torch.serialization.safe_globals(allowed):
        return torch.load(path, weights_only=True)


def test_sceneverse_scannet(release):
    root = release.sceneverse_root
    assert root == release.root / "SceneVerse" / "ScanNet"
    scene = release.scenes[0]
    xyz, rgb, sem, instance = load_numpy_pth(root / "scan_data" / "pcd_with_global_alignment" / f"{scene.scene_id}.pth")
    assert (xyz.dtype, rgb.dtype, sem.dtype, instance.dtype) == (np.float64, np.float64, np.int64, np.int64)
    np.testing.assert_allclose(xyz, scene.room.vertices, atol=2e-5)  # axis-aligned
    np.testing.assert_array_equal(rgb, scene.room.colors)
    labels_body = read_ply(scene_file(scene, "_vh_clean_2.labels.ply"))[1]
    np.testing.assert_array_equal(
        sem, np.frombuffer(labels_body, [("xyz", "<f4", 3), ("rgba", "u1", 4), ("label", "<u2")], len(xyz))["label"]
    )
    expected = scene.room.vertex_instance()
    np.testing.assert_array_equal(instance, np.where(expected < 0, -100, expected))
    assert (instance == -100).any()
    id_to_label = load_numpy_pth(root / "scan_data" / "instance_id_to_label" / f"{scene.scene_id}.pth")
    assert id_to_label == {o.object_id: o.label for o in scene.objects}

    refer = root / "annotations" / "refer"
    rel2 = json.loads((refer / "ssg_ref_rel2_template.json").read_text())
    captions = json.loads((refer / "ssg_obj_caption_gpt.json").read_text())
    assert rel2 and all(isinstance(r["target_id"], int) and isinstance(r["anchor_ids"], list) for r in rel2)
    assert captions and all(isinstance(r["target_id"], str) for r in captions)
    keys = {"item_id", "scan_id", "target_id", "instance_type", "utterance"}
    assert all(keys <= set(r) for r in rel2 + captions)
    truth = {s.scene_id: s for s in release.scenes}
    for record in rel2 + captions:
        target = truth[record["scan_id"]].objects[int(record["target_id"])]
        assert record["instance_type"] == target.label and target.label in record["utterance"]
    assert {r["scan_id"] for r in rel2} == {s.scene_id for s in release.scenes if s.split != "test"}
    caps = json.loads((refer / "scene_cap.json").read_text())
    assert [c["scene_id"] for c in caps] == [s.scene_id for s in release.scenes if s.split != "test"]
    assert all(c["answers"] and all(isinstance(a, str) for a in c["answers"]) for c in caps)
    train_split = (root / "annotations" / "splits" / "scannetv2_train.txt").read_text()
    assert not train_split.endswith("\n") and sorted(train_split.split("\n")) == sorted(
        s.scene_id for s in release.scenes if s.split == "train"
    )


# ------------------------------------------------------------------------------------------------ room, renderer,
# trajectory


def test_rooms_are_deterministic_dense_and_hold_stacked_and_unannotated_geometry():
    first, again = generate_room(np.random.default_rng(11)), generate_room(np.random.default_rng(11))
    np.testing.assert_array_equal(first.vertices, again.vertices)
    np.testing.assert_array_equal(first.colors, again.colors)
    for scene_type in SCENE_TYPES:
        room = generate_room(np.random.default_rng(3), scene_type=scene_type)
        labels = [o.label for o in room.objects]
        assert labels[:5] == ["floor", "wall", "wall", "wall", "wall"] and room.scene_type == scene_type
        annotated = [o.annotated for o in room.objects]
        assert annotated == sorted(annotated, reverse=True) and not annotated[-1]  # annotated first, clutter last
        assert 5_000 < len(room.vertices) < 20_000
        assert min(np.bincount(room.vertex_object)) >= 40  # every object is finely tessellated
        stacked = [o for o in room.objects if o.rests_on is not None]
        assert stacked and all(abs(o.center[2] - o.size[2] / 2 - room.objects[o.rests_on].top) < 1e-9 for o in stacked)
        assert {
            o.yaw % (np.pi / 2)
            for o in room.objects
            if o.label in ("chair", "table", "office chair", "trash can", "clutter")
        } - {0.0}
        assert len(np.unique(room.colors, axis=0)) > 500  # per-vertex texture, not flat colour


def test_renderer_depth_colour_and_ids():
    room = generate_room(np.random.default_rng(5), scene_type="Office")
    pose = scan_trajectory(room, 8, np.random.default_rng(5))[2]
    intrinsics = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    view = RoomRenderer(room).render(intrinsics, pose)
    assert view.rgb.shape == (48, 64, 3) and view.rgb.dtype == np.uint8
    assert view.depth.dtype == np.float32 and view.object_id.dtype == np.int32
    hit = view.object_id != NO_OBJECT
    assert hit.mean() > 0.9 and ((view.depth > 0) == hit).all() and (view.rgb[~hit] == 0).all()
    points, pixels = backproject_depth(view.depth, intrinsics, pose)
    ids = view.object_id.reshape(-1)[pixels]
    for index in np.unique(ids):
        assert room.objects[index].distance(points[ids == index]).max() < 1e-4
    # the centre pixel's colour is a blend of its object's vertex colours
    obj = view.object_id[24, 32]
    near = room.colors[room.vertex_object == obj][
        np.argsort(
            np.linalg.norm(room.vertices[room.vertex_object == obj] - points[pixels == 24 * 64 + 32][0], axis=1)
        )[:3]
    ]
    assert np.all(view.rgb[24, 32] >= near.min(0) - 1) and np.all(view.rgb[24, 32] <= near.max(0) + 1)


def test_trajectory_is_smooth_and_stays_in_free_space():
    room = generate_room(np.random.default_rng(2))
    poses = scan_trajectory(room, 40, np.random.default_rng(2))
    rotations, positions = poses[:, :3, :3], poses[:, :3, 3]
    np.testing.assert_allclose(
        rotations @ rotations.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-9
    )
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0)
    assert (positions[:, 2] > 1.1).all() and (positions[:, 2] < 1.7).all()
    assert (np.abs(positions[:, :2]) <= np.array([room.width, room.depth]) / 2 - 0.3 + 1e-9).all()
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert steps.max() < 0.6 and steps.mean() > 0.02
    forward = rotations[:, :, 2]
    assert (np.abs(forward[:, 2]) < 0.85).all() and np.degrees(
        np.arccos(np.clip((forward[1:] * forward[:-1]).sum(1), -1, 1))
    ).max() < 45
    assert np.ptp(np.arctan2(forward[:, 1], forward[:, 0])) > 1.0  # looks around, not at one spot
    assert (rotations[:, 2, 1] < 0).all()  # image y (down) points down in the world: upright camera
    for obj in room.objects[5:]:
        assert obj.distance(positions).min() > 0.1
