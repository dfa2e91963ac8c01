"""`g3dlf_data.inspection.viewer`: a Rerun recording of an ingested synthetic ScanNet scene, read back with Rerun's own
reader."""

from __future__ import annotations

import sys

import numpy as np
import pyarrow as pa
import pytest
from scipy.spatial import cKDTree

from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.errors import DatasetError, G3dlfError
from g3dlf_data.inspection.viewer import UNANNOTATED_CLASS, open_viewer, write_recording
from g3dlf_data.regions.queries import RegionQueries
from g3dlf_data.training.episodes import EpisodeSampler
from tests.synthetic import ingested_scannet

rr = pytest.importorskip("rerun")
SCENE = "scene0000_00"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return ingested_scannet(tmp_path_factory.mktemp("viewer"), vocab=True)[1]


def read_recording(path) -> dict[str, pa.Table]:
    """Every entity's rows, one table per entity and component set, as Rerun's chunk reader gives them."""
    tables: dict[str, list[pa.Table]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        key = chunk.entity_path + ":" + ",".join(sorted(n.split(":")[0] for n in batch.schema.names if ":" in n))
        tables.setdefault(key, []).append(pa.Table.from_batches([batch]))
    return {k: pa.concat_tables(v) for k, v in tables.items()}


def component(tables: dict[str, pa.Table], entity: str, name: str) -> list:
    """The values of one component (``Archetype:field``) logged at ``entity``, row by row."""
    rows = [
        t.column(name).to_pylist()
        for key, t in tables.items()
        if key.split(":")[0] == entity and name in t.column_names
    ]
    assert len(rows) == 1, f"{entity} {name}: {len(rows)} tables"
    return rows[0]


def test_recording_holds_the_scene_cameras_and_depth(dataset, tmp_path):
    out = tmp_path / "scene.rrd"
    summary = write_recording(dataset, SCENE, out, every=3, depth_step=2)
    reader = DatasetReader(dataset)
    frames = reader.frames(SCENE)
    usable = frames.frame_index[frames.pose_valid]
    assert (~frames.pose_valid).sum() == 1  # the synthetic release loses tracking once
    tables = read_recording(out)
    entities = {key.split(":")[0] for key in tables}
    assert entities == {
        "/__properties",
        "/",
        "/world",
        "/world/points",
        "/world/instances",
        "/world/trajectory",
        "/world/camera",
        "/world/camera/image",
        "/world/depth",
        "/scene",
        "/descriptions",
    }
    assert not list(tmp_path.glob(".*partial"))

    points = reader.points(SCENE)
    [positions] = component(tables, "/world/points", "Points3D:positions")
    [ids] = component(tables, "/world/points", "Points3D:class_ids")
    assert len(positions) == len(points["x"]) == summary.points
    np.testing.assert_allclose(np.array(positions), np.stack([points["x"], points["y"], points["z"]], 1), atol=1e-6)
    assert ids == np.where(points["instance_id"] < 0, UNANNOTATED_CLASS, points["instance_id"]).tolist()

    instances = sorted(reader.instances(SCENE), key=lambda r: r["instance_id"])
    [centers] = component(tables, "/world/instances", "Boxes3D:centers")
    [labels] = component(tables, "/world/instances", "Boxes3D:labels")
    assert len(centers) == len(instances) == summary.instances > 3
    assert labels == [f"{r['instance_id']} {r['category']}" for r in instances]
    np.testing.assert_allclose(
        centers[0], [(instances[0][f"{a}min"] + instances[0][f"{a}max"]) / 2 for a in "xyz"], atol=1e-5
    )
    [[context]] = component(tables, "/", "AnnotationContext:context")
    classes = {c["class_id"]: c["class_description"]["info"]["label"] for c in context}
    assert classes == {
        **{r["instance_id"]: f"{r['instance_id']} {r['category']}" for r in instances},
        UNANNOTATED_CLASS: "unannotated",
    }

    # one frustum per 3rd frame with a valid pose, at that frame's pose, with its stored colour bytes
    shown = component(tables, "/world/camera", "frame")
    assert shown == usable[::3].tolist() == summary.frames_logged and len(shown) == -(-len(usable) // 3)
    rotations = component(tables, "/world/camera", "Transform3D:mat3x3")
    translations = component(tables, "/world/camera", "Transform3D:translation")
    color = reader.read_frames(SCENE, shown, ("color",))
    images = component(tables, "/world/camera/image", "EncodedImage:blob")
    for index, [rotation], [translation], [blob] in zip(shown, rotations, translations, images):
        pose = frames.camera_to_world[frames.row(index)]
        np.testing.assert_allclose(
            np.array(rotation).reshape(3, 3, order="F"), pose[:3, :3], atol=1e-6
        )  # Rerun: column-major
        np.testing.assert_allclose(translation, pose[:3, 3], atol=1e-6)
        assert bytes(blob) == color[index]["color"]
    [[media]] = component(tables, "/world/camera/image", "EncodedImage:media_type")[:1]
    assert media == "image/jpeg"
    k = frames.intrinsics(frames.row(shown[0]), "color")
    [[matrix]] = component(tables, "/world/camera/image", "Pinhole:image_from_camera")[:1]
    np.testing.assert_allclose(
        np.array(matrix).reshape(3, 3, order="F"), [[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]], rtol=1e-6
    )
    [[xyz]] = component(tables, "/world/camera/image", "Pinhole:camera_xyz")[:1]
    assert xyz == [3, 2, 5]  # Rerun's ViewDir codes: Right, Down, Forward (the OpenCV camera)

    # depth back-projected into the world frame lies on the scene's surface (vertex spacing here is about 6 cm)
    depth = component(tables, "/world/depth", "Points3D:positions")
    assert component(tables, "/world/depth", "frame") == shown
    assert summary.depth_points == sum(len(d) for d in depth) > len(shown) * 32 * 24 // 2
    distance, _ = cKDTree(np.stack([points["x"], points["y"], points["z"]], 1)).query(
        np.concatenate([np.array(d) for d in depth])
    )
    assert np.median(distance) < 0.06 and np.percentile(distance, 95) < 0.12

    [[text]] = component(tables, "/scene", "TextDocument:text")
    assert f"# {SCENE}" in text and "1 without a valid pose" in text
    [[described]] = component(tables, "/descriptions", "TextDocument:text")
    assert all(d["text"] in described for d in reader.descriptions(SCENE))


def test_region_results_and_episode_bev(dataset, tmp_path):
    with RegionQueries(dataset) as q:
        result = q.near_point(SCENE, (1.0, 1.0, 0.5), 1.0)
    assert result.instances
    out = tmp_path / "query.rrd"
    summary = write_recording(dataset, SCENE, out, every=100, region=result, episode_seed=2)
    tables = read_recording(out)
    assert component(tables, "/world/query/region", "Ellipsoids3D:centers") == [[[1.0, 1.0, 0.5]]]
    [labels] = component(tables, "/world/query/instances", "Boxes3D:labels")
    assert summary.query_instances == [h.instance_id for h in result.instances]
    assert labels == [
        f"{h.instance_id} {h.category}: {h.points_in_region}/{h.point_count} points" for h in result.instances
    ]
    [highlighted] = component(tables, "/world/query/points", "Points3D:class_ids")
    assert sorted(set(highlighted)) == sorted(summary.query_instances)
    assert len(highlighted) == sum(h.point_count for h in result.instances)
    [[text]] = component(tables, "/query", "TextDocument:text")
    for hit in result.instances:
        assert f"## {hit.instance_id} {hit.category} ({hit.points_in_region} of {hit.point_count}" in text
        assert all(d["text"] in text for d in hit.descriptions)

    episode = EpisodeSampler(dataset, seed=2, scene_ids=[SCENE]).episode(0)
    occupied = np.isfinite(episode.bev.surface[..., 0])
    [cells] = component(tables, "/world/episode/bev", "Points3D:positions")
    assert len(cells) == occupied.sum() > 0 and summary.episode_target == episode.target.frame_index
    [[translation]] = component(tables, "/world/episode/target", "Transform3D:translation")
    np.testing.assert_allclose(translation, episode.target.camera_to_world[:3, 3], atol=1e-6)
    [[image_format]] = component(tables, "/episode/bev", "SegmentationImage:format")
    assert (image_format["width"], image_format["height"]) == (168, 168)
    [[outline]] = component(tables, "/world/episode/window", "LineStrips3D:strips")
    side = np.linalg.norm(np.diff(np.array(outline)[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(side, 16.8, rtol=1e-5)
    [[texts]] = component(tables, "/episode/texts", "TextDocument:text")
    assert f"target frame {episode.target.frame_index}" in texts


def test_box_bev_and_view_regions_are_drawn(dataset, tmp_path):
    with RegionQueries(dataset) as q:
        frames = DatasetReader(dataset).frames(SCENE)
        index = int(frames.frame_index[frames.pose_valid][0])
        results = {
            "box": q.in_box(SCENE, (0, 0, 0), (2, 2, 1)),
            "bev": q.in_bev(SCENE, 1.0, 1.0, size=2.0, yaw=0.5),
            "view": q.in_view(SCENE, index),
        }
    for kind, result in results.items():
        tables = read_recording(
            write_recording(dataset, SCENE, tmp_path / f"{kind}.rrd", every=100, region=result).path
        )
        if kind == "view":
            [[translation]] = component(tables, "/world/query/camera", "Transform3D:translation")
            np.testing.assert_allclose(translation, frames.camera_to_world[frames.row(index)][:3, 3], atol=1e-6)
        else:
            [[half]] = component(tables, "/world/query/region", "Boxes3D:half_sizes")
            assert half[:2] == ([1.0, 1.0] if kind == "box" else pytest.approx([1.0, 1.0]))


def test_errors_name_the_problem(dataset, tmp_path, monkeypatch):
    with pytest.raises(DatasetError, match="unknown scene 'scene0000_01'"):
        write_recording(dataset, "scene0000_01", tmp_path / "x.rrd")
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    with pytest.raises(G3dlfError, match=r"pip install 'g3dlf-data\[viewer\]'"):
        write_recording(dataset, SCENE, tmp_path / "x.rrd")
    assert not list(tmp_path.iterdir())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is for Linux")
def test_open_viewer_without_a_display_says_so(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(G3dlfError, match=r"no display to open the viewer on .* run `rerun scene.rrd` there"):
        open_viewer(tmp_path / "scene.rrd")


def test_undecodable_colour_names_the_frame_and_writes_nothing(tiny_dataset, tmp_path):
    # the shared hand-built dataset stores a JPEG header with no image in it
    with pytest.raises(
        DatasetError,
        match=r"scene scene0000_00 frame 0: colour payload does not decode as JPEG\b.*; re-ingest the scene",
    ):
        write_recording(tiny_dataset, SCENE, tmp_path / "x.rrd")
    assert not list(tmp_path.glob("*rrd*")) and not list(tmp_path.glob(".*"))
