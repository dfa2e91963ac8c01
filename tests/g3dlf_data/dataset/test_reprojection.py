"""Re-projection agreement: high for correctly ingested scenes, low when a pose is in the wrong frame."""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from g3dlf_data.dataset import reprojection as rp
from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.scan.imaging import decode_depth, decode_png_u16
from g3dlf_data.scan.scene import Intrinsics
from g3dlf_data.synth.hm3d import write_hm3d
from g3dlf_data.synth.scannet import write_scannet_release
from g3dlf_data.synth.structured3d import write_structured3d
from pipelines.ingest_driver import ingest
from pipelines.sources.hm3d import Options as HM3DOptions


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reprojection")
    s3d = write_structured3d(tmp / "s3d", rooms=2, views_per_room=3, seed=3)
    ingest("structured3d", s3d.root, tmp / "s3d_ds", progress=False)
    hm3d = write_hm3d(tmp / "hm3d")
    ingest("hm3d", hm3d.root, tmp / "hm3d_ds", HM3DOptions(views_per_scene=1, width=64, height=48), progress=False)
    scannet = write_scannet_release(tmp / "scannet", scenes=1, frames=8, color_size=(96, 72), depth_size=(64, 48))
    ingest("scannet", scannet.root, tmp / "scannet_ds", progress=False)
    return {name: tmp / f"{name}_ds" for name in ("s3d", "hm3d", "scannet")}


def _flip_y_and_z(pose: np.ndarray) -> np.ndarray:
    """An OpenGL-style pose (y up, z backward) taken for an OpenCV one."""
    return pose @ np.diag([1.0, -1.0, -1.0, 1.0])


def _transpose_rotation(pose: np.ndarray) -> np.ndarray:
    """world->camera rotation stored where camera->world belongs."""
    wrong = pose.copy()
    wrong[:3, :3] = pose[:3, :3].T
    return wrong


@pytest.mark.parametrize("name", ["s3d", "hm3d"])
def test_correct_scenes_agree_on_instances(datasets, name):
    reader = DatasetReader(datasets[name])
    (scene_id,) = reader.scene_ids()
    result = rp.reprojection_agreement(reader, scene_id, sample_frames=8)
    assert result["measure"] == "instance" and result["frames_checked"] == 8
    assert result["agreement"] > 0.8 and min(result["frames"].values()) > 0.8
    assert result["pixels_compared"] > 100


def test_structured3d_panoramas_are_scored_with_the_equirectangular_mapping(datasets):
    reader = DatasetReader(datasets["s3d"])
    frames = reader.frames("scene_00000")
    panoramas = frames.frame_index[
        frames.table["camera_model"].to_numpy(zero_copy_only=False) == "equirectangular"
    ].tolist()
    result = rp.reprojection_agreement(reader, "scene_00000", sample_frames=8)
    assert len(panoramas) == 2 and all(result["frames"][i] > 0.8 for i in panoramas)


def test_scannet_falls_back_to_depth_agreement(datasets):
    result = rp.scene_agreements(datasets["scannet"], sample_frames=4)
    assert [(r["scene_id"], r["measure"], r["frames_checked"]) for r in result] == [("scene0000_00", "depth", 4)]
    assert result[0]["agreement"] > 0.8


def _scored_frames(reader: DatasetReader, scene_id: str, pose_error, with_instance: bool) -> list[float]:
    frames = reader.frames(scene_id)
    points = reader.points(scene_id)
    xyz = np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64)
    spacing = rp.point_spacing(xyz)
    indices = frames.frame_index[frames.table["camera_model"].to_numpy(zero_copy_only=False) == "pinhole"][:4].tolist()
    payload = reader.read_frames(scene_id, indices, ("depth", "instance"))
    scores = []
    for index in indices:
        row = frames.row(index)
        intrinsics = frames.intrinsics(row)
        depth = decode_depth(payload[index]["depth"], "png_u16", intrinsics.width, intrinsics.height) / 1000.0
        instance = decode_png_u16(payload[index]["instance"]) if with_instance else None
        score = rp.frame_agreement(
            xyz,
            points["instance_id"],
            pose_error(frames.camera_to_world[row]),
            intrinsics,
            depth,
            "z",
            instance,
            spacing,
            index,
        )
        scores.append(score.agreement)
    return scores


@pytest.mark.parametrize("pose_error", [_flip_y_and_z, _transpose_rotation])
@pytest.mark.parametrize("name", ["s3d", "hm3d"])
def test_wrong_poses_score_low(datasets, name, pose_error):
    reader = DatasetReader(datasets[name])
    (scene_id,) = reader.scene_ids()
    right = _scored_frames(reader, scene_id, lambda pose: pose, with_instance=True)
    wrong = _scored_frames(reader, scene_id, pose_error, with_instance=True)
    wrong_by_depth = _scored_frames(reader, scene_id, pose_error, with_instance=False)
    assert min(right) > 0.8
    assert np.mean(wrong) < 0.3 and np.mean(wrong_by_depth) < 0.5


def _with_poses_changed(dataset, target, pose_error):
    """A copy of the dataset whose frames shards store ``pose_error(camera_to_world)`` for every frame."""
    shutil.copytree(dataset, target)
    for entry in DatasetReader(target).manifest["files"]:
        if entry["table"] != "frames":
            continue
        path = target / entry["path"]
        table = pq.read_table(path)
        column = table["camera_to_world"].combine_chunks()
        poses = column.flatten().to_numpy().reshape(-1, 4, 4)
        changed = np.stack([pose_error(p) for p in poses]).reshape(-1)
        index = table.schema.get_field_index("camera_to_world")
        table = table.set_column(
            index, table.schema.field(index), pa.FixedSizeListArray.from_arrays(pa.array(changed), 16)
        )
        pq.write_table(table, path, row_group_size=4)
    return target


def test_validate_reports_scene_with_wrong_poses(datasets, tmp_path):
    problems, warnings = [], []
    rows = rp.validate_reprojection(datasets["scannet"], problems, warnings, sample_frames=4)
    assert problems == [] and warnings == [] and rows[0]["agreement"] > 0.8
    broken = _with_poses_changed(datasets["scannet"], tmp_path / "broken", _flip_y_and_z)
    rows = rp.validate_reprojection(broken, problems, warnings, sample_frames=4)
    assert rows[0]["agreement"] < 0.3
    assert len(problems) == 1 and problems[0].startswith("scene0000_00: points and frames disagree")
    assert "depth agreement" in problems[0] and "camera pose" in problems[0]


def test_hand_built_scene_agrees_by_depth(tiny_dataset):
    """conftest's scene: a camera in front of a grid cube whose front face is the depth image."""
    reader = DatasetReader(tiny_dataset)
    result = rp.reprojection_agreement(reader, "scene0000_00", sample_frames=8)
    assert result["measure"] == "depth" and result["frames_checked"] == 2 and result["agreement"] > 0.95
    assert sorted(result["frames"]) == [0, 20]  # frame 10 has no valid pose
    problems, warnings = [], []
    rp.validate_reprojection(tiny_dataset, problems, warnings, min_agreement=1.01)
    assert len(problems) == 2 and "expected >= 1.01" in problems[0] and warnings == []


def test_scene_without_posed_frames_is_a_warning(tmp_path):
    from g3dlf_data.dataset.catalog import build_catalog
    from g3dlf_data.dataset.shards import write_scene
    from g3dlf_data.scan.scene import Frame, PointCloud, Scene

    intrinsics = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    lost = Frame(
        0, np.full((4, 4), np.nan), False, b"\xff\xd8\xff\xd9", "jpeg", intrinsics, b"", "png_u16", intrinsics, 1000.0
    )
    points = PointCloud(
        np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint8), np.full(3, -1, np.int32), np.zeros(3, np.int16)
    )
    write_scene(tmp_path / "ds", Scene("scene0005_00", "scannet", "train", lambda: iter([lost]), points, []), [])
    build_catalog(tmp_path / "ds")
    problems, warnings = [], []
    rows = rp.validate_reprojection(tmp_path / "ds", problems, warnings)
    assert rows[0]["measure"] == "none" and np.isnan(rows[0]["agreement"])
    assert problems == [] and warnings == [
        "scene0005_00: re-projection not checked (no posed frame, no point, or no point lands in a sampled frame)"
    ]


def test_projection_conventions():
    pinhole = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    camera = np.eye(4)
    camera[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # OpenCV camera looking along world +y, image up = world +z
    above_and_right = np.array([[0.5, 2.0, 0.5]])
    col, row, z, distance, inside = rp.project(above_and_right, camera, pinhole)
    assert inside[0] and z[0] == pytest.approx(2.0) and col[0] > pinhole.cx and row[0] < pinhole.cy
    equirect = Intrinsics(128, 64, model="equirectangular")
    ahead, up, behind = np.array([[0.0, 3.0, 0.0]]), np.array([[0.0, 0.1, 5.0]]), np.array([[0.0, -2.0, 0.0]])
    col, row, z, distance, inside = rp.project(np.vstack([ahead, up, behind]), np.eye(4), equirect)
    assert (col[0], row[0]) == (64, 32) and row[1] == 0 and col[2] in (0, 127) and distance[2] == pytest.approx(2.0)
