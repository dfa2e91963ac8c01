"""Querying a scene with language through a trained g3D-LF model: text -> heat map of rendered rays.

In: a dataset directory and scene id, a `G3DLF` with its frozen CLIP (`model.files.export.load_model(dir,
clip=load_model_clip(dir))`), a text, and where to look: a `BEVWindow` (a BEV map centred on world
(x, y); without a centre, the whole scene: a map as large as the extent of its points, rendered as BEV maps
of the model's size), or a frame index
(a novel view rendered from that frame's camera, the frame itself left out of the field).
Out: `QueryResult`: a `HeatMap` (per ray: cosine similarity of its rendered feature with the text's
CLIP embedding, and the world point it rendered), a heat-map PNG and a JSON next to it listing the
top cells with their world coordinates and the instance under each (id + category: the nearest
annotated point within `INSTANCE_RADIUS_M` of the rendered point), the paper's "querying targets with
multi-granularity language".

Steps: up to ``context_limit`` usable frames of the scene (valid pose, pinhole, the scene's usual
image sizes; evenly spread over the sequence) are decoded and encoded by CLIP into the feature field;
the BEV map's vertical rays (``bev.grid`` squared, ``bev.cell`` metres apart, from ``top`` down by
``bev.depth``) or the novel view's ``view.grid`` squared rays are rendered (pre-encoder ray features,
as ObjectNav uses them); each ray's feature is scored against the normalised end-of-text embedding.
Rays that meet no feature point within the search radius have no score (NaN; faded in the picture).

Picture: a title (text, scene, window), the map, a colour bar and a legend of the top cells. The map lies at
``map_px`` = [left, top, width, height] in the PNG and has one block of ``cell_px`` pixels per ray (map pixel
(u, v) lies in cell (v // cell_px, u // cell_px)),
inferno colours scaled from the lowest to the highest score blended over what is there, the top cells
outlined and numbered. BEV maps lie over the scene's top view (the highest point below the rays' top
in each 5 cm cell, coloured by instance as in every g3dlf picture, outlined where instances meet) and
are drawn as the network sees them: row 0 ahead of ``yaw``, column 0 on its left (the default yaw,
+90 degrees, puts world +y up and +x right). Novel views (rays through the frame's depth camera, as in
training) lie over the frame's colour image, which shares its pose. Rays without a score show what is
under them faded.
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

from g3dlf_data.dataset.reader import DatasetReader, FrameTable
from g3dlf_data.dataset.usable_frames import usable_frames
from g3dlf_data.errors import DatasetError
from g3dlf_data.inspection.pictures import (
    INK,
    color_bar,
    color_of,
    font,
    instance_colors,
    instance_edges,
    sample_top_view,
    save_png,
    side_by_side,
    stacked,
    text_panel,
    upscale,
)
from g3dlf_data.scan.scene import Intrinsics
from g3dlf_data.storage import StoragePath, as_path, atomic_write_text
from g3dlf_data.training.episodes import Views, color_min_side_for, decode_views
from model.network.config import BEVConfig
from model.network.field import FeatureField
from model.network.g3dlf import view_inputs
from model.network.render import bev_rays

if TYPE_CHECKING:
    from model.network.g3dlf import G3DLF

DEFAULT_CONTEXT_FRAMES = 30  # the reference builds a ScanNet field from 30 frames
DEFAULT_TOP_CELLS = 10
HEAT_SIDE_PX = 512
HEAT_BLEND = 0.6  # heat colour weight over the top view or the frame's colour image
NO_SCORE_FADE = 0.55  # rays without a score: what is under them, this much towards white
LABEL_INSIDE_PX = 24  # cells at least this big get their rank written inside
INSTANCE_RADIUS_M = (
    0.4  # a top cell names the nearest annotated point within this of its rendered point (as the BEV labels)
)
TOP_VIEW_CELL_M = 0.05
TOP_VIEW_LIGHTEN = 0.35  # instance colours of the top view, this much towards white, so the heat reads over them
LEGEND_WIDTH_PX = 300


@dataclass(frozen=True)
class BEVWindow:
    """Where a BEV map looks: centre (world x, y; None: the whole scene), heading (radians, counter-clockwise
    from +x; row 0 is ahead), the height its vertical rays start at (None: the context cameras' median
    height) and its size in cells (rows ahead-to-behind, columns left-to-right; None: one BEV map of the
    model's size). Larger maps are rendered as tiles of the model's size around the same centre."""

    center: tuple[float, float] | None = None
    yaw: float = math.pi / 2
    top: float | None = None
    size: tuple[int, int] | None = None

    def cells(self, bev: BEVConfig) -> tuple[int, int]:
        return self.size or (bev.grid, bev.grid)

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(forward, right) unit vectors in world xy: row 0 lies ahead, column 0 on the left."""
        return np.array([math.cos(self.yaw), math.sin(self.yaw)]), np.array([math.sin(self.yaw), -math.cos(self.yaw)])

    def grid_position(self, xy: np.ndarray, bev: BEVConfig) -> np.ndarray:
        """(..., 2) fractional (row, col) of world positions (..., 2): the inverse of `world_xy`."""
        forward, right = self.axes()
        height, width = self.cells(bev)
        offset = np.asarray(xy, dtype=np.float64) - np.asarray(self.center)
        return np.stack([height / 2 - offset @ forward / bev.cell, offset @ right / bev.cell + width / 2], -1)

    def world_xy(self, rows: np.ndarray, cols: np.ndarray, bev: BEVConfig) -> np.ndarray:
        """(..., 2) world x, y of fractional grid positions (row, col) of the map (cell centres at k + 0.5)."""
        forward, right = self.axes()
        height, width = self.cells(bev)
        ahead = (height / 2 - np.asarray(rows, dtype=np.float64)) * bev.cell
        aside = (np.asarray(cols, dtype=np.float64) - width / 2) * bev.cell
        return np.asarray(self.center) + ahead[..., None] * forward + aside[..., None] * right


def whole_scene_window(
    xyz: np.ndarray, bev: BEVConfig, yaw: float = math.pi / 2, top: float | None = None, margin_cells: int = 2
) -> BEVWindow:
    """The window centred on the scene's points with as many cells as cover their extent along the heading and
    across it (plus ``margin_cells`` on each side), made to differ from the tiles it is rendered as by an even number
    of cells, so its cells line up with theirs."""
    window = BEVWindow((0.0, 0.0), yaw, top)
    forward, right = window.axes()
    xy = np.asarray(xyz, dtype=np.float64)[:, :2]
    if not len(xy):
        raise ValueError("the scene has no points: nothing to centre a whole-scene window on")
    along, across = xy @ forward, xy @ right
    middle = ((along.min() + along.max()) / 2) * forward + ((across.min() + across.max()) / 2) * right
    size = []
    for values in (along, across):
        count = math.ceil(float(values.max() - values.min()) / bev.cell) + 2 * margin_cells
        size.append(count + (math.ceil(count / bev.grid) * bev.grid - count) % 2)
    return BEVWindow((float(middle[0]), float(middle[1])), yaw, top, (size[0], size[1]))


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


def context_frame_indices(
    frames: FrameTable, exclude: int | None = None, limit: int | None = DEFAULT_CONTEXT_FRAMES
) -> np.ndarray:
    """Usable frames (valid pose, pinhole, the scene's usual sizes) without ``exclude``, at most ``limit``
    of them evenly spread over the sequence (None or 0: all)."""
    usable = usable_frames(frames.table)
    usable = usable[usable != exclude] if exclude is not None else usable
    if limit and len(usable) > limit:
        usable = usable[np.unique(np.round(np.linspace(0, len(usable) - 1, limit)).astype(np.int64))]
    return usable


def context_height(frames: FrameTable, indices: np.ndarray) -> float:
    """The median camera height of the context frames: where BEV rays start by default."""
    return float(np.median(frames.camera_to_world[np.isin(frames.frame_index, indices), 2, 3]))


def _camera_vector(k: Intrinsics) -> list[float]:
    return [k.fx, k.fy, k.cx, k.cy, k.width, k.height]


def decode_scene_views(
    reader: DatasetReader, scene_id: str, frames: FrameTable, frame_indices: np.ndarray, color_min_side: int | None
) -> Views:
    """Decode the chosen frames (colour reduced in the DCT domain while at least ``color_min_side``)."""
    payloads = reader.read_frames(scene_id, frame_indices.tolist())
    return decode_views(frames, frame_indices.tolist(), payloads, color_min_side)


def scene_context(views: Views) -> dict[str, torch.Tensor]:
    """The network's context input of one scene (a batch of 1) from decoded views: images, depth in metres, poses
    and the depth and image cameras."""
    return {
        "images": torch.from_numpy(views.color).permute(0, 3, 1, 2).unsqueeze(0),
        "depth": torch.from_numpy(views.depth_m()).unsqueeze(0),
        "camera_to_world": torch.from_numpy(views.camera_to_world).float().unsqueeze(0),
        "depth_intrinsics": torch.tensor([[_camera_vector(k) for k in views.depth_intrinsics]]),
        "image_intrinsics": torch.tensor([[_camera_vector(k) for k in views.color_intrinsics]]),
    }


def build_scene_field(model: G3DLF, views: Views) -> FeatureField:
    """The feature field of one scene from decoded context views (CLIP patch features lifted with depth)."""
    with torch.no_grad():
        return model.build_field(scene_context(views))


def text_feature(model: G3DLF, text: str) -> torch.Tensor:
    """(D,) L2-normalised CLIP end-of-text embedding of ``text``."""
    eot = model.encode_text([text]).eot[0].float()
    return eot / torch.linalg.vector_norm(eot).clamp(min=1e-7)


def _scores(features: torch.Tensor, has_features: torch.Tensor, text: torch.Tensor) -> np.ndarray:
    scores = (features.float() @ text.to(features.device)).cpu().numpy().astype(np.float32)
    return np.where(has_features.cpu().numpy(), scores, np.nan)


@dataclass
class BEVMap:
    """The rendered rays of a BEV window: per cell its feature, the world point it rendered and whether it met any
    feature point."""

    features: torch.Tensor  # (H, W, D) float32 L2-normalised ray features (zero where none)
    world: np.ndarray  # (H, W, 3) float64 (NaN where none)
    has_features: np.ndarray  # (H, W) bool

    def heat(self, text: torch.Tensor) -> HeatMap:
        """The map scored against a (D,) normalised text feature."""
        return HeatMap(
            "bev", _scores(self.features, torch.from_numpy(self.has_features), text), self.world, self.has_features
        )


def render_bev_map(model: G3DLF, field: FeatureField, window: BEVWindow) -> BEVMap:
    """Render the rays of the BEV map of ``window``: BEV maps of the model's size tile it around its centre and
    the window's cells are cut from their middle; a cell's world point is its centre at the rendered depth below
    ``top``."""
    bev = model.config.bev
    side = bev.grid
    rows, cols = window.cells(bev)
    tiles = (math.ceil(rows / side), math.ceil(cols / side))
    tiled = BEVWindow(window.center, window.yaw, window.top, (tiles[0] * side, tiles[1] * side))
    features = torch.zeros(*tiled.size, model.config.feature_dim)
    world = np.full((*tiled.size, 3), np.nan)
    has_features = np.zeros(tiled.size, bool)
    yaw = torch.tensor([window.yaw], dtype=torch.float32)
    top = torch.tensor([window.top], dtype=torch.float32)
    for tile_row in range(tiles[0]):
        for tile_col in range(tiles[1]):
            center = torch.from_numpy(
                tiled.world_xy(np.array([(tile_row + 0.5) * side]), np.array([(tile_col + 0.5) * side]), bev)
            ).float()
            with torch.no_grad():
                rendered = model.render_bev_rays(field, {"center": center, "yaw": yaw, "top": top})
            has = rendered.has_features[0].cpu().numpy()
            xy = bev_rays(center, yaw, top, bev)[0, :, 0, :2].double().numpy()
            z = window.top - rendered.depth[0].double().cpu().numpy()
            block = np.s_[tile_row * side : (tile_row + 1) * side, tile_col * side : (tile_col + 1) * side]
            features[block] = rendered.features[0].float().cpu().reshape(side, side, -1)
            world[block] = np.where(has[:, None], np.column_stack([xy, z]), np.nan).reshape(side, side, 3)
            has_features[block] = has.reshape(side, side)
    first_row, first_col = (tiled.size[0] - rows) // 2, (tiled.size[1] - cols) // 2
    crop = np.s_[first_row : first_row + rows, first_col : first_col + cols]
    return BEVMap(features[crop], world[crop], has_features[crop])


def bev_heat(model: G3DLF, field: FeatureField, window: BEVWindow, text: torch.Tensor) -> HeatMap:
    """The rays of the BEV map of ``window`` (`render_bev_map`) scored against ``text``."""
    return render_bev_map(model, field, window).heat(text)


def view_heat(
    model: G3DLF, field: FeatureField, camera_to_world: np.ndarray, intrinsics: Intrinsics, text: torch.Tensor
) -> HeatMap:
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
    return HeatMap(
        "view",
        _scores(rendered.features[0], has, text).reshape(side, side),
        world.reshape(side, side, 3),
        has.cpu().numpy().reshape(side, side),
    )


def top_cells(heat: HeatMap, count: int = DEFAULT_TOP_CELLS) -> list[dict[str, Any]]:
    """The ``count`` best-scoring cells (rays with features only), best first: rank, row, col, score, world xyz."""
    flat = np.where(heat.has_features, heat.scores, -np.inf).reshape(-1)
    return cell_records(heat, np.argsort(-flat, kind="stable")[: min(count, int(heat.has_features.sum()))])


def cell_records(heat: HeatMap, flat_indices: np.ndarray) -> list[dict[str, Any]]:
    """The cells at ``flat_indices`` (into the flattened grid), in that order: rank, row, col, score, world xyz."""
    rows, cols = np.unravel_index(flat_indices, heat.grid)
    return [
        {
            "rank": rank + 1,
            "row": int(r),
            "col": int(c),
            "score": round(float(heat.scores[r, c]), 6),
            "world": [round(float(v), 4) for v in heat.world[r, c]],
        }
        for rank, (r, c) in enumerate(zip(rows, cols))
    ]


@dataclass
class ScenePoints:
    """What the picture and the instance names need of a scene: its points (world xyz, instance id) and categories."""

    xyz: np.ndarray  # (N, 3) float64
    instance_id: np.ndarray  # (N,) int32, -1 unannotated
    categories: dict[int, str]

    @classmethod
    def read(cls, reader: DatasetReader, scene_id: str) -> ScenePoints:
        points = reader.points(scene_id)
        xyz = np.column_stack([points[c] for c in ("x", "y", "z")]).astype(np.float64)
        return cls(
            xyz, points["instance_id"], {int(i["instance_id"]): i["category"] for i in reader.instances(scene_id)}
        )

    def instances_at(self, world: np.ndarray, radius: float = INSTANCE_RADIUS_M) -> np.ndarray:
        """(N,) int64 instance of each world point (N, 3): that of the nearest annotated point within ``radius``,
        -1 where there is none (or the point is NaN)."""
        from scipy.spatial import cKDTree

        world = np.asarray(world, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(world), -1, dtype=np.int64)
        annotated = self.instance_id >= 0
        finite = np.isfinite(world).all(1)
        if not annotated.any() or not finite.any():
            return out
        distance, index = cKDTree(self.xyz[annotated]).query(world[finite], distance_upper_bound=radius)
        found = np.isfinite(distance)
        ids = np.full(len(distance), -1, dtype=np.int64)
        ids[found] = self.instance_id[annotated][index[found]]
        out[finite] = ids
        return out

    def name_instances(self, cells: list[dict[str, Any]], radius: float = INSTANCE_RADIUS_M) -> None:
        """Add ``instance`` ({instance_id, category}, or None) to each cell: the nearest annotated point within
        ``radius``."""
        found = self.instances_at(np.array([c["world"] for c in cells]), radius) if cells else []
        for cell, instance in zip(cells, found):
            cell["instance"] = (
                None
                if instance < 0
                else {"instance_id": int(instance), "category": self.categories.get(int(instance), "?")}
            )


def instances_under(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The instances the top cells name, best first: instance id, category, ranks of its cells, best score."""
    named: dict[int, dict[str, Any]] = {}
    for cell in cells:
        if cell.get("instance"):
            entry = named.setdefault(
                cell["instance"]["instance_id"], {**cell["instance"], "ranks": [], "best_score": cell["score"]}
            )
            entry["ranks"].append(cell["rank"])
    return list(named.values())


def cell_pixels(heat: HeatMap) -> int:
    """Pixels per cell side in the picture: the map is about HEAT_SIDE_PX wide (whole-scene maps: its longer side)."""
    return max(1, HEAT_SIDE_PX // max(heat.grid))


def bev_background(
    points: ScenePoints, window: BEVWindow, bev: BEVConfig, shape: tuple[int, int], factor: int
) -> np.ndarray:
    """(H, W, 3) uint8 top view of the scene under a BEV map's pixels: instance colours (lightened) of the highest point
    below the rays' top, with dark outlines where instances meet."""
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]]
    world = window.world_xy((rows + 0.5) / factor, (cols + 0.5) / factor, bev)
    below = points.xyz[:, 2] <= window.top
    colors, instance = sample_top_view(
        points.xyz[below],
        instance_colors(points.instance_id[below]),
        points.instance_id[below],
        world,
        cell_m=TOP_VIEW_CELL_M,
    )
    colors = np.round(colors * (1.0 - TOP_VIEW_LIGHTEN) + 255.0 * TOP_VIEW_LIGHTEN).astype(np.uint8)
    colors[instance_edges(instance)] = INK
    return colors


def heat_picture(
    heat: HeatMap,
    cells: list[dict[str, Any]],
    background: np.ndarray | None = None,
    labels: list[tuple[float, float, str]] = (),
) -> Image.Image:
    """(H * cell_px, W * cell_px) RGB map: inferno heat blended over ``background`` (an RGB image of any size:
    the top view or the frame; None: plain grey), rays without a score showing the background faded, the top
    cells outlined and numbered, and ``labels`` (x, y pixel, text: the named instances) written on it."""
    import cv2

    valid = heat.has_features
    low, high = score_range(heat)
    level = np.nan_to_num((heat.scores - low) / max(high - low, 1e-12), nan=0.0)
    colors = heat_colors(level)
    factor = cell_pixels(heat)
    picture = np.asarray(upscale(np.ascontiguousarray(colors), factor), dtype=np.float32)
    height, width = picture.shape[:2]
    under = (
        np.full((height, width, 3), 170.0, np.float32)
        if background is None
        else cv2.resize(background, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
    )
    scored = np.repeat(np.repeat(valid, factor, 0), factor, 1)[..., None]
    faded = under * (1.0 - NO_SCORE_FADE) + 255.0 * NO_SCORE_FADE
    picture = np.where(scored, picture * HEAT_BLEND + under * (1.0 - HEAT_BLEND), faded)
    image = Image.fromarray(np.round(picture).astype(np.uint8))
    draw = ImageDraw.Draw(image)
    face = font(12)
    for cell in cells:
        x, y = (cell["col"] + 0.5) * factor, (cell["row"] + 0.5) * factor
        if factor >= LABEL_INSIDE_PX:  # big cells: outline and number inside
            half = factor / 2 - 1
            draw.rectangle([x - half, y - half, x + half, y + half], outline=(255, 255, 255), width=2)
            draw.text(
                (x, y), str(cell["rank"]), fill=INK, font=face, anchor="mm", stroke_width=2, stroke_fill=(255, 255, 255)
            )
        else:  # small cells: a ring around the cell, the number beside it
            radius = max(factor, 5)
            draw.ellipse([x - radius, y - radius, x + radius, y + radius], outline=(255, 255, 255), width=1)
            draw.text(
                (x + radius + 1, y - radius),
                str(cell["rank"]),
                fill=INK,
                font=face,
                anchor="ls",
                stroke_width=2,
                stroke_fill=(255, 255, 255),
            )
    placed: list[tuple[float, float, float, float]] = []
    for x, y, label in labels:  # moved down a line while they would cover one already written
        box = draw.textbbox((x, y), label, font=font(13), anchor="mm", stroke_width=3)
        while any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in placed):
            y += box[3] - box[1]
            box = draw.textbbox((x, y), label, font=font(13), anchor="mm", stroke_width=3)
        placed.append(box)
        draw.text((x, y), label, fill=(255, 255, 255), font=font(13), anchor="mm", stroke_width=3, stroke_fill=INK)
    return image


def instance_labels(
    points: ScenePoints, cells: list[dict[str, Any]], window: BEVWindow, bev: BEVConfig, factor: int
) -> list[tuple[float, float, str]]:
    """(x, y pixel, "id category") at the top-view centre (mean of the points below the rays' top) of each instance the
    top
    cells name, for a BEV map of ``factor`` pixels per cell."""
    out = []
    for entry in instances_under(cells):
        mine = (points.instance_id == entry["instance_id"]) & (points.xyz[:, 2] <= window.top)
        if mine.any():
            row, col = window.grid_position(points.xyz[mine, :2].mean(0), bev) * factor
            out.append((float(col), float(row), f"{entry['instance_id']} {entry['category']}"))
    return out


def score_range(heat: HeatMap) -> tuple[float, float]:
    """(lowest, highest) score of the rays with features; (0, 1) when none has any."""
    return (float(np.nanmin(heat.scores)), float(np.nanmax(heat.scores))) if heat.has_features.any() else (0.0, 1.0)


def heat_colors(level: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB inferno colours of levels in [0, 1]."""
    import cv2

    index = np.round(np.clip(level, 0.0, 1.0) * 255).astype(np.uint8)
    return np.ascontiguousarray(
        cv2.applyColorMap(index.reshape(-1, 1), cv2.COLORMAP_INFERNO)[:, 0, ::-1].reshape(*index.shape, 3)
    )


def query_picture(
    heat: HeatMap,
    cells: list[dict[str, Any]],
    title: str,
    background: np.ndarray | None,
    labels: list[tuple[float, float, str]] = (),
) -> tuple[Image.Image, list[int]]:
    """The map (`heat_picture`) under a title, with a colour bar of the score range and a legend naming the top cells;
    and where the map lies in it: [left, top, width, height] pixels."""
    low, high = score_range(heat)
    heat_map = heat_picture(heat, cells, background, labels)
    bar = color_bar(heat_colors(np.linspace(1.0, 0.0, heat_map.height)), high, low, "score")
    legend: list = []
    for cell in cells:
        named = cell.get("instance")
        label = (
            f"{named['category']} (instance {named['instance_id']})"
            if named
            else f"no instance within {INSTANCE_RADIUS_M:g} m"
        )
        legend.append(
            (f"#{cell['rank']}   {cell['score']:.3f}   {label}", color_of(named["instance_id"]) if named else None)
        )
    if not cells:
        legend.append("no ray met a feature point")
    legend += [
        "",
        "score: cosine similarity of the ray's rendered feature with the text's CLIP embedding",
        "faded: rays without feature points",
    ]
    panel = text_panel(legend, LEGEND_WIDTH_PX, title="top cells: score, instance under it")
    body = side_by_side([heat_map, bar, panel])
    header = text_panel([title], body.width, size=15)
    return stacked([header, body], gap=4), [0, header.height + 4, heat_map.width, heat_map.height]


def _check_target_frame(frames: FrameTable, dataset_dir: StoragePath, scene_id: str, frame_index: int) -> None:
    """Refuse novel-view frames that are absent or cannot frame a view."""
    hit = np.flatnonzero(frames.frame_index == frame_index)
    if not len(hit):
        raise DatasetError(
            f"{dataset_dir}: scene {scene_id} has no frame {frame_index} "
            f"(frames {int(frames.frame_index.min())}..{int(frames.frame_index.max())})"
        )
    row = int(hit[0])
    if not frames.pose_valid[row] or frames.intrinsics(row, "color").model != "pinhole":
        raise DatasetError(
            f"{dataset_dir}: scene {scene_id} frame {frame_index} has no valid pose or is not a pinhole view; "
            "pick another frame"
        )


def run_query(
    dataset_dir: str | StoragePath,
    scene_id: str,
    model: G3DLF,
    text: str,
    out_png: str | Path,
    *,
    bev: BEVWindow | None = None,
    frame: int | None = None,
    context_limit: int | None = DEFAULT_CONTEXT_FRAMES,
    top_count: int = DEFAULT_TOP_CELLS,
) -> QueryResult:
    """Build the scene's field, render the BEV map of ``bev`` (without a centre, or with neither ``bev`` nor ``frame``:
    the whole scene) or the novel view of ``frame``, score every ray against ``text``, write the heat-map PNG and
    ``out_png`` with suffix ``.json`` (the settings, the top cells and the instances under them)."""
    if bev is not None and frame is not None:
        raise ValueError(
            "give at most one of bev= (a BEVWindow) or frame= (a frame index); neither queries the whole scene"
        )
    if model.clip is None:
        raise ValueError(
            "the model has no CLIP encoder: load it with load_model(model_dir, clip=load_model_clip(model_dir))"
        )
    dataset_dir = as_path(dataset_dir)
    reader = DatasetReader(dataset_dir)
    frames = reader.frames(scene_id)
    if frame is not None:
        _check_target_frame(frames, dataset_dir, scene_id, frame)
    indices = context_frame_indices(frames, frame, context_limit)
    if not len(indices):
        raise DatasetError(
            f"{dataset_dir}: scene {scene_id} has no usable context frames (valid pose, pinhole) to build the field "
            "from"
        )
    points = ScenePoints.read(reader, scene_id)
    field = build_scene_field(
        model, decode_scene_views(reader, scene_id, frames, indices, color_min_side_for(model.clip.image_size))
    )
    query = text_feature(model, text)
    config = model.config.bev
    if frame is None:
        bev = bev or BEVWindow()
        top = context_height(frames, indices) if bev.top is None else bev.top
        whole = bev.center is None
        if whole and not len(points.xyz):
            raise DatasetError(
                f"{dataset_dir}: scene {scene_id} has no points to frame a whole-scene query; pass --bev X Y or "
                "--frame N"
            )
        bev = (
            whole_scene_window(points.xyz, config, bev.yaw, top)
            if whole
            else BEVWindow(bev.center, bev.yaw, top, bev.size)
        )
        where = "whole scene" if whole else "BEV map"
        heat = bev_heat(model, field, bev, query)
        factor = cell_pixels(heat)
        background = bev_background(points, bev, config, (heat.grid[0] * factor, heat.grid[1] * factor), factor)
        extent = [n * config.cell for n in bev.cells(config)]
        settings = {
            "mode": "bev",
            "window": "whole scene" if whole else "centred",
            "center": [round(v, 4) for v in bev.center],
            "yaw_deg": round(math.degrees(bev.yaw), 6),
            "top": round(top, 4),
            "cells": list(bev.cells(config)),
            "cell_m": config.cell,
            "extent_m": [round(v, 4) for v in extent],
            "orientation": "row 0 ahead of yaw, column 0 on its left",
        }
        title = (
            f'"{text}"  |  {scene_id}  |  {where}: centre ({bev.center[0]:.2f}, {bev.center[1]:.2f}), {extent[0]:.1f} '
            f"x {extent[1]:.1f} m, "
            f"yaw {math.degrees(bev.yaw):.1f} deg, rays down from z {top:.2f} m, cells {config.cell:g} m"
        )
    else:
        target = decode_scene_views(reader, scene_id, frames, np.array([frame]), None)
        heat = view_heat(model, field, target.camera_to_world[0], target.depth_intrinsics[0], query)
        background = target.color[0]
        settings = {
            "mode": "view",
            "frame": int(frame),
            "rays": "through the centres of a grid split of the depth image (as in training)",
        }
        title = f'"{text}"  |  {scene_id}  |  novel view from frame {frame}, {heat.grid[0]}x{heat.grid[1]} rays'
    cells = top_cells(heat, top_count)
    points.name_instances(cells)
    labels = (
        instance_labels(points, cells, bev, config, cell_pixels(heat)) if frame is None else []
    )  # views: the legend names them
    out_png = Path(out_png)
    picture, map_box = query_picture(heat, cells, title, background, labels)
    save_png(picture, out_png)
    out_json = out_png.with_suffix(".json")
    summary = {
        "text": text,
        "dataset": str(dataset_dir),
        "scene_id": scene_id,
        **settings,
        "grid": list(heat.grid),
        "cell_px": cell_pixels(heat),
        "map_px": map_box,
        "context_frames": indices.tolist(),
        "rays_with_features": int(heat.has_features.sum()),
        "score": "cosine similarity of the rendered ray feature with the text's CLIP embedding",
        "score_range": [round(v, 6) for v in score_range(heat)] if cells else None,
        "config": model.config.name,
        "png": out_png.name,
        "top_cells": cells,
        "instance_rule": f"nearest annotated point within {INSTANCE_RADIUS_M:g} m of the cell's rendered world point",
        "instances_under_top_cells": instances_under(cells),
    }
    atomic_write_text(out_json, json.dumps(summary, indent=2) + "\n")
    return QueryResult(heat, cells, indices.tolist(), summary, out_png, out_json)
