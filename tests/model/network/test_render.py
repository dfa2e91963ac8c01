"""Rendering: ray layouts, neighbour descriptors, MLP shapes, sparse sampling and both compositing rules vs hand
computations."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from model.network.config import MLPConfig, paper, tiny
from model.network.field import FeatureField, FeaturePoints
from model.network.render import (
    FieldMLP,
    Rays,
    bev_rays,
    bev_weights,
    camera_rays,
    composite,
    neighbour_descriptors,
    panorama_rays,
    render_view,
    view_weights,
    yaw_of,
)


def softplus(x):
    return np.log1p(np.exp(x))


def test_volume_rendering_weights_match_a_hand_computed_three_sample_ray():
    raw = np.array([0.5, 1.0, -0.2])
    features = np.array([[1.0, 0.0], [0.0, 2.0]])  # the two evaluated samples
    index = np.array([10, 20, 30])  # sample 30 is the last of 31: it would get delta 1e10, but it is empty
    depth_of_sample = np.linspace(0, 3, 31)
    sigma = np.array([softplus(0.5), softplus(1.0), 0.0])
    alpha = 1 - np.exp(-sigma * 0.1)
    transmittance = np.array([1.0, 1 - alpha[0] + 1e-10, (1 - alpha[0] + 1e-10) * (1 - alpha[1] + 1e-10)])
    weights = alpha * transmittance
    feature = weights[0] * features[0] + weights[1] * features[1]
    feature /= np.linalg.norm(feature)
    depth = (weights * depth_of_sample[index]).sum() / weights.sum()

    evaluated = torch.tensor([[True, True, False]])
    got_weights, got_sigma = view_weights(
        torch.tensor(raw, dtype=torch.float32)[None], evaluated, torch.tensor(index)[None], 31, 0.1
    )
    np.testing.assert_allclose(got_weights[0].numpy(), weights, rtol=1e-5)
    np.testing.assert_allclose(got_sigma[0].numpy(), sigma, rtol=1e-5)
    kept_depth = torch.tensor(depth_of_sample[index], dtype=torch.float32)[None]
    got_feature, got_depth = composite(
        got_weights, kept_depth, torch.tensor([0, 0]), torch.tensor([0, 1]), torch.tensor(features, dtype=torch.float32)
    )
    np.testing.assert_allclose(got_feature[0].numpy(), feature, rtol=1e-5)
    assert float(got_depth[0]) == pytest.approx(depth, rel=1e-5)


def test_the_last_sample_of_a_ray_absorbs_what_is_left():
    weights, _ = view_weights(torch.tensor([[0.0, 0.0]]), torch.tensor([[True, True]]), torch.tensor([[3, 4]]), 5, 1.0)
    first_alpha = 1 - math.exp(-math.log(2.0))  # softplus(0) = log 2, delta 1
    torch.testing.assert_close(weights, torch.tensor([[first_alpha, 1 - first_alpha + 1e-10]]))


def test_bev_softmax_over_evaluated_samples_only():
    raw = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    evaluated = torch.tensor([[True, False, True], [False, False, False]])
    weights = bev_weights(raw, evaluated)
    e1, e3 = math.exp(1.0), math.exp(3.0)
    torch.testing.assert_close(weights[0], torch.tensor([e1, 0.0, e3]) / (e1 + e3))
    assert torch.all(weights[1] == 0)
    feature, depth = composite(
        weights,
        torch.tensor([[0.0, 0.5, 1.0]] * 2),
        torch.tensor([0, 0]),
        torch.tensor([0, 2]),
        torch.tensor([[1.0, 0.0], [0.0, 1.0]]),
    )
    torch.testing.assert_close(feature[0], torch.tensor([e1, e3]) / math.hypot(e1, e3))
    assert float(depth[0]) == pytest.approx(e3 / (e1 + e3))
    assert torch.all(feature[1] == 0) and float(depth[1]) == 0.0


def test_neighbour_descriptors_are_yaw_aligned_offsets_relative_angles_and_scale():
    field = FeatureField(batch_size=1, feature_dim=2)
    field.add(
        FeaturePoints(
            torch.tensor([[3.0, 4.0]]),
            torch.tensor([[1.3, 1.4, 0.8]]),
            torch.tensor([1.0]),
            torch.tensor([0.7]),
            torch.zeros(1, dtype=torch.long),
        )
    )
    features, descriptors = neighbour_descriptors(
        field,
        torch.tensor([[0, -1]]),
        torch.tensor([[1.0, 1.0, 1.0]]),
        torch.tensor([0.25]),
        torch.tensor([math.pi / 2]),
        invalid_offset=10.0,
    )
    # heading +y: right = +x, forward = +y, up = +z
    expected = torch.tensor([0.3, 0.4, -0.2, math.sin(0.75), math.cos(0.75), 0.7])
    torch.testing.assert_close(descriptors[0, 0], expected)
    torch.testing.assert_close(descriptors[0, 1], torch.tensor([10.0, 10.0, 10.0, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(features[0], torch.tensor([[3.0, 4.0], [0.0, 0.0]]))


def test_camera_rays_pass_through_grid_cell_centres():
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # looking along +x, z up
    pose[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    rays = camera_rays(pose[None], torch.tensor([[2.0, 2.0, 1.5, 1.5, 4.0, 4.0]]), grid=2)
    # cell centres u, v in {0.5, 2.5}: camera x, y in {-0.5, 0.5}; row-major from the top-left
    camera = torch.tensor([[-0.5, -0.5, 1.0], [0.5, -0.5, 1.0], [-0.5, 0.5, 1.0], [0.5, 0.5, 1.0]])
    torch.testing.assert_close(rays.directions[0], camera @ pose[:3, :3].T)
    torch.testing.assert_close(rays.directions[0, 0], torch.tensor([1.0, 0.5, 0.5]))  # top-left: left (+y) and up
    torch.testing.assert_close(rays.origins[0], pose[:3, 3].expand(4, 3))
    assert float(rays.yaw[0]) == pytest.approx(0.0)


def test_panorama_turns_the_camera_in_place_in_30_degree_steps():
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pose[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    k = torch.tensor([[2.0, 2.0, 1.5, 1.5, 4.0, 4.0]])
    rays = panorama_rays(pose[None], k, tiny().view, torch.tensor([2]))
    assert rays.origins.shape == (1, 12, 16, 3) and rays.yaw.shape == (1, 12)
    expected = torch.tensor([(2 - j) * math.pi / 6 for j in range(12)])  # view j turned by (j - 2) * -30 degrees
    torch.testing.assert_close(torch.cos(rays.yaw[0]), torch.cos(expected))
    torch.testing.assert_close(torch.sin(rays.yaw[0]), torch.sin(expected))
    torch.testing.assert_close(rays.origins[0], pose[:3, 3].expand(12, 16, 3))
    torch.testing.assert_close(rays.directions[0, 2], camera_rays(pose[None], k, 4).directions[0])  # the forward view


def test_bev_rays_row_zero_is_ahead_and_column_zero_on_the_left():
    bev = tiny().bev  # 42 x 42 pixels of 0.2 m
    samples = bev_rays(torch.tensor([[1.0, 2.0]]), torch.tensor([0.0]), torch.tensor([1.5]), bev)
    assert samples.shape == (1, 42 * 42, 17, 3)
    edge = (21 - 0.5) * 0.2
    torch.testing.assert_close(
        samples[0, 0, 0], torch.tensor([1.0 + edge, 2.0 + edge, 1.5])
    )  # ahead (+x) and left (+y)
    torch.testing.assert_close(
        samples[0, 41, 0, :2], torch.tensor([1.0 + edge, 2.0 - edge])
    )  # row 0, last column: right
    torch.testing.assert_close(samples[0, 0, :, 2], torch.linspace(1.5, -0.1, 17))
    turned = bev_rays(torch.tensor([[0.0, 0.0]]), torch.tensor([math.pi / 2]), torch.tensor([0.0]), bev)
    torch.testing.assert_close(turned[0, 0, 0, :2], torch.tensor([-edge, edge]))  # facing +y: ahead is +y, left is -x


def test_field_mlp_is_bias_free_leaky_relu_with_the_reference_shapes():
    mlp = FieldMLP(32, 4, MLPConfig(2, 3))
    linears = [m for m in mlp.encoder if isinstance(m, torch.nn.Linear)] + [
        m for m in mlp.decoder if isinstance(m, torch.nn.Linear)
    ]
    assert all(m.bias is None for m in linears)
    assert [tuple(m.weight.shape) for m in mlp.encoder if isinstance(m, torch.nn.Linear)] == [
        (32, 32),
        (32, 32),
        (33, 32),
    ]
    assert len([m for m in mlp.decoder if isinstance(m, torch.nn.Linear)]) == 4
    assert all(m.negative_slope == 0.01 for m in mlp.encoder if isinstance(m, torch.nn.LeakyReLU))
    feature, density = mlp(torch.randn(5, 4, 32), torch.randn(5, 4, 6))
    assert feature.shape == (5, 32) and density.shape == (5,)
    # tiny-cuda-nn stores the 769 output rows padded to 784: our weights + 15 x 768 padding = the flat sizes of
    # docs/g3dlf-model.md §5.3
    with torch.device("meta"):
        view_mlp = FieldMLP(768, 4, paper().view.mlp)
        bev_mlp = FieldMLP(768, 4, paper().bev.mlp)
    padding = 15 * 768
    assert sum(p.numel() for p in view_mlp.encoder.parameters()) + padding == 2_961_408
    assert sum(p.numel() for p in view_mlp.decoder.parameters()) == 2_949_120
    assert sum(p.numel() for p in bev_mlp.encoder.parameters()) + padding == 1_781_760
    assert sum(p.numel() for p in bev_mlp.decoder.parameters()) == 1_769_472


def wall_field() -> FeatureField:
    """Feature points on the wall x = 3 (y, z in [-1.5, 1.5], 5 cm grid), camera-facing azimuth pi."""
    axis = torch.arange(-1.5, 1.5001, 0.05)
    y, z = torch.meshgrid(axis, axis, indexing="ij")
    xyz = torch.stack([torch.full_like(y, 3.0), y, z], -1).reshape(-1, 3)
    field = FeatureField(batch_size=1, feature_dim=8)
    field.add(
        FeaturePoints(
            torch.randn(len(xyz), 8, generator=torch.Generator().manual_seed(0)),
            xyz,
            torch.zeros(len(xyz)),
            torch.full((len(xyz),), 0.05),
            torch.zeros(len(xyz), dtype=torch.long),
        )
    )
    return field


def looking(yaw: float) -> torch.Tensor:
    pose = torch.eye(4)
    forward = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = (
        torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0]),
        torch.tensor([0.0, 0.0, -1.0]),
        forward,
    )
    return pose


def test_sparse_sampling_sends_only_samples_near_features_through_the_mlp():
    cfg = tiny()  # 4 x 4 rays, 101 samples over 0..10 m, 8 kept, radius 0.5
    field = wall_field()
    mlp = FieldMLP(8, 4, cfg.view.mlp)
    rows = []
    mlp.register_forward_hook(lambda module, args, out: rows.append(len(args[0])))
    k = torch.tensor([[4.0, 4.0, 1.5, 1.5, 4.0, 4.0]])  # rays within +-0.375 of the axis: all of them meet the wall
    toward, away = camera_rays(looking(0.0)[None], k, 4), camera_rays(looking(math.pi)[None], k, 4)
    rays = Rays(
        torch.cat([toward.origins, away.origins]),
        torch.cat([toward.directions, away.directions]),
        torch.cat([toward.yaw, away.yaw]),
    )
    field_two = FeatureField(batch_size=2, feature_dim=8)
    field_two.add(field.points).add(field.points._replace(batch=torch.ones_like(field.points.batch)))
    out = render_view(field_two, mlp, rays, cfg.view, cfg.field)

    sample_depth = torch.linspace(0, 10, 101)
    kept_depth = sample_depth[out.sample_index[0]]  # rays toward the wall hit it at z-depth 3
    assert torch.all(out.evaluated[0]) and out.sample_index.shape == (2, 16, 8)
    assert torch.all((kept_depth - 3.0).abs() < 0.5) and torch.all(out.sample_index[0].diff(dim=-1) > 0)
    assert sum(rows) == int(out.evaluated.sum()) == 16 * 8  # only those went through the MLP
    assert torch.all((out.depth[0] - 3.0).abs() < 0.5)
    torch.testing.assert_close(out.features[0].norm(dim=-1), torch.ones(16))
    torch.testing.assert_close(out.densest_xyz[0, :, 0], torch.full((16,), 3.0), atol=0.051, rtol=0)
    # rays looking away see nothing: no MLP call, zero feature and weights, no features flag
    assert not out.evaluated[1].any() and not out.has_features[1].any() and out.has_features[0].all()
    assert torch.all(out.features[1] == 0) and torch.all(out.weights[1] == 0)

    rows.clear()
    dense = render_view(field_two, mlp, rays, replace(cfg.view, sparse=False), cfg.field)
    assert sum(rows) == 2 * 16 * 101 and dense.sample_index.shape == (2, 16, 101)


def test_reference_squared_occupancy_only_prefilters_samples():
    # the reference's d^2 < r test reaches 0.71 m but neighbours still count within 0.5 m: same rendered rays
    cfg = tiny()
    mlp = FieldMLP(8, 4, cfg.view.mlp)
    rays = camera_rays(looking(0.3)[None], torch.tensor([[4.0, 4.0, 1.5, 1.5, 4.0, 4.0]]), 4)
    exact = render_view(wall_field(), mlp, rays, cfg.view, cfg.field)
    squared = render_view(wall_field(), mlp, rays, cfg.view, replace(cfg.field, radius_mode="squared"))
    torch.testing.assert_close(squared.features, exact.features)
    assert torch.equal(squared.sample_index, exact.sample_index) and torch.equal(squared.evaluated, exact.evaluated)


def test_an_empty_field_renders_empty_rays_in_both_modes():
    cfg = tiny()
    mlp = FieldMLP(8, 4, cfg.view.mlp)
    rays = camera_rays(looking(0.0)[None], torch.tensor([[4.0, 4.0, 1.5, 1.5, 4.0, 4.0]]), 4)
    for view in (cfg.view, replace(cfg.view, sparse=False)):
        out = render_view(FeatureField(batch_size=1, feature_dim=8), mlp, rays, view, cfg.field)
        assert out.features.shape == (1, 16, 8) and not out.has_features.any() and torch.isfinite(out.features).all()


def test_gradients_reach_the_mlp_through_rendering():
    cfg = tiny()
    field = wall_field()
    mlp = FieldMLP(8, 4, cfg.view.mlp)
    rays = camera_rays(looking(0.0)[None], torch.tensor([[4.0, 4.0, 1.5, 1.5, 4.0, 4.0]]), 4)
    out = render_view(field, mlp, rays, cfg.view, cfg.field)
    (out.features[..., 0].sum() + out.depth.sum()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in mlp.parameters())
    assert float(yaw_of(looking(1.0))) == pytest.approx(1.0)
