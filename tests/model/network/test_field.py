"""Feature field: patch lifting in our camera conventions, camera-relative azimuths, growth, true-distance k-NN."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.network.field import FeatureField, FeaturePoints, VoxelHash, lift_patches


def camera_pose(position, yaw: float) -> torch.Tensor:
    """OpenCV camera at ``position`` looking horizontally along heading ``yaw``."""
    forward = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
    right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0])
    pose = torch.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = (
        right,
        torch.tensor([0.0, 0.0, -1.0]),
        forward,
        torch.tensor(position),
    )
    return pose


def brute_force_knn(points, point_batch, queries, query_batch, k, radius):
    """float64 numpy reference: k nearest of the same scene strictly within radius."""
    d = np.linalg.norm(queries[:, None, :].astype(np.float64) - points[None].astype(np.float64), axis=-1)
    d[query_batch[:, None] != point_batch[None]] = np.inf
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    dist = np.take_along_axis(d, order, 1)
    order[dist >= radius] = -1
    dist[dist >= radius] = np.inf
    return dist, order


def test_lift_patches_places_points_with_depth_pose_and_intrinsics():
    # 2x2 patch grid over an 8x6 depth map; camera at (1, 2, 1.5) looking along +y (yaw 90 deg)
    pose = camera_pose([1.0, 2.0, 1.5], math.pi / 2)
    k = torch.tensor([4.0, 4.0, 3.5, 2.5, 8.0, 6.0])
    depth = torch.full((6, 8), 2.0)
    depth[4, 5:7] = 0.0  # where the bottom-right patch's centre ray lands: a hole
    features = torch.arange(4 * 3, dtype=torch.float32).view(1, 1, 2, 2, 3)
    points = lift_patches(features, depth.view(1, 1, 6, 8), pose.view(1, 1, 4, 4), k.view(1, 1, 6))
    assert len(points.xyz) == 3  # the hole gives no point
    # patch (0, 0): centre pixel u = 0.25 * 8 - 0.5 = 1.5, v = 0.25 * 6 - 0.5 = 1.0
    x_cam, y_cam = (1.5 - 3.5) / 4 * 2.0, (1.0 - 2.5) / 4 * 2.0
    # heading +y: camera x (right) = world +x, camera y (down) = world -z, camera z = world +y
    expected = torch.tensor([1.0 + x_cam, 2.0 + 2.0, 1.5 - y_cam])
    torch.testing.assert_close(points.xyz[0], expected)
    torch.testing.assert_close(points.features[0], features[0, 0, 0, 0])
    torch.testing.assert_close(points.features[2], features[0, 0, 1, 0])  # patch (1, 0); (1, 1) was the hole
    # regional size: z * (image width / patch grid) / fx = 2 * 4 / 4
    torch.testing.assert_close(points.scale, torch.full((3,), 2.0))
    assert torch.all(points.batch == 0)


def test_azimuths_are_relative_to_the_camera_not_the_world_origin():
    # camera far from the origin at (5, 5, 1) looking along +x: the centre patch is seen straight ahead (azimuth 0);
    # the world-origin azimuth of that point (the reference's bug) would be about 40 degrees
    pose = camera_pose([5.0, 5.0, 1.0], 0.0)
    k = torch.tensor([10.0, 10.0, 10.0, 10.0, 21.0, 21.0])
    depth = torch.full((1, 1, 21, 21), 3.0)
    points = lift_patches(torch.zeros(1, 1, 3, 3, 2), depth, pose.view(1, 1, 4, 4), k.view(1, 1, 6))
    centre = points.azimuth.view(3, 3)[1, 1]
    assert abs(float(centre)) < 1e-6
    torch.testing.assert_close(points.xyz.view(3, 3, 3)[1, 1], torch.tensor([8.0, 5.0, 1.0]))
    # left column: looking left of the heading = counter-clockwise = positive azimuth
    left = points.azimuth.view(3, 3)[1, 0]
    x_offset = ((0.5 / 3) * 21 - 0.5 - 10.0) / 10.0  # camera x of the left patch centre (z = 1)
    assert float(left) == pytest.approx(math.atan2(-x_offset, 1.0), abs=1e-6) and float(left) > 0


def test_lift_respects_frame_validity_image_intrinsics_and_batches():
    pose = camera_pose([0.0, 0.0, 1.0], 0.0)
    poses = torch.stack([pose, pose, torch.full((4, 4), float("nan"))]).view(1, 3, 4, 4).repeat(2, 1, 1, 1)
    depth_k = torch.tensor([5.0, 5.0, 4.5, 4.5, 10.0, 10.0]).expand(2, 3, 6)
    image_k = torch.tensor([20.0, 20.0, 19.5, 19.5, 40.0, 40.0]).expand(2, 3, 6)  # same field of view, 4x the pixels
    depth = torch.full((2, 3, 10, 10), 1.5)
    valid = torch.tensor([[True, False, True], [True, True, True]])
    points = lift_patches(torch.randn(2, 3, 2, 2, 4), depth, poses, depth_k, image_k, valid)
    # scene 0: frame 1 invalid, frame 2 has a NaN pose -> 4 points; scene 1: frames 0, 1 -> 8 points
    assert torch.bincount(points.batch).tolist() == [4, 8]
    # regional size uses the CLIP image's intrinsics: z * (40 / 2) / 20
    torch.testing.assert_close(points.scale, torch.full((12,), 1.5))
    with pytest.raises(ValueError, match="depth map size 10 x 10"):
        lift_patches(torch.randn(2, 3, 2, 2, 4), depth, poses, image_k)


def test_field_grows_frame_by_frame_and_drops_stale_indices():
    field = FeatureField(batch_size=2, feature_dim=3)
    first = FeaturePoints(
        torch.ones(2, 3), torch.tensor([[0.0, 0, 0], [5.0, 0, 0]]), torch.zeros(2), torch.ones(2), torch.tensor([0, 1])
    )
    field.add(first)
    near = field.neighbours(torch.tensor([[0.1, 0, 0]]), torch.tensor([0]), 2, 0.5)
    assert near.index.tolist() == [[0, -1]]
    second = FeaturePoints(
        torch.zeros(1, 3), torch.tensor([[0.0, 0.3, 0]]), torch.zeros(1), torch.ones(1), torch.tensor([0])
    )
    field.add(second)
    assert len(field) == 3 and field.points_per_scene().tolist() == [2, 1]
    near = field.neighbours(torch.tensor([[0.1, 0, 0]]), torch.tensor([0]), 2, 0.5)
    assert near.index.tolist() == [[0, 2]]
    torch.testing.assert_close(near.distance, torch.tensor([[0.1, math.hypot(0.1, 0.3)]]))
    with pytest.raises(ValueError, match="scene 5"):
        field.add(first._replace(batch=torch.tensor([0, 5])))


@pytest.mark.parametrize("max_candidates", [2_000_000, 500])
def test_knn_matches_brute_force_with_true_distances(max_candidates):
    rng = np.random.default_rng(0)
    uniform = rng.uniform([-1, -2, 0], [3, 2, 2], (1500, 3))
    cluster = np.full((300, 3), 0.7) + rng.normal(0, 0.01, (300, 3))  # a dense cluster: skewed candidate counts
    points = np.concatenate([uniform, cluster]).astype(np.float32)
    point_batch = rng.integers(0, 2, len(points))
    queries = rng.uniform([-1.5, -2.5, -0.5], [3.5, 2.5, 2.5], (800, 3)).astype(np.float32)
    queries[:100] = 0.7 + rng.normal(0, 0.05, (100, 3))
    query_batch = rng.integers(0, 2, len(queries))
    index = VoxelHash(torch.from_numpy(points), torch.from_numpy(point_batch), 0.5, max_candidates)
    found = index.query(torch.from_numpy(queries), torch.from_numpy(query_batch), 4, 0.5)
    dist, order = brute_force_knn(points, point_batch, queries, query_batch, 4, 0.5)
    np.testing.assert_allclose(found.distance.numpy(), dist, rtol=0, atol=1e-5)
    assert (found.index.numpy() == order).mean() > 0.999  # only exact float ties may swap
    assert np.isfinite(dist).any(1).sum() > 300  # the test covers many hits ...
    assert (~np.isfinite(dist)).all(1).sum() > 50  # ... and many empty queries


def test_radius_means_metres_and_squared_mode_reproduces_the_reference():
    field = FeatureField(batch_size=1, feature_dim=1)
    field.add(
        FeaturePoints(
            torch.zeros(1, 1),
            torch.tensor([[0.0, 0.0, 0.0]]),
            torch.zeros(1),
            torch.ones(1),
            torch.zeros(1, dtype=torch.long),
        )
    )
    queries = torch.tensor([[0.49, 0.0, 0.0], [0.51, 0.0, 0.0], [0.6, 0.0, 0.0], [0.8, 0.0, 0.0]])
    batch = torch.zeros(4, dtype=torch.long)
    found = field.neighbours(queries, batch, 1, 0.5)
    torch.testing.assert_close(found.distance[:1, 0], torch.tensor([0.49]))
    assert found.index[:, 0].tolist() == [0, -1, -1, -1]
    assert field.occupied(queries, batch, 0.5).tolist() == [True, False, False, False]
    # reference: squared distance to the 0.1 m voxel corner compared with 0.5, i.e. reach sqrt(0.5) = 0.707 m
    assert field.occupied(queries, batch, 0.5, "squared").tolist() == [True, True, True, False]
    with pytest.raises(ValueError, match="exceeds the radius 0.4 this VoxelHash was built for"):
        VoxelHash(field.points.xyz, field.points.batch, 0.4).query(queries, batch, 1, 0.5)


def test_empty_field_finds_nothing():
    field = FeatureField(batch_size=1, feature_dim=2)
    found = field.neighbours(torch.rand(5, 3), torch.zeros(5, dtype=torch.long), 3, 0.5)
    assert found.index.shape == (5, 3) and torch.all(found.index == -1) and torch.all(torch.isinf(found.distance))
