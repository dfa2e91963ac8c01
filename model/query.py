"""Querying a scene with language through a trained g3D-LF model: text -> heat map of rendered rays.

In: a dataset directory and scene id, a `G3DLF` with its frozen CLIP (`model.export.load_model(dir,
clip=load_clip(clip_dir))`), a text, and where to look: a `BEVWindow` (a BEV map centred on world
(x, y)) or a frame index (a novel view rendered from that frame's camera, the frame itself left out
of the field).
Out: `QueryResult`: a `HeatMap` (per ray: cosine similarity of its rendered feature with the text's
CLIP embedding, and the world point it rendered), a heat-map PNG and a JSON next to it listing the
top cells with their world coordinates (the paper's "querying targets with multi-granularity language").

Steps: up to ``context_limit`` usable frames of the scene (valid pose, pinhole, the scene's usual
image sizes; evenly spread over the sequence) are decoded and encoded by CLIP into the feature field;
the BEV map's vertical rays (``bev.grid`` squared, ``bev.cell`` metres apart, from ``top`` down by
``bev.depth``) or the novel view's ``view.grid`` squared rays are rendered (pre-encoder ray features,
as ObjectNav uses them); each ray's feature is scored against the normalised end-of-text embedding.
Rays that meet no feature point within the search radius have no score (NaN; grey in the picture).

Picture: one block of ``cell_px`` pixels per ray (so pixel (u, v) lies in cell (v // cell_px,
u // cell_px)), inferno colours scaled from the lowest to the highest score, the top cells outlined
and numbered. BEV maps are drawn as the network sees them: row 0 ahead of ``yaw``, column 0 on its
left (the default yaw, +90 degrees, puts world +y up and +x right). Novel views (rays through the
frame's depth camera, as in training) are blended over the frame's colour image, which shares its pose.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from PIL import Image, ImageDraw

from g3dlf_data.atomic import atomic_write_text
from g3dlf_data.episodes import Views, color_min_side_for, decode_views, usable_frames
from g3dlf_data.errors import DatasetError
from g3dlf_data.pictures import INK, font, save_png, upscale
from g3dlf_data.reader import DatasetReader, FrameTable
from g3dlf_data.scene import Intrinsics
from model.field import FeatureField
from model.network import view_inputs
from model.render import bev_rays

if TYPE_CHECKING:
    from model.network import G3DLF

DEFAULT_CONTEXT_FRAMES = 30  # the reference builds a ScanNet field from 30 frames
DEFAULT_TOP_CELLS = 10
HEAT_SIDE_PX = 512
NO_FEATURE_COLOR = (170, 170, 170)
VIEW_BLEND = 0.6  # heat colour weight over the frame's colour image
LABEL_INSIDE_PX = 24  # cells at least this big get their rank written inside


@dataclass(frozen=True)
class BEVWindow:
    """Where a BEV map looks: centre (world x, y), heading (radians, counter-clockwise from +x; row 0
    is ahead) and the height its vertical rays start at (None: the context cameras' median height)."""

    center: tuple[float, float]
    yaw: float = math.pi / 2
    top: float | None = None


@dataclass
class HeatMap:
    kind: str  # "bev" or "view"
    scores: np.ndarray  # (H, W) float32 cosine similarity with the text, NaN where the ray met no feature point
    world: np.ndarray  # (H, W, 3) float64 world point each ray rendered (NaN where none)
    has_features: np.ndarray  # (H, W) bool

    @property
    def grid(self) -> tuple[int, int]:
        return self.scores.shape


@dataclass
class QueryResult:
    heat: HeatMap
    top_cells: list[dict[str, Any]]
    context_frames: list[int]
    summary: dict[str, Any]  # the JSON written next to the PNG
    png: Path
    json: Path


def context_frame_indices(frames: FrameTable, exclude: int | None = None, limit: int | None = DEFAULT_CONTEXT_FRAMES) -> np.ndarray:
    """Usable frames (valid pose, pinhole, the scene's usual sizes) without ``exclude``, at most ``limit``
    of them evenly spread over the sequence (None or 0: all)."""
    usable = usable_frames(frames.table)
    usable = usable[usable != exclude] if exclude is not None else usable
    if limit and len(usable) > limit:
        usable = usable[np.unique(np.round(np.linspace(0, len(usable) - 1, limit)).astype(np.int64))]
    return usable


def _camera_vector(k: Intrinsics) -> list[float]:
    return [k.fx, k.fy, k.cx, k.cy, k.width, k.height]


def decode_scene_views(reader: DatasetReader, scene_id: str, frames: FrameTable, frame_indices: np.ndarray,
                       color_min_side: int | None) -> Views:
    """Decode the chosen frames (colour reduced in the DCT domain while at least ``color_min_side``)."""
    payloads = reader.read_frames(scene_id, frame_indices.tolist())
    return decode_views(frames, frame_indices.tolist(), payloads, color_min_side)


def build_scene_field(model: "G3DLF", views: Views) -> FeatureField:
    """The feature field of one scene from decoded context views (CLIP patch features lifted with depth)."""
    context = {
        "images": torch.from_numpy(views.color).permute(0, 3, 1, 2).unsqueeze(0),
        "depth": torch.from_numpy(views.depth_m()).unsqueeze(0),
        "camera_to_world": torch.from_numpy(views.camera_to_world).float().unsqueeze(0),
        "depth_intrinsics": torch.tensor([[_camera_vector(k) for k in views.depth_intrinsics]]),
        "image_intrinsics": torch.tensor([[_camera_vector(k) for k in views.color_intrinsics]]),
    }
    with torch.no_grad():
        return model.build_field(context)


def text_feature(model: "G3DLF", text: str) -> torch.Tensor:
    """(D,) L2-normalised CLIP end-of-text embedding of ``text``."""
    eot = model.encode_text([text]).eot[0].float()
    return eot / torch.linalg.vector_norm(eot).clamp(min=1e-7)


def _scores(features: torch.Tensor, has_features: torch.Tensor, text: torch.Tensor) -> np.ndarray:
    scores = (features.float() @ text.to(features.device)).cpu().numpy().astype(np.float32)
    return np.where(has_features.cpu().numpy(), scores, np.nan)


def bev_heat(model: "G3DLF", field: FeatureField, window: BEVWindow, text: torch.Tensor) -> HeatMap:
    """Score the rays of the BEV map of ``window``; a cell's world point is its centre at the rendered depth below ``top``."""
    bev = model.config.bev
    center = torch.tensor([window.center], dtype=torch.float32)
    yaw = torch.tensor([window.yaw], dtype=torch.float32)
    top = torch.tensor([window.top], dtype=torch.float32)
    with torch.no_grad():
        rendered = model.render_bev_rays(field, {"center": center, "yaw": yaw, "top": top})
    has = rendered.has_features[0]
    xy = bev_rays(center, yaw, top, bev)[0, :, 0, :2].double().numpy()
    z = window.top - rendered.depth[0].double().cpu().numpy()
    world = np.where(has.cpu().numpy()[:, None], np.column_stack([xy, z]), np.nan)
    side = bev.grid
    return HeatMap("bev", _scores(rendered.features[0], has, text).reshape(side, side), world.reshape(side, side, 3),
                   has.cpu().numpy().reshape(side, side))


def view_heat(model: "G3DLF", field: FeatureField, camera_to_world: np.ndarray, intrinsics: Intrinsics, text: torch.Tensor) -> HeatMap:
    """Score the rays of a novel view from ``camera_to_world`` framing the image of ``intrinsics`` (the depth
    camera, as the trainer's view rays); a ray's world point is origin + direction * rendered z-depth."""
    pose = torch.from_numpy(np.asarray(camera_to_world, dtype=np.float32)).unsqueeze(0)
    view = view_inputs(pose, torch.tensor([_camera_vector(intrinsics)]), model.config)
    with torch.no_grad():
        rendered = model.render_view_rays(field, view)
    has = rendered.has_features[0]
    depth = rendered.depth[0].double().cpu().numpy()[:, None]
    world = view["ray_origins"][0].double().numpy() + view["ray_directions"][0].double().numpy() * depth
    world = np.where(has.cpu().numpy()[:, None], world, np.nan)
    side = model.config.view.grid
    return HeatMap("view", _scores(rendered.features[0], has, text).reshape(side, side), world.reshape(side, side, 3),
                   has.cpu().numpy().reshape(side, side))


def top_cells(heat: HeatMap, count: int = DEFAULT_TOP_CELLS) -> list[dict[str, Any]]:
    """The ``count`` best-scoring cells (rays with features only), best first: rank, row, col, score, world xyz."""
    flat = np.where(heat.has_features, heat.scores, -np.inf).reshape(-1)
    best = np.argsort(-flat, kind="stable")[:min(count, int(heat.has_features.sum()))]
    rows, cols = np.unravel_index(best, heat.grid)
    return [{"rank": rank + 1, "row": int(r), "col": int(c), "score": round(float(heat.scores[r, c]), 6),
             "world": [round(float(v), 4) for v in heat.world[r, c]]} for rank, (r, c) in enumerate(zip(rows, cols))]


def cell_pixels(heat: HeatMap) -> int:
    """Pixels per cell side in the picture: the map is about HEAT_SIDE_PX wide."""
    return max(1, HEAT_SIDE_PX // max(heat.grid))


def heat_picture(heat: HeatMap, cells: list[dict[str, Any]], background: np.ndarray | None = None) -> Image.Image:
    """(H * cell_px, W * cell_px) RGB picture: inferno heat, grey without features, top cells outlined and numbered;
    ``background`` (any size, RGB uint8) is blended under a view's heat."""
    import cv2

    valid = heat.has_features
    low, high = (float(np.nanmin(heat.scores)), float(np.nanmax(heat.scores))) if valid.any() else (0.0, 1.0)
    level = np.nan_to_num((heat.scores - low) / max(high - low, 1e-12), nan=0.0)
    colors = cv2.applyColorMap(np.round(level * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    colors[~valid] = NO_FEATURE_COLOR
    factor = cell_pixels(heat)
    picture = np.asarray(upscale(np.ascontiguousarray(colors), factor), dtype=np.float32)
    if background is not None:
        height, width = picture.shape[:2]
        under = cv2.resize(background, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
        weight = np.repeat(np.repeat(valid, factor, 0), factor, 1)[..., None] * VIEW_BLEND
        picture = picture * weight + under * (1.0 - weight)
    image = Image.fromarray(np.round(picture).astype(np.uint8))
    draw = ImageDraw.Draw(image)
    face = font(12)
    for cell in cells:
        x, y = (cell["col"] + 0.5) * factor, (cell["row"] + 0.5) * factor
        if factor >= LABEL_INSIDE_PX:  # big cells: outline and number inside
            half = factor / 2 - 1
            draw.rectangle([x - half, y - half, x + half, y + half], outline=(255, 255, 255), width=2)
            draw.text((x, y), str(cell["rank"]), fill=INK, font=face, anchor="mm", stroke_width=2, stroke_fill=(255, 255, 255))
        else:  # small cells: a ring around the cell, the number beside it
            radius = max(factor, 5)
            draw.ellipse([x - radius, y - radius, x + radius, y + radius], outline=(255, 255, 255), width=1)
            draw.text((x + radius + 1, y - radius), str(cell["rank"]), fill=INK, font=face, anchor="ls", stroke_width=2,
                      stroke_fill=(255, 255, 255))
    return image


def _check_target_frame(frames: FrameTable, dataset_dir: Path, scene_id: str, frame_index: int) -> None:
    """Refuse novel-view frames that are absent or cannot frame a view."""
    hit = np.flatnonzero(frames.frame_index == frame_index)
    if not len(hit):
        raise DatasetError(f"{dataset_dir}: scene {scene_id} has no frame {frame_index} "
                           f"(frames {int(frames.frame_index.min())}..{int(frames.frame_index.max())})")
    row = int(hit[0])
    if not frames.pose_valid[row] or frames.intrinsics(row, "color").model != "pinhole":
        raise DatasetError(f"{dataset_dir}: scene {scene_id} frame {frame_index} has no valid pose or is not a pinhole view; "
                           "pick another frame")


def run_query(dataset_dir: str | Path, scene_id: str, model: "G3DLF", text: str, out_png: str | Path, *,
              bev: BEVWindow | None = None, frame: int | None = None, context_limit: int | None = DEFAULT_CONTEXT_FRAMES,
              top_count: int = DEFAULT_TOP_CELLS) -> QueryResult:
    """Build the scene's field, render the BEV map of ``bev`` or the novel view of ``frame``, score every ray
    against ``text``, write the heat-map PNG and ``out_png`` with suffix ``.json`` (the top cells)."""
    if (bev is None) == (frame is None):
        raise ValueError("give exactly one of bev= (a BEVWindow) or frame= (a frame index)")
    if model.clip is None:
        raise ValueError("the model has no CLIP encoder: load it with load_model(model_dir, clip=load_clip(clip_dir))")
    dataset_dir = Path(dataset_dir)
    reader = DatasetReader(dataset_dir)
    frames = reader.frames(scene_id)
    if frame is not None:
        _check_target_frame(frames, dataset_dir, scene_id, frame)
    indices = context_frame_indices(frames, frame, context_limit)
    if not len(indices):
        raise DatasetError(f"{dataset_dir}: scene {scene_id} has no usable context frames (valid pose, pinhole) to build the field from")
    field = build_scene_field(model, decode_scene_views(reader, scene_id, frames, indices, color_min_side_for(model.clip.image_size)))
    query = text_feature(model, text)
    if bev is not None:
        top = float(np.median(frames.camera_to_world[np.isin(frames.frame_index, indices), 2, 3])) if bev.top is None else bev.top
        bev = BEVWindow(bev.center, bev.yaw, top)
        heat = bev_heat(model, field, bev, query)
        background = None
        settings = {"mode": "bev", "center": list(bev.center), "yaw_deg": round(math.degrees(bev.yaw), 6), "top": round(top, 4),
                    "cell_m": model.config.bev.cell, "extent_m": model.config.bev.cell * model.config.bev.grid,
                    "orientation": "row 0 ahead of yaw, column 0 on its left"}
    else:
        target = decode_scene_views(reader, scene_id, frames, np.array([frame]), None)
        heat = view_heat(model, field, target.camera_to_world[0], target.depth_intrinsics[0], query)
        background = target.color[0]
        settings = {"mode": "view", "frame": int(frame), "rays": "through the centres of a grid split of the depth image (as in training)"}
    cells = top_cells(heat, top_count)
    out_png = Path(out_png)
    save_png(heat_picture(heat, cells, background), out_png)
    out_json = out_png.with_suffix(".json")
    summary = {
        "text": text, "dataset": str(dataset_dir), "scene_id": scene_id, **settings, "grid": list(heat.grid),
        "cell_px": cell_pixels(heat), "context_frames": indices.tolist(), "rays_with_features": int(heat.has_features.sum()),
        "score": "cosine similarity of the rendered ray feature with the text's CLIP embedding",
        "score_range": [round(float(np.nanmin(heat.scores)), 6), round(float(np.nanmax(heat.scores)), 6)] if cells else None,
        "config": model.config.name, "png": out_png.name, "top_cells": cells,
    }
    atomic_write_text(out_json, json.dumps(summary, indent=2) + "\n")
    return QueryResult(heat, cells, indices.tolist(), summary, out_png, out_json)
