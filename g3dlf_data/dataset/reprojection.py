"""Re-projection agreement: do a scene's points, camera poses and images describe the same geometry?

In: an ingested dataset (read through `g3dlf_data.dataset.reader.DatasetReader`). Out: one dict per scene with
the measure used, the frames checked and the agreement in [0, 1]; `validate_reprojection` turns low
scores into problem lines for ``g3dlf-data validate``.

How a frame is scored: every point of the scene (annotated or not, so walls occlude what lies behind
them) is projected into the frame with its ``camera_to_world`` and depth intrinsics (pinhole, or the
equirectangular mapping of `g3dlf_data.scan.geometry.equirect_rays` for panoramas). Points are
z-buffered on a grid of cells about one point spacing wide (so a surface is covered without holes):
the nearest point of a cell wins, and a winner more than the depth tolerance behind the nearest
winner of its 3x3 cell neighbourhood is dropped as seen through a gap. Each remaining winner is
compared at its own pixel:
- ``"instance"`` (frames carrying an instance image: Structured3D views, HM3D renders): a pixel counts
  when the winner or the image names an instance; it agrees when both name the same instance and the
  winner's depth agrees with the depth image. Pixels where both say "no instance" are left out, as
  walls and floor alone would otherwise score well under any pose.
- ``"depth"`` (the fallback when no sampled frame has an instance image, e.g. ScanNet): a pixel with a
  depth reading counts; it agrees when the winner's depth is within `DEPTH_TOLERANCE_M` or
  `DEPTH_TOLERANCE_RELATIVE` of the reading (z-depth or range, as the frame's ``depth_kind`` says).
A scene's agreement pools the counted pixels of its sampled frames. A correct scene scores near 1; a
wrong axis convention, a transposed rotation or a pose in another frame scores far lower.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.scan.geometry import invert_rigid, transform_points
from g3dlf_data.scan.imaging import decode_depth, decode_png_u16
from g3dlf_data.scan.scene import INSTANCE_IMAGE_BACKGROUND, UNANNOTATED, Intrinsics

DEPTH_TOLERANCE_M = 0.05
DEPTH_TOLERANCE_RELATIVE = 0.05
MIN_AGREEMENT = 0.5  # validate reports a scene below this as a problem
MAX_CELL_PX = 32
GAP_SPACINGS = 2.0  # widest hole between neighbouring surface points, in median point spacings
NEAR_QUANTILE = 0.1  # the cell size suits the nearest tenth of the surfaces the depth image sees
SPACING_SAMPLE = 2000  # points whose nearest-neighbour distance estimates the point spacing


@dataclass(frozen=True)
class FrameScore:
    """Counted and agreeing pixels of one frame under one measure."""

    frame_index: int
    measure: str
    counted: int
    agreeing: int

    @property
    def agreement(self) -> float:
        return self.agreeing / self.counted if self.counted else float("nan")


def depth_agrees(predicted: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Whether a predicted depth matches a reading (the tolerance every visibility test here uses)."""
    return np.abs(predicted - measured) <= np.maximum(DEPTH_TOLERANCE_M, DEPTH_TOLERANCE_RELATIVE * measured)


def project(
    xyz: np.ndarray, camera_to_world: np.ndarray, intrinsics: Intrinsics
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel (col, row), z-depth and range of world points; a mask of those that land in the image.

    Pinhole: OpenCV camera, pixel index = pixel coordinate (``col = floor(fx x/z + cx + 0.5)``).
    Equirectangular: camera axes = world axes, ``col = floor((lon/2π + 0.5) W)``,
    ``row = floor((0.5 − lat/π) H)`` with ``lon = atan2(x, y)``, ``lat = atan2(z, hypot(x, y))``.
    """
    cam = transform_points(invert_rigid(camera_to_world), xyz)
    distance = np.linalg.norm(cam, axis=1)
    width, height = intrinsics.width, intrinsics.height
    if intrinsics.model == "equirectangular":
        lon = np.arctan2(cam[:, 0], cam[:, 1])
        lat = np.arctan2(cam[:, 2], np.hypot(cam[:, 0], cam[:, 1]))
        col = np.floor((lon / (2 * np.pi) + 0.5) * width).astype(np.int64) % width
        row = np.minimum(np.floor((0.5 - lat / np.pi) * height).astype(np.int64), height - 1)
        return col, row, distance, distance, distance > 0
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        col = np.floor(intrinsics.fx * cam[:, 0] / z + intrinsics.cx + 0.5)
        row = np.floor(intrinsics.fy * cam[:, 1] / z + intrinsics.cy + 0.5)
    inside = (z > 0) & np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    col = np.where(inside, col, 0).astype(np.int64)
    row = np.where(inside, row, 0).astype(np.int64)
    return col, row, z, distance, inside


def point_spacing(xyz: np.ndarray, seed: int = 0) -> float:
    """Median nearest-neighbour distance of a sample of the points (metres): how dense the cloud is."""
    from scipy.spatial import cKDTree

    if len(xyz) < 2:
        return 0.0
    sample = np.random.default_rng(seed).choice(len(xyz), size=min(SPACING_SAMPLE, len(xyz)), replace=False)
    distances, _ = cKDTree(xyz).query(xyz[sample], k=2)
    return float(np.median(distances[:, 1]))


def _cell_size(intrinsics: Intrinsics, spacing: float, near_distance: float) -> int:
    """Cell side in pixels so that a surface at ``near_distance`` leaves no empty cell between its points.

    Two point spacings: randomly sampled surfaces (HM3D) leave gaps well above their median spacing.
    """
    pixels_per_radian = intrinsics.width / (2 * np.pi) if intrinsics.model == "equirectangular" else intrinsics.fx
    if not (spacing > 0 and near_distance > 0):
        return 1
    return int(np.clip(np.ceil(pixels_per_radian * GAP_SPACINGS * spacing / near_distance), 1, MAX_CELL_PX))


def visible_points(
    col: np.ndarray, row: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, cell: int
) -> np.ndarray:
    """Indices of the points that win the z-buffer of their cell and are not occluded by a neighbouring cell."""
    from scipy.ndimage import minimum_filter

    cells_x = -(-intrinsics.width // cell)
    cells_y = -(-intrinsics.height // cell)
    cell_of = (row // cell) * cells_x + col // cell
    order = np.lexsort((depth, cell_of))
    first = np.r_[True, cell_of[order][1:] != cell_of[order][:-1]]
    winners = order[first]
    zbuffer = np.full(cells_x * cells_y, np.inf)
    zbuffer[cell_of[winners]] = depth[winners]
    wrap = "wrap" if intrinsics.model == "equirectangular" else "nearest"
    nearest = minimum_filter(zbuffer.reshape(cells_y, cells_x), size=3, mode=("nearest", wrap)).reshape(-1)[
        cell_of[winners]
    ]
    return winners[depth[winners] <= nearest + np.maximum(DEPTH_TOLERANCE_M, DEPTH_TOLERANCE_RELATIVE * nearest)]


def frame_agreement(
    xyz: np.ndarray,
    instance_id: np.ndarray,
    camera_to_world: np.ndarray,
    intrinsics: Intrinsics,
    depth_m: np.ndarray,
    depth_kind: str,
    instance_image: np.ndarray | None,
    spacing: float,
    frame_index: int = -1,
) -> FrameScore:
    """Score one frame: ``"instance"`` when ``instance_image`` is given, else ``"depth"`` (see the module doc)."""
    col, row, z, distance, inside = project(xyz, camera_to_world, intrinsics)
    predicted = (distance if depth_kind == "range" else z)[inside]
    col, row, ids = col[inside], row[inside], instance_id[inside]
    measure = "depth" if instance_image is None else "instance"
    if not len(predicted):
        return FrameScore(frame_index, measure, 0, 0)
    readings = depth_m[depth_m > 0]
    cell = _cell_size(intrinsics, spacing, float(np.quantile(readings, NEAR_QUANTILE)) if readings.size else 0.0)
    keep = visible_points(col, row, predicted, intrinsics, cell)
    pixel = row[keep] * intrinsics.width + col[keep]
    measured = depth_m.reshape(-1)[pixel]
    depth_ok = (measured > 0) & depth_agrees(predicted[keep], measured)
    if instance_image is None:
        counted = measured > 0
        return FrameScore(frame_index, measure, int(counted.sum()), int((depth_ok & counted).sum()))
    seen = instance_image.reshape(-1)[pixel].astype(np.int64)
    seen[seen == INSTANCE_IMAGE_BACKGROUND] = UNANNOTATED
    mine = ids[keep]
    counted = (seen != UNANNOTATED) | (mine != UNANNOTATED)
    agrees = counted & (seen == mine) & depth_ok
    return FrameScore(frame_index, measure, int(counted.sum()), int(agrees.sum()))


def _sample(frame_indices: np.ndarray, count: int, seed: int) -> list[int]:
    """Up to ``count`` frame indices drawn without replacement, in frame order (reproducible by seed)."""
    if len(frame_indices) <= count:
        return sorted(frame_indices.tolist())
    return sorted(np.random.default_rng(seed).choice(frame_indices, size=count, replace=False).tolist())


def reprojection_agreement(
    dataset_dir: str | Path | DatasetReader, scene_id: str, sample_frames: int = 8, seed: int = 0
) -> dict:
    """Agreement of one scene: ``{scene_id, source, measure, frames_checked, pixels_compared, agreement, worst_frame,
    frames}``.

    ``measure`` is "instance" when a sampled frame has an instance image (then only those frames are
    scored), "depth" otherwise, or "none" (agreement NaN) when the scene has no posed frame or no point.
    ``frames`` maps each scored frame index to its own agreement; ``worst_frame`` is the lowest of them.
    """
    reader = dataset_dir if isinstance(dataset_dir, DatasetReader) else DatasetReader(dataset_dir)
    source = reader.scene(scene_id)["source"]
    frames = reader.frames(scene_id)
    points = reader.points(scene_id, ("x", "y", "z", "instance_id"))
    xyz = np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64)
    chosen = _sample(frames.frame_index[frames.pose_valid], sample_frames, seed)
    result = {
        "scene_id": scene_id,
        "source": source,
        "measure": "none",
        "frames_checked": 0,
        "pixels_compared": 0,
        "agreement": float("nan"),
        "worst_frame": None,
        "frames": {},
    }
    if not chosen or not len(xyz):
        return result
    payloads = reader.read_frames(scene_id, chosen, ("depth", "instance"))
    with_instance = [i for i in chosen if payloads[i]["instance"] is not None]
    spacing = point_spacing(xyz, seed)
    meta = frames.table.select(["depth_encoding", "depth_scale", "depth_kind"]).to_pylist()
    scores = []
    for index in with_instance or chosen:
        row = frames.row(index)
        intrinsics = frames.intrinsics(row, "depth")
        encoded = payloads[index]
        depth = decode_depth(encoded["depth"], meta[row]["depth_encoding"], intrinsics.width, intrinsics.height)
        instance = decode_png_u16(encoded["instance"]) if with_instance else None
        scores.append(
            frame_agreement(
                xyz,
                points["instance_id"],
                frames.camera_to_world[row],
                intrinsics,
                depth / meta[row]["depth_scale"],
                meta[row]["depth_kind"],
                instance,
                spacing,
                index,
            )
        )
    counted = sum(s.counted for s in scores)
    per_frame = {s.frame_index: round(s.agreement, 4) for s in scores if s.counted}
    result.update(
        measure=scores[0].measure,
        frames_checked=len(scores),
        pixels_compared=counted,
        frames=per_frame,
        agreement=sum(s.agreeing for s in scores) / counted if counted else float("nan"),
        worst_frame=min(per_frame, key=per_frame.get) if per_frame else None,
    )
    return result


def scene_agreements(
    dataset_dir: str | Path, sample_frames: int = 8, seed: int = 0, scene_ids: Sequence[str] | None = None
) -> list[dict]:
    """`reprojection_agreement` of every scene (or of ``scene_ids``), in scene order."""
    reader = DatasetReader(dataset_dir)
    return [
        reprojection_agreement(reader, scene_id, sample_frames, seed) for scene_id in (scene_ids or reader.scene_ids())
    ]


def validate_reprojection(
    dataset_dir: str | Path,
    problems: list[str],
    warnings: list[str],
    *,
    sample_frames: int = 8,
    seed: int = 0,
    min_agreement: float = MIN_AGREEMENT,
) -> list[dict]:
    """For ``validate``: append a problem per scene scoring below ``min_agreement`` and a warning per
    scene that could not be scored; returns the per-scene rows of `scene_agreements`."""
    rows = scene_agreements(dataset_dir, sample_frames, seed)
    report_reprojection(rows, problems, warnings, min_agreement)
    return rows


def report_reprojection(
    rows: Iterable[dict], problems: list[str], warnings: list[str], min_agreement: float = MIN_AGREEMENT
) -> None:
    """A problem per scene of ``rows`` (`reprojection_agreement`'s) scoring below ``min_agreement``, a warning
    per scene that could not be scored."""
    for r in rows:
        if r["measure"] == "none" or not r["pixels_compared"]:
            warnings.append(
                f"{r['scene_id']}: re-projection not checked (no posed frame, no point, or no point lands in a "
                "sampled frame)"
            )
        elif r["agreement"] < min_agreement:
            problems.append(
                f"{r['scene_id']}: points and frames disagree on re-projection ({r['measure']} agreement "
                f"{r['agreement']:.2f} "
                f"over {r['frames_checked']} frame(s), worst frame {r['worst_frame']} at "
                f"{r['frames'][r['worst_frame']]:.2f}; "
                f"expected >= {min_agreement}): a camera pose, axis convention or unit is likely wrong; re-ingest the "
                "scene "
                "after checking its pipeline's pose conversion"
            )
