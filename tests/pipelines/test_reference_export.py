"""export-reference: the reference trainer's layout, read back with independent code (cv2, numpy, torch)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.errors import DatasetError
from g3dlf_data.scan.imaging import decode_color, decode_depth
from g3dlf_data.scan.safe_load import load_pth
from g3dlf_data.synth.scannet import write_scannet_release
from g3dlf_data.synth.structured3d import write_structured3d
from pipelines import reference_export as er
from pipelines.ingest_driver import LanguageInputs, ingest

EVERY = 2
SIZE = (32, 24)  # colour 96x72 -> 3x3 blocks, depth 64x48 -> 2x2 blocks
SCENES = ("scene0000_00", "scene0001_00")


@pytest.fixture(scope="module")
def scannet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    release = write_scannet_release(tmp / "raw", scenes=2, frames=12, color_size=(96, 72), depth_size=(64, 48))
    dataset = tmp / "ds"
    ingest(
        "scannet",
        release.root,
        dataset,
        language=LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent),
        progress=False,
    )
    out = tmp / "out"
    result = er.export_reference(dataset, out, every=EVERY, size=SIZE, progress=False)
    return release, dataset, out, result


def _frames_dir(out: Path, scene_id: str) -> Path:
    return out / "ScanNet" / "scannet_train_images" / "frames_square" / scene_id


def test_frames_written_are_the_valid_multiples_of_every(scannet):
    release, _, out, result = scannet
    for truth in release.scenes:
        expected = [k for k in range(0, 12, EVERY) if k not in truth.invalid_pose_frames]
        for sub, suffix in (("color", ".jpg"), ("depth", ".png"), ("pose", ".txt")):
            names = sorted(int(p.stem) for p in (_frames_dir(out, truth.scene_id) / sub).iterdir())
            assert names == expected, (sub, names)
            assert all(p.suffix == suffix for p in (_frames_dir(out, truth.scene_id) / sub).iterdir())
    scene = next(s for s in result.scenes if s.scene_id == SCENES[0])
    assert scene.frames_written == 5
    reasons = {(e.action, e.reason): e for e in scene.entries}
    assert reasons[("skipped", "invalid_pose")].count == 1 and "[4]" in reasons[("skipped", "invalid_pose")].detail
    gap = reasons[("flagged", "reference_gap")]  # frame 4 is missing, so the reference stops there
    assert gap.count == 3 and "k = 4" in gap.detail


def test_pixels_match_our_frames_resized(scannet):
    _, dataset, out, _ = scannet
    reader = DatasetReader(dataset)
    payload = reader.read_frames(SCENES[0], [0, 6], ("color", "depth"))
    for k in (0, 6):
        color = cv2.imread(str(_frames_dir(out, SCENES[0]) / "color" / f"{k}.jpg"), cv2.IMREAD_COLOR)[:, :, ::-1]
        depth = cv2.imread(str(_frames_dir(out, SCENES[0]) / "depth" / f"{k}.png"), cv2.IMREAD_UNCHANGED)
        ours_color = decode_color(payload[k]["color"]).astype(np.float64)
        block_mean = ours_color.reshape(24, 3, 32, 3, 3).mean(axis=(1, 3))
        assert color.shape == (24, 32, 3) and np.abs(color - block_mean).mean() < 3.0
        ours_depth = decode_depth(payload[k]["depth"], "zlib_u16le", 64, 48)
        assert depth.dtype == np.uint16 and depth.shape == (24, 32)
        np.testing.assert_array_equal(depth, ours_depth[1::2, 1::2])  # the pixel under each output centre
        assert depth.max() > 500  # millimetres, not metres


def test_poses_are_raw_frame_and_align_matrix_maps_them_back(scannet):
    release, dataset, out, _ = scannet
    align = json.loads((out / "ScanNet" / "scannet_align_matrix.json").read_text())
    assert sorted(align) == list(SCENES)
    reader = DatasetReader(dataset)
    for truth in release.scenes:
        matrix = np.array(align[truth.scene_id])
        np.testing.assert_allclose(matrix, truth.axis_alignment, atol=1e-6)
        np.testing.assert_allclose(matrix, reader.scene(truth.scene_id)["raw_to_world"], atol=1e-12)
        for k in (0, 2, 10):
            raw_pose = np.loadtxt(_frames_dir(out, truth.scene_id) / "pose" / f"{k}.txt")
            assert raw_pose.shape == (4, 4)
            np.testing.assert_allclose(matrix @ raw_pose, truth.aligned_poses[k], atol=2e-5)
            assert not np.allclose(raw_pose, truth.aligned_poses[k], atol=1e-3)  # really the raw frame


def test_reference_conventions_put_frame_points_on_the_scene(scannet):
    """Back-project an exported depth the reference's way (intrinsic_depth / 2, raw pose, then align):
    the points must land on the SceneVerse-layout point cloud."""
    from scipy.spatial import cKDTree

    release, _, out, _ = scannet
    truth = release.scenes[1]
    folder = _frames_dir(out, truth.scene_id)
    intrinsic = np.loadtxt(folder / "intrinsic_depth.txt")
    fx, fy, cx, cy = intrinsic[0, 0] / 2, intrinsic[1, 1] / 2, intrinsic[0, 2] / 2, intrinsic[1, 2] / 2
    expected = truth.depth_intrinsics
    np.testing.assert_allclose([fx, fy], [expected.fx * 0.5, expected.fy * 0.5], rtol=1e-6)
    np.testing.assert_allclose([cx, cy], [(expected.cx + 0.5) * 0.5 - 0.5, (expected.cy + 0.5) * 0.5 - 0.5], atol=1e-5)
    xyz = load_pth(
        out / "SceneVerse" / "ScanNet" / "scan_data" / "pcd_with_global_alignment" / f"{truth.scene_id}.pth"
    )[0]
    tree = cKDTree(xyz)
    align = np.array(json.loads((out / "ScanNet" / "scannet_align_matrix.json").read_text())[truth.scene_id])
    for k in (0, 8):
        depth = cv2.imread(str(folder / "depth" / f"{k}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        v, u = np.nonzero(depth)
        z = depth[v, u]
        camera = np.column_stack([(u - cx) / fx * z, (v - cy) / fy * z, z, np.ones_like(z)])
        world = (align @ np.loadtxt(folder / "pose" / f"{k}.txt") @ camera.T).T[:, :3]
        distance, _ = tree.query(world)
        assert np.median(distance) < 0.05, k


def test_point_cloud_and_labels_follow_the_sceneverse_layout(scannet):
    release, dataset, out, _ = scannet
    reader = DatasetReader(dataset)
    scan_data = out / "SceneVerse" / "ScanNet" / "scan_data"
    for truth in release.scenes:
        xyz, rgb, sem, instance = load_pth(scan_data / "pcd_with_global_alignment" / f"{truth.scene_id}.pth")
        assert (xyz.dtype, rgb.dtype, sem.dtype, instance.dtype) == (np.float64, np.float64, np.int64, np.int64)
        ours = reader.points(truth.scene_id, ("x", "y", "z", "red", "instance_id", "nyu40_id"))
        np.testing.assert_array_equal(xyz, np.column_stack([ours["x"], ours["y"], ours["z"]]).astype(np.float64))
        np.testing.assert_allclose(xyz, truth.room.vertices, atol=1e-4)  # axis-aligned, vertex order
        np.testing.assert_array_equal(rgb[:, 0], ours["red"].astype(np.float64))
        np.testing.assert_array_equal(instance, np.where(ours["instance_id"] == -1, -100, ours["instance_id"]))
        assert (instance == -100).any() and set(np.unique(instance[instance >= 0])) == {
            o.object_id for o in truth.objects
        }
        np.testing.assert_array_equal(sem, truth.vertex_nyu40().astype(np.int64))
        labels = load_pth(scan_data / "instance_id_to_label" / f"{truth.scene_id}.pth")
        assert labels == {o.object_id: o.label for o in truth.objects}
        assert list(labels) == sorted(labels)


def test_annotations_are_keyed_by_scene_and_instance(scannet):
    release, dataset, out, result = scannet
    annotations = json.loads(
        (out / "SceneVerse" / "ScanNet" / "annotations" / "3dff_scannet_annotations.json").read_text()
    )
    assert sorted(annotations) == list(SCENES)
    scanrefer = json.loads(release.scanrefer_file.read_text())
    record = next(r for r in scanrefer if r["scene_id"] == SCENES[1])
    texts = [entry[1] for entry in annotations[SCENES[1]][record["object_id"]]]
    assert record["description"] in texts
    tags = {entry[0] for scene in annotations.values() for entries in scene.values() for entry in entries}
    assert "referral/scanrefer" in tags and "referral/sceneverse/ssg_ref_rel2_template" in tags
    reader = DatasetReader(dataset)
    for scene in result.scenes:
        per_instance = [d for d in reader.descriptions(scene.scene_id) if d["instance_id"] is not None]
        assert (
            sum(len(v) for v in annotations[scene.scene_id].values()) == len(per_instance) == scene.descriptions_written
        )
        scene_level = [e for e in scene.entries if e.reason == "scene_level"]
        assert scene_level and scene_level[0].count == len(reader.descriptions(scene.scene_id)) - len(per_instance)


def test_record_lists_settings_and_scenes(scannet):
    _, dataset, out, _ = scannet
    record = json.loads((out / "g3dlf-export.json").read_text())
    assert record["settings"] == {"every": EVERY, "width": 32, "height": 24, "jpeg_quality": 95}
    assert {s: e["status"] for s, e in record["scenes"].items()} == {s: "complete" for s in SCENES}
    assert record["scenes"][SCENES[0]]["dataset"] == str(dataset.resolve())
    assert not list(out.rglob("*.partial"))


def test_more_scenes_merge_into_the_same_out(scannet, tmp_path):
    _, dataset, _, _ = scannet
    out = tmp_path / "out"
    er.export_reference(dataset, out, scenes=[SCENES[0]], every=EVERY, size=SIZE, progress=False)
    first_pose = (_frames_dir(out, SCENES[0]) / "pose" / "0.txt").read_bytes()
    result = er.export_reference(dataset, out, scenes=[SCENES[1]], every=EVERY, size=SIZE, progress=False)
    assert result.scenes_kept == [SCENES[0]] and [s.scene_id for s in result.scenes] == [SCENES[1]]
    assert (_frames_dir(out, SCENES[0]) / "pose" / "0.txt").read_bytes() == first_pose
    for name in ("ScanNet/scannet_align_matrix.json", "SceneVerse/ScanNet/annotations/3dff_scannet_annotations.json"):
        assert sorted(json.loads((out / name).read_text())) == list(SCENES)


def test_other_settings_are_refused_unless_overwrite(scannet, tmp_path):
    _, dataset, _, _ = scannet
    out = tmp_path / "out"
    er.export_reference(dataset, out, scenes=[SCENES[0]], every=EVERY, size=SIZE, progress=False)
    with pytest.raises(DatasetError) as err:
        er.export_reference(dataset, out, scenes=[SCENES[1]], every=4, size=SIZE, progress=False)
    message = str(err.value)
    assert str(out) in message and "'every': 2" in message and "'every': 4" in message and "--overwrite" in message
    assert not _frames_dir(out, SCENES[1]).exists()
    er.export_reference(dataset, out, scenes=[SCENES[1]], every=4, size=SIZE, overwrite=True, progress=False)
    assert not _frames_dir(out, SCENES[0]).exists()  # overwrite starts afresh
    assert sorted(int(p.stem) for p in (_frames_dir(out, SCENES[1]) / "pose").iterdir()) == [0, 8]
    assert sorted(json.loads((out / "ScanNet" / "scannet_align_matrix.json").read_text())) == [SCENES[1]]


def test_foreign_layout_files_are_refused(scannet, tmp_path):
    _, dataset, _, _ = scannet
    out = tmp_path / "authors"
    (out / "ScanNet").mkdir(parents=True)
    (out / "ScanNet" / "scannet_align_matrix.json").write_text('{"scene0000_00": []}')
    (out / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError) as err:
        er.export_reference(dataset, out, every=EVERY, size=SIZE, progress=False)
    assert "not written by g3dlf-data" in str(err.value) and "ScanNet/scannet_align_matrix.json" in str(err.value)
    er.export_reference(dataset, out, scenes=[SCENES[0]], every=EVERY, size=SIZE, overwrite=True, progress=False)
    assert (out / "notes.txt").read_text() == "mine"  # overwrite touches only the layout's own paths
    assert len(json.loads((out / "ScanNet" / "scannet_align_matrix.json").read_text())[SCENES[0]]) == 4


def test_damaged_export_record_is_named(scannet, tmp_path):
    _, dataset, _, _ = scannet
    out = tmp_path / "out"
    out.mkdir()
    (out / "g3dlf-export.json").write_text('{"format": "g3dlf-data export-ref')
    with pytest.raises(DatasetError) as err:
        er.export_reference(dataset, out, progress=False)
    assert (
        str(out / "g3dlf-export.json") in str(err.value)
        and "not valid JSON" in str(err.value)
        and "--overwrite" in str(err.value)
    )


def test_scene_from_other_data_is_refused(scannet, tmp_path):
    _, dataset, _, _ = scannet
    out = tmp_path / "out"
    er.export_reference(dataset, out, scenes=[SCENES[0]], every=EVERY, size=SIZE, progress=False)
    record_path = out / "g3dlf-export.json"
    record = json.loads(record_path.read_text())
    record["scenes"][SCENES[0]]["fingerprint"] = "0" * 16  # as if exported from another ingest
    record_path.write_text(json.dumps(record))
    with pytest.raises(DatasetError, match=f"scene {SCENES[0]} in .* was exported from other data"):
        er.export_reference(dataset, out, scenes=[SCENES[0]], every=EVERY, size=SIZE, progress=False)


def test_interrupted_export_is_cleaned_up_on_the_next_run(scannet, tmp_path, monkeypatch):
    _, dataset, _, _ = scannet
    out = tmp_path / "out"
    real = er._export_points

    def crash_on_second(reader, scene_id, out_dir):
        if scene_id == SCENES[1]:
            raise KeyboardInterrupt
        real(reader, scene_id, out_dir)

    monkeypatch.setattr(er, "_export_points", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        er.export_reference(dataset, out, every=EVERY, size=SIZE, progress=False)
    record = json.loads((out / "g3dlf-export.json").read_text())
    assert {s: e["status"] for s, e in record["scenes"].items()} == {s: "pending" for s in SCENES}
    assert _frames_dir(out, SCENES[1]).exists()
    monkeypatch.setattr(er, "_export_points", real)
    result = er.export_reference(dataset, out, scenes=[SCENES[0]], every=EVERY, size=SIZE, progress=False)
    assert result.scenes_kept == []
    assert not _frames_dir(out, SCENES[1]).exists()  # the interrupted scene's leftovers are gone
    assert list(json.loads((out / "g3dlf-export.json").read_text())["scenes"]) == [SCENES[0]]


def test_unknown_scene_names_near_matches_and_writes_nothing(scannet, tmp_path):
    _, dataset, _, _ = scannet
    with pytest.raises(DatasetError) as err:
        er.export_reference(dataset, tmp_path / "out", scenes=["scene0000_01"], progress=False)
    assert (
        str(dataset) in str(err.value)
        and "unknown scene 'scene0000_01'" in str(err.value)
        and "scene0000_00" in str(err.value)
    )
    assert not (tmp_path / "out").exists()


def test_bad_settings_and_out_inside_dataset_are_refused(scannet):
    _, dataset, _, _ = scannet
    with pytest.raises(DatasetError, match="--every must be >= 1"):
        er.export_reference(dataset, dataset.parent / "x", every=0)
    with pytest.raises(DatasetError, match="OUT is the dataset folder itself"):
        er.export_reference(dataset, dataset)


def test_structured3d_scene_gets_annotations_only(tmp_path):
    release = write_structured3d(
        tmp_path / "raw", scenes=2, rooms=1, views_per_room=1, size=(32, 18), panorama=False, seed=2
    )
    room = release.scenes[0].rooms[0].room_id
    target = release.scenes[0].objects[0].instance_id  # the object the only view looks at
    annotations = tmp_path / "SceneVerse" / "Structured3D" / "annotations"
    annotations.mkdir(parents=True)
    (annotations / "ssg_ref_rel2_template.json").write_text(
        json.dumps(
            [
                {
                    "item_id": "s3d_0",
                    "scan_id": f"scene_00000_{room}",
                    "target_id": target,
                    "instance_type": "bed",
                    "utterance": "the bed by the wall",
                },
                {
                    "item_id": "s3d_1",
                    "scan_id": f"scene_00000_{room}",
                    "target_id": str(target),
                    "instance_type": "bed",
                    "utterance": "a bed",
                },
            ]
        )
    )
    dataset = tmp_path / "ds"
    ingest(
        "structured3d",
        release.root,
        dataset,
        language=LanguageInputs(sceneverse=tmp_path / "SceneVerse"),
        progress=False,
    )
    out = tmp_path / "out"
    result = er.export_reference(dataset, out, progress=False)
    written = json.loads(
        (out / "SceneVerse" / "Structured3D" / "annotations" / "3dff_structured3d_annotations.json").read_text()
    )
    assert written == {
        "scene_00000": {
            str(target): [
                ["referral/sceneverse/ssg_ref_rel2_template", "the bed by the wall"],
                ["referral/sceneverse/ssg_ref_rel2_template", "a bed"],
            ]
        }
    }
    assert not (out / "ScanNet").exists() and not (out / "SceneVerse" / "ScanNet").exists()
    skipped = {(e.item, e.reason): e.count for e in result.scenes[0].entries}
    assert skipped[("frame", "not_in_reference_layout")] == 1 and skipped[("point", "not_in_reference_layout")] > 0
    assert [e.reason for e in result.scenes[1].entries if e.item == "annotation"] == [
        "no_descriptions"
    ]  # scene_00001: no text


def test_helpers_convert_units_and_intrinsics():
    depth = np.array([[0, 250, 65535]], dtype=np.uint16)
    np.testing.assert_array_equal(er.depth_in_mm(depth, 4000.0), [[0, 62, 16384]])
    np.testing.assert_array_equal(er.depth_in_mm(np.array([[1, 40000]], np.uint16), 500.0), [[2, 65535]])
    from g3dlf_data.scan.scene import Intrinsics

    small = er.export_intrinsics(Intrinsics(640, 480, 577.0, 578.0, 319.5, 239.5), 320, 240)
    assert (small.fx, small.fy, small.cx, small.cy) == (
        288.5,
        289.0,
        159.5,
        119.5,
    )  # centre of a 640-wide image stays central
    np.testing.assert_allclose(er.reference_intrinsic_matrix(small)[:3, :3], [[577, 0, 319], [0, 578, 239], [0, 0, 1]])
    assert er.matrix_text(np.eye(4)).splitlines()[0] == "1.000000 0.000000 0.000000 0.000000"
    np.testing.assert_array_equal(er.reference_frames(np.array([0, 20, 60, 80]), 20), [0, 20])
