"""The lifting baseline of `g3dlf eval`: CLIP lifted to 3D without a learned field (OpenScene-style 2D fusion).

In: world points (a view ray's or a BEV cell's surface point) and the context frames of the same scene as the
network sees them: CLIP patch features (F, G, G, D), z-depth in metres (F, H, W), OpenCV camera-to-world poses and the
depth and image cameras (fx, fy, cx, cy, width, height).
Out: `lift_features`: per point the mean CLIP patch feature over the context frames that see it (the point projects
inside the frame, in front of it, and the frame's depth there is within `VISIBILITY_TOLERANCE_M` of the point's),
L2-normalised, and whether any frame sees it. `top_points`: the surface a BEV map looks down on (per cell, the highest
scene point below the window's top), where the baseline's BEV cells are scored.

Nothing is learned or rendered: it is what the frames and depth already stored give, and what a learned field has to
beat to be worth its training.
"""

from __future__ import annotations

import numpy as np
import torch

from model.evaluation.text_query import BEVWindow
from model.network.config import BEVConfig

VISIBILITY_TOLERANCE_M = 0.1  # a frame sees a point when its depth there is this close to the point's depth
MIN_DEPTH_M = 0.002


def lift_features(
    points: torch.Tensor,
    patch_features: torch.Tensor,
    depth: torch.Tensor,
    camera_to_world: torch.Tensor,
    depth_intrinsics: torch.Tensor,
    image_intrinsics: torch.Tensor | None = None,
    frame_valid: torch.Tensor | None = None,
    tolerance: float = VISIBILITY_TOLERANCE_M,
) -> tuple[torch.Tensor, torch.Tensor]:
    """((N, D) L2-normalised mean patch feature of the frames seeing each of ``points`` (N, 3), zero where none does;
    (N,) bool whether one does). NaN points are seen by no frame. Frames are visited one at a time, so memory is
    O(N x D) whatever the frame count."""
    frames, grid, _, dim = patch_features.shape
    device = patch_features.device
    points = points.to(device, torch.float32).reshape(-1, 3)
    depth = depth.to(device, torch.float32)
    poses = camera_to_world.to(device, torch.float32)
    depth_k = depth_intrinsics.to(device, torch.float32)
    image_k = depth_k if image_intrinsics is None else image_intrinsics.to(device, torch.float32)
    valid = torch.ones(frames, dtype=torch.bool, device=device) if frame_valid is None else frame_valid.to(device)
    finite = torch.isfinite(points).all(-1)
    safe = torch.where(finite[:, None], points, torch.zeros_like(points))
    total = torch.zeros(len(points), dim, device=device)
    seen = torch.zeros(len(points), device=device)
    height, width = depth.shape[-2:]
    for f in range(frames):
        if not bool(valid[f]) or not bool(torch.isfinite(poses[f]).all()):
            continue
        camera = (safe - poses[f, :3, 3]) @ poses[f, :3, :3]  # world -> camera (R^T (p - t))
        z = camera[:, 2]
        front = finite & (z > MIN_DEPTH_M)
        z_safe = torch.where(front, z, torch.ones_like(z))
        x, y = camera[:, 0] / z_safe, camera[:, 1] / z_safe
        col = torch.round(x * depth_k[f, 0] + depth_k[f, 2]).long()
        row = torch.round(y * depth_k[f, 1] + depth_k[f, 3]).long()
        inside = front & (col >= 0) & (col < min(int(depth_k[f, 4]), width)) & (row >= 0)
        inside &= row < min(int(depth_k[f, 5]), height)
        measured = depth[f, row.clamp(0, height - 1), col.clamp(0, width - 1)]
        sees = inside & (measured > 0) & ((measured - z).abs() <= tolerance)
        u = x * image_k[f, 0] + image_k[f, 2]
        v = y * image_k[f, 1] + image_k[f, 3]
        patch_col = torch.floor((u + 0.5) / image_k[f, 4] * grid).long().clamp(0, grid - 1)
        patch_row = torch.floor((v + 0.5) / image_k[f, 5] * grid).long().clamp(0, grid - 1)
        chosen = sees.nonzero().squeeze(1)
        total[chosen] += patch_features[f, patch_row[chosen], patch_col[chosen]].float()
        seen[chosen] += 1
    mean = total / seen.clamp(min=1)[:, None]
    return torch.nn.functional.normalize(mean, dim=-1), seen > 0


def top_points(xyz: np.ndarray, window: BEVWindow, bev: BEVConfig) -> np.ndarray:
    """(rows, cols, 3) the highest of ``xyz`` (N, 3) in each cell of ``window`` at or below its top (NaN: no
    point), the surface the BEV map looks down on."""
    rows, cols = window.cells(bev)
    out = np.full((rows * cols, 3), np.nan)
    xyz = np.asarray(xyz, dtype=np.float64)
    if window.top is not None:
        xyz = xyz[xyz[:, 2] <= window.top]
    cell = np.floor(window.grid_position(xyz[:, :2], bev)).astype(np.int64)
    inside = (cell[:, 0] >= 0) & (cell[:, 0] < rows) & (cell[:, 1] >= 0) & (cell[:, 1] < cols)
    flat, xyz = cell[inside, 0] * cols + cell[inside, 1], xyz[inside]
    order = np.lexsort((-xyz[:, 2], flat))  # by cell, highest first
    first = order[np.r_[True, flat[order][1:] != flat[order][:-1]]] if len(order) else order
    out[flat[first]] = xyz[first]
    return out.reshape(rows, cols, 3)
