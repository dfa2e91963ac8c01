"""Text queries with a (random, tiny) trained model on an ingested synthetic ScanNet scene: mechanics and geometry of the
BEV and novel-view heat maps, the PNG and the JSON of top cells."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial import cKDTree

from g3dlf_data.errors import DatasetError
from g3dlf_data.ingest import LanguageInputs, ingest
from g3dlf_data.reader import DatasetReader
from g3dlf_data.synth.scannet import write_scannet_release
from model.clip import load_clip, tiny_clip, write_tiny_tokenizer
from model.config import tiny
from model.export import load_model, save_model
from model.network import G3DLF
from model.query import NO_FEATURE_COLOR, BEVWindow, context_frame_indices, run_query


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("query")
    release = write_scannet_release(tmp / "raw", scenes=1, frames=12, color_size=(96, 72), depth_size=(64, 48))
    ingest("scannet", release.root, tmp / "ds", language=LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent),
           progress=False)
    tokenizer = write_tiny_tokenizer(tmp / "clip", ["table lamp", "the chair by the wall"], tiny().clip.vocab_size)
    clip = tiny_clip(tiny().clip, tokenizer, seed=0)
    clip.model.save_pretrained(tmp / "clip")
    torch.manual_seed(0)
    save_model(G3DLF(tiny(), clip=clip), tmp / "model", clip_dir=tmp / "clip")
    model = load_model(tmp / "model", clip=load_clip(tmp / "clip", expected=tiny().clip))
    return {"tmp": tmp, "dataset": tmp / "ds", "scene_id": release.scenes[0].scene_id, "release": release, "model": model,
            "reader": DatasetReader(tmp / "ds")}


def test_bev_heat_map_cells_lie_in_the_window_where_the_scene_is(scene):
    center = (0.3, -0.2)
    result = run_query(scene["dataset"], scene["scene_id"], scene["model"], "table lamp", scene["tmp"] / "bev.png", bev=BEVWindow(center))
    bev = tiny().bev  # 42 x 42 cells of 0.2 m
    heat = result.heat
    assert heat.kind == "bev" and heat.grid == (42, 42)
    assert np.array_equal(np.isnan(heat.scores), ~heat.has_features) and 0 < heat.has_features.sum() < 42 * 42
    assert np.nanmax(np.abs(heat.scores)) <= 1.0 + 1e-5

    frames = scene["reader"].frames(scene["scene_id"])
    valid = frames.frame_index[frames.pose_valid]
    assert result.context_frames == valid.tolist()  # 11 usable frames, fewer than the 30 allowed: all of them
    top = float(np.median(frames.camera_to_world[frames.pose_valid, 2, 3]))
    summary = json.loads(result.json.read_text())
    assert summary["mode"] == "bev" and summary["center"] == list(center) and summary["top"] == pytest.approx(top, abs=1e-4)
    assert summary["rays_with_features"] == int(heat.has_features.sum()) and summary["grid"] == [42, 42]
    cells = summary["top_cells"]
    assert [c["rank"] for c in cells] == list(range(1, 11)) and cells == result.top_cells
    scores = [c["score"] for c in cells]
    assert scores == sorted(scores, reverse=True) and scores[0] == pytest.approx(float(np.nanmax(heat.scores)), abs=1e-6)

    xyz = np.column_stack([scene["reader"].points(scene["scene_id"], ("x", "y", "z"))[c] for c in "xyz"])
    surface = cKDTree(xyz)
    for cell in cells:
        x, y, z = cell["world"]
        # yaw 90 degrees: row 0 is the +y edge, column 0 the -x edge; cells 0.2 m apart around the centre
        assert x == pytest.approx(center[0] + (cell["col"] + 0.5 - 21) * bev.cell, abs=1e-3)
        assert y == pytest.approx(center[1] + (21 - cell["row"] - 0.5) * bev.cell, abs=1e-3)
        assert abs(x - center[0]) <= 4.2 and abs(y - center[1]) <= 4.2 and top - bev.depth - 1e-3 <= z <= top + 1e-3
        assert surface.query([x, y, z])[0] < bev.radius + 0.2  # rendered where the field has feature points

    image = Image.open(result.png)
    assert image.size == (42 * 12, 42 * 12) and summary["cell_px"] == 12
    pixels = np.asarray(image.convert("RGB"))
    row, col = np.argwhere(~heat.has_features)[0]
    assert tuple(pixels[row * 12 + 6, col * 12 + 6]) == NO_FEATURE_COLOR


def test_bev_window_outside_the_scene_has_no_cells(scene):
    result = run_query(scene["dataset"], scene["scene_id"], scene["model"], "table lamp", scene["tmp"] / "far.png",
                       bev=BEVWindow((100.0, 100.0), yaw=0.0, top=1.5))
    assert not result.heat.has_features.any() and result.top_cells == []
    summary = json.loads(result.json.read_text())
    assert summary["top_cells"] == [] and summary["score_range"] is None and summary["top"] == 1.5
    assert np.all(np.asarray(Image.open(result.png).convert("RGB")) == NO_FEATURE_COLOR)


def test_novel_view_heat_map_rays_start_at_the_frame_camera(scene):
    frames = scene["reader"].frames(scene["scene_id"])
    frame = int(frames.frame_index[frames.pose_valid][2])
    result = run_query(scene["dataset"], scene["scene_id"], scene["model"], "the chair by the wall", scene["tmp"] / "view.png",
                       frame=frame, context_limit=5)
    assert frame not in result.context_frames and len(result.context_frames) == 5
    heat = result.heat
    assert heat.kind == "view" and heat.grid == (4, 4) and heat.has_features.any()
    row = frames.row(frame)
    pose, k = frames.camera_to_world[row], frames.intrinsics(row, "depth")
    world_to_camera = np.linalg.inv(pose)
    for cell in result.top_cells:
        camera = world_to_camera[:3, :3] @ np.array(cell["world"]) + world_to_camera[:3, 3]
        assert camera[2] > 0
        u, v = k.fx * camera[0] / camera[2] + k.cx + 0.5, k.fy * camera[1] / camera[2] + k.cy + 0.5  # pixel edges at integers
        # the cell's ray goes through the centre of its quarter of the depth image
        assert u == pytest.approx((cell["col"] + 0.5) * k.width / 4, abs=1e-2)
        assert v == pytest.approx((cell["row"] + 0.5) * k.height / 4, abs=1e-2)
    summary = json.loads(result.json.read_text())
    assert summary["mode"] == "view" and summary["frame"] == frame and summary["text"] == "the chair by the wall"
    assert Image.open(result.png).size == (4 * 128, 4 * 128)


def test_context_frames_are_spread_evenly_and_leave_the_target_out(scene):
    frames = scene["reader"].frames(scene["scene_id"])
    usable = frames.frame_index[frames.pose_valid]
    assert context_frame_indices(frames, None, 0).tolist() == usable.tolist()
    picked = context_frame_indices(frames, int(usable[0]), 4)
    assert len(picked) == 4 and picked[0] == usable[1] and picked[-1] == usable[-1] and int(usable[0]) not in picked


def test_bad_queries_say_what_is_wrong(scene):
    args = (scene["dataset"], scene["scene_id"], scene["model"], "lamp", scene["tmp"] / "bad.png")
    with pytest.raises(DatasetError, match=rf"scene {scene['scene_id']} has no frame 99 \(frames 0..11\)"):
        run_query(*args, frame=99)
    invalid = scene["release"].scenes[0].invalid_pose_frames[0]
    with pytest.raises(DatasetError, match=rf"frame {invalid} has no valid pose or is not a pinhole view"):
        run_query(*args, frame=invalid)
    with pytest.raises(ValueError, match="exactly one of bev= .* or frame="):
        run_query(*args, frame=0, bev=BEVWindow((0.0, 0.0)))
    with pytest.raises(DatasetError, match="unknown scene 'scene9999_00'"):
        run_query(scene["dataset"], "scene9999_00", scene["model"], "lamp", scene["tmp"] / "bad.png", frame=0)
    without_clip = G3DLF(tiny())
    with pytest.raises(ValueError, match="the model has no CLIP encoder"):
        run_query(scene["dataset"], scene["scene_id"], without_clip, "lamp", scene["tmp"] / "bad.png", bev=BEVWindow((0.0, 0.0)))
    assert not (scene["tmp"] / "bad.png").exists()
