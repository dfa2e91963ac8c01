"""The lifting baseline gives the analytic answer on a scene whose feature field is known."""

from __future__ import annotations

import math

import numpy as np
import torch

from model.evaluation.lift import lift_features, top_points
from model.evaluation.text_query import BEVWindow
from model.network.config import tiny

SIZE, GRID, DIM = 40, 4, 6
FOCAL = 20.0


def looking_down(x: float, y: float, height: float) -> np.ndarray:
    """OpenCV camera-to-world of a camera at (x, y, height) looking straight down (image rows along world -y)."""
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # camera x, y, z in world coordinates
    pose[:3, 3] = (x, y, height)
    return pose


def frames(poses: list[np.ndarray], floor_depths: list[float]):
    camera = torch.tensor([FOCAL, FOCAL, SIZE / 2 - 0.5, SIZE / 2 - 0.5, SIZE, SIZE])
    count = len(poses)
    depth = torch.stack([torch.full((SIZE, SIZE), d) for d in floor_depths])
    return {
        "depth": depth,
        "camera_to_world": torch.tensor(np.stack(poses), dtype=torch.float32),
        "depth_intrinsics": camera.repeat(count, 1),
        "image_intrinsics": camera.repeat(count, 1),
    }


def test_a_point_gets_the_mean_feature_of_the_frames_that_see_it():
    # three cameras 2 m above a floor at z = 0; frame 2's depth says something stands 1 m in front of the floor
    poses = [looking_down(0, 0, 2), looking_down(0.5, 0, 2), looking_down(0, 0, 2)]
    context = frames(poses, [2.0, 2.0, 1.0])
    per_frame = torch.tensor([[1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0, 0]])
    patches = per_frame[:, None, None, :].expand(3, GRID, GRID, DIM).contiguous()
    points = torch.tensor([[0.2, 0.1, 0.0], [0.2, 0.1, 1.5], [50.0, 0, 0], [math.nan, 0, 0]])
    features, seen = lift_features(points, patches, **context)
    # the floor point: frames 0 and 1 see it (frame 2's depth is 1 m short of it): the normalised mean of e0, e1
    assert seen.tolist() == [True, False, False, False]
    assert torch.allclose(features[0], torch.tensor([1, 1, 0, 0, 0, 0]) / math.sqrt(2), atol=1e-6)
    assert torch.all(features[1:] == 0)
    # a frame marked invalid drops out
    _, alone = lift_features(points[:1], patches, **context, frame_valid=torch.tensor([True, False, False]))
    assert alone.tolist() == [True]


def test_the_feature_is_the_patch_the_point_projects_into():
    context = frames([looking_down(0, 0, 2)], [2.0])
    patches = torch.zeros(1, GRID, GRID, GRID * GRID)
    for row in range(GRID):
        for col in range(GRID):
            patches[0, row, col, row * GRID + col] = 1.0  # patch (row, col) has feature e_{row * G + col}
    # image column u = FOCAL * x / 2 + 19.5: x = -1.5 m -> u = 4.5 (patch col 0); x = 1.5 m -> u = 34.5 (col 3);
    # camera y = -world y, so world y = 1.5 m -> v = 4.5 (patch row 0), y = -1.5 m -> row 3
    points = torch.tensor([[-1.5, 1.5, 0.0], [1.5, -1.5, 0.0], [1.5, 1.5, 0.0]])
    features, seen = lift_features(points, patches, **context)
    assert seen.all() and features.argmax(-1).tolist() == [0 * GRID + 0, 3 * GRID + 3, 0 * GRID + 3]


def test_top_points_keep_the_highest_point_of_each_cell_below_the_top():
    bev = tiny().bev
    window = BEVWindow((0.0, 0.0), math.pi / 2, top=1.0, size=(4, 4))
    xyz = np.array([[0.01, 0.01, 0.2], [0.02, 0.02, 0.7], [0.03, 0.01, 1.5], [5.0, 5.0, 0.1]])
    top = top_points(xyz, window, bev)
    filled = np.isfinite(top[..., 0])
    assert filled.sum() == 1 and np.allclose(top[filled][0], [0.02, 0.02, 0.7])
