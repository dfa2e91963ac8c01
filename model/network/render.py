"""Rendering rays through the feature field: MLP_view / MLP_BEV, sparse sampling and compositing.

In: a `FeatureField`, rays in world coordinates (`camera_rays`, `panorama_rays` or `bev_rays`
build them from a camera or an agent pose) and a `FieldMLP`.
Out: `RenderedRays` per ray: the L2-normalised rendered feature, the rendered depth, the kept
samples' activated density and compositing weights, and the location of each ray's densest
sample (the reference's ground-truth query point).

Steps of `render_rays`, vectorised over every sample of every ray:
1. k nearest feature points of each sample within the radius (`FeatureField.neighbours`, true
   distances; with ``radius_mode="squared"`` the reference's voxel-corner occupancy test first).
2. Sparse sampling: proxy density = 1 / sum of the k distances (missing neighbours count as the
   radius); the ``kept_samples`` densest samples per ray are kept, in depth order. Samples without
   a feature point within the radius skip the MLP: feature and density 0. Dense mode (``sparse``
   False) sends every sample through the MLP: the benchmark's baseline.
3. Per neighbour a 6-d descriptor: offset neighbour - sample in the yaw-aligned (right, forward,
   up) frame, sin/cos of (patch azimuth - ray azimuth), patch scale; missing neighbours get
   offset ``invalid_offset`` and zeros, and a zero feature.
4. `FieldMLP`: Linear(6, D)+LN per neighbour, added to the neighbour features, Linear(k*D, D)+LN,
   a bias-free LeakyReLU(0.01) encoder with D + 1 outputs (feature, density), residual, decoder, residual.
5. Compositing. Views (Eq. 2): sigma = softplus(raw), alpha = 1 - exp(-sigma * delta) with delta the
   fine sample spacing (1e10 for the last sample of a ray), weights = alpha * exclusive cumprod
   (1 - alpha + 1e-10). BEV: softmax of the raw density over the kept samples. Both: weighted
   feature sum, L2-normalised; depth = weighted sample depth / sum of weights.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from model.network.config import BEVConfig, FieldConfig, MLPConfig, ViewConfig
from model.network.field import FeatureField, Neighbours

MLP_CHUNK = 16384  # samples per MLP call (bounds activation memory without gradients)
LAST_SAMPLE_DELTA = 1e10


class Rays(NamedTuple):
    """Rays in world coordinates. ``directions`` have unit component along the camera's optical
    axis, so a sample at parameter t lies at z-depth t. ``yaw``: the camera's heading (azimuth of
    its optical axis, counter-clockwise from world +x)."""

    origins: torch.Tensor  # (..., R, 3)
    directions: torch.Tensor  # (..., R, 3)
    yaw: torch.Tensor  # (...)


class RenderedRays(NamedTuple):
    features: torch.Tensor  # (..., D) L2-normalised (zero where nothing was hit)
    depth: torch.Tensor  # (...) views: z-depth; BEV: distance below the ray top
    weights: torch.Tensor  # (..., K) compositing weights of the kept samples
    density: torch.Tensor  # (..., K) activated density (0 for samples that skipped the MLP)
    sample_index: torch.Tensor  # (..., K) which of the N samples were kept, ascending
    evaluated: torch.Tensor  # (..., K) bool: went through the MLP
    densest_xyz: torch.Tensor  # (..., 3) the sample with the highest proxy density
    has_features: torch.Tensor  # (...) bool: some sample of the ray has a feature point within the radius


def yaw_of(camera_to_world: torch.Tensor) -> torch.Tensor:
    """Heading of OpenCV cameras: azimuth of the optical axis (camera z) over the world floor plane."""
    forward = camera_to_world[..., :3, 2]
    return torch.atan2(forward[..., 1], forward[..., 0])


def camera_rays(camera_to_world: torch.Tensor, intrinsics: torch.Tensor, grid: int) -> Rays:
    """grid x grid rays (row-major, top-left first) through the centres of a grid split of the image.

    camera_to_world: (B, 4, 4) OpenCV; intrinsics: (B, 6) fx, fy, cx, cy, width, height of the
    target image, so the ray grid frames exactly what the ground-truth image shows.
    """
    pose = camera_to_world.to(torch.float32)
    k = intrinsics.to(pose.device, torch.float32)
    centre = (torch.arange(grid, device=pose.device, dtype=torch.float32) + 0.5) / grid
    u = centre.view(1, 1, grid) * k[:, 4, None, None] - 0.5
    v = centre.view(1, grid, 1) * k[:, 5, None, None] - 0.5
    x = ((u - k[:, 2, None, None]) / k[:, 0, None, None]).expand(-1, grid, grid)
    y = ((v - k[:, 3, None, None]) / k[:, 1, None, None]).expand(-1, grid, grid)
    camera = torch.stack([x, y, torch.ones_like(x)], -1).reshape(len(pose), -1, 3)
    directions = camera @ pose[:, :3, :3].transpose(1, 2)
    origins = pose[:, None, :3, 3].expand_as(directions)
    return Rays(origins, directions, yaw_of(pose))


def panorama_poses(
    camera_to_world: torch.Tensor, views: int, step_deg: float, forward_index: torch.Tensor
) -> torch.Tensor:
    """(B, V, 4, 4): the camera turned about world z in place; view ``forward_index`` is the camera
    itself and view j is turned by (j - forward_index) * -step (clockwise seen from above), as in
    the reference's panorama."""
    pose = camera_to_world.to(torch.float32)
    steps = torch.arange(views, device=pose.device).view(1, -1) - forward_index.to(pose.device).view(-1, 1)
    angle = steps.to(torch.float32) * -math.radians(step_deg)
    cos, sin = torch.cos(angle), torch.sin(angle)
    turn = torch.zeros(*angle.shape, 4, 4, device=pose.device)
    turn[..., 0, 0], turn[..., 0, 1], turn[..., 1, 0], turn[..., 1, 1] = cos, -sin, sin, cos
    turn[..., 2, 2] = turn[..., 3, 3] = 1.0
    turned = turn @ pose.unsqueeze(1)
    turned[..., :3, 3] = pose[:, None, :3, 3]  # rotate about the camera position, not the origin
    return turned


def panorama_rays(
    camera_to_world: torch.Tensor, intrinsics: torch.Tensor, view: ViewConfig, forward_index: torch.Tensor
) -> Rays:
    """Rays of the ``view.panorama_views`` views of a panorama: (B, V, R, 3) and yaw (B, V)."""
    poses = panorama_poses(camera_to_world, view.panorama_views, view.panorama_step_deg, forward_index)
    batch, views = poses.shape[:2]
    rays = camera_rays(poses.reshape(-1, 4, 4), intrinsics.repeat_interleave(views, 0), view.grid)
    return Rays(
        rays.origins.reshape(batch, views, -1, 3),
        rays.directions.reshape(batch, views, -1, 3),
        rays.yaw.reshape(batch, views),
    )


def bev_rays(center: torch.Tensor, yaw: torch.Tensor, top: torch.Tensor, bev: BEVConfig) -> torch.Tensor:
    """(B, G*G, N, 3) samples of vertical BEV rays, row 0 ahead of the agent and column 0 on its left.

    center: (B, 2) world x, y of the agent; yaw: (B,) its heading; top: (B,) z where rays start
    (camera height, or just below the ceiling); samples go down by ``bev.depth``.
    """
    device = center.device
    half = bev.grid / 2
    offsets = (torch.arange(bev.grid, device=device, dtype=torch.float32) + 0.5 - half) * bev.cell
    forward_m = -offsets.view(-1, 1).expand(-1, bev.grid).reshape(-1)  # row r: (half - r - 0.5) cells ahead
    right_m = offsets.view(1, -1).expand(bev.grid, -1).reshape(-1)
    yaw = yaw.to(device, torch.float32).view(-1, 1)
    forward = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)  # (B, 1, 2)
    right = torch.stack([torch.sin(yaw), -torch.cos(yaw)], -1)
    xy = center.to(torch.float32).view(-1, 1, 2) + forward * forward_m.view(1, -1, 1) + right * right_m.view(1, -1, 1)
    below = torch.linspace(0.0, bev.depth, bev.num_samples, device=device)
    z = top.to(device, torch.float32).view(-1, 1, 1) - below.view(1, 1, -1)
    return torch.cat(
        [xy.unsqueeze(2).expand(-1, -1, bev.num_samples, -1), z.unsqueeze(-1).expand(-1, xy.shape[1], -1, -1)], -1
    )


def leaky_stack(in_dim: int, width: int, out_dim: int, hidden_layers: int, negative_slope: float) -> nn.Sequential:
    """tiny-cuda-nn CutlassMLP in plain torch: ``hidden_layers`` bias-free Linear + LeakyReLU, then a
    bias-free output Linear without activation (same weight shapes, so checkpoints convert)."""
    layers: list[nn.Module] = []
    for index in range(hidden_layers):
        layers += [nn.Linear(in_dim if index == 0 else width, width, bias=False), nn.LeakyReLU(negative_slope)]
    layers.append(nn.Linear(width, out_dim, bias=False))
    return nn.Sequential(*layers)


class FieldMLP(nn.Module):
    """MLP_view / MLP_BEV: k neighbour features + descriptors -> (feature (S, D), raw density (S,))."""

    def __init__(self, feature_dim: int, neighbours: int, mlp: MLPConfig) -> None:
        super().__init__()
        self.position_embedding = nn.Sequential(nn.Linear(6, feature_dim), nn.LayerNorm(feature_dim, eps=1e-12))
        self.aggregation = nn.Sequential(
            nn.Linear(neighbours * feature_dim, feature_dim), nn.LayerNorm(feature_dim, eps=1e-12)
        )
        self.encoder = leaky_stack(feature_dim, feature_dim, feature_dim + 1, mlp.encoder_layers, mlp.negative_slope)
        self.decoder = leaky_stack(feature_dim, feature_dim, feature_dim, mlp.decoder_layers, mlp.negative_slope)

    def forward(self, neighbour_features: torch.Tensor, descriptors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        embedded = neighbour_features + self.position_embedding(descriptors)  # (S, k, D)
        aggregated = self.aggregation(embedded.flatten(1))
        encoded = self.encoder(aggregated)
        feature, density = encoded[:, :-1] + aggregated, encoded[:, -1]
        return self.decoder(feature) + feature, density


def neighbour_descriptors(
    field: FeatureField,
    index: torch.Tensor,
    sample_xyz: torch.Tensor,
    ray_azimuth: torch.Tensor,
    yaw: torch.Tensor,
    invalid_offset: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbour features (S, k, D) and 6-d descriptors (S, k, 6) of samples (S, 3) with neighbour
    ``index`` (S, k) (-1 = missing), the ray's azimuth (S,) and the camera / agent yaw (S,)."""
    points = field.gather(index)
    valid = (index >= 0).unsqueeze(-1)
    offset = points.xyz - sample_xyz.unsqueeze(1)
    cos_yaw, sin_yaw = torch.cos(yaw).unsqueeze(1), torch.sin(yaw).unsqueeze(1)
    right = offset[..., 0] * sin_yaw - offset[..., 1] * cos_yaw
    forward = offset[..., 0] * cos_yaw + offset[..., 1] * sin_yaw
    relative = torch.where(
        valid, torch.stack([right, forward, offset[..., 2]], -1), torch.full_like(offset, invalid_offset)
    )
    angle = points.azimuth - ray_azimuth.unsqueeze(1)
    extra = torch.stack([torch.sin(angle), torch.cos(angle), points.scale], -1) * valid
    features = points.features * valid
    return features, torch.cat([relative, extra], -1)


class SampleSelection(NamedTuple):
    sample_index: torch.Tensor  # (M, K) ascending
    neighbours: Neighbours  # (M, K, k)
    evaluated: torch.Tensor  # (M, K) bool
    densest: torch.Tensor  # (M,) sample index with the highest proxy density
    has_features: torch.Tensor  # (M,) bool


def select_samples(
    field: FeatureField,
    sample_xyz: torch.Tensor,
    sample_batch: torch.Tensor,
    radius: float,
    kept: int,
    sparse: bool,
    field_config: FieldConfig,
) -> SampleSelection:
    """k-NN of every sample of (M, N, 3) rays, then sparse sampling (module docstring, step 2)."""
    rays, samples = sample_xyz.shape[:2]
    k = field_config.neighbours
    flat = sample_xyz.reshape(-1, 3)
    flat_batch = sample_batch.repeat_interleave(samples)
    if field_config.radius_mode == "true":
        distance, index = field.neighbours(flat, flat_batch, k, radius)
    else:  # the reference searches neighbours only where its voxel-corner occupancy test passes
        searched = field.occupied(flat, flat_batch, radius, "squared", field_config.occupancy_voxel)
        distance = torch.full((len(flat), k), math.inf, device=flat.device)
        index = torch.full((len(flat), k), -1, dtype=torch.long, device=flat.device)
        found = field.neighbours(flat[searched], flat_batch[searched], k, radius)
        distance[searched], index[searched] = found.distance, found.index
    distance, index = distance.view(rays, samples, k), index.view(rays, samples, k)

    proxy_density = 1.0 / distance.clamp(max=radius).sum(-1)
    densest = proxy_density.argmax(-1)
    occupied = (index >= 0).any(-1)
    if sparse:
        sample_index = torch.sort(torch.topk(proxy_density, kept, dim=-1).indices, dim=-1).values
    else:
        sample_index = torch.arange(samples, device=flat.device).expand(rays, -1)
    pick = sample_index.unsqueeze(-1).expand(-1, -1, k)
    neighbours = Neighbours(torch.gather(distance, 1, pick), torch.gather(index, 1, pick))
    evaluated = torch.gather(occupied, 1, sample_index) if sparse else torch.ones_like(sample_index, dtype=torch.bool)
    return SampleSelection(sample_index, neighbours, evaluated, densest, occupied.any(-1))


def view_weights(
    raw_density: torch.Tensor, evaluated: torch.Tensor, sample_index: torch.Tensor, num_samples: int, spacing: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 2 weights of the kept samples (M, K) and their activated density sigma (0 where not evaluated)."""
    sigma = torch.where(evaluated, F.softplus(raw_density), torch.zeros_like(raw_density))
    delta = torch.where(sample_index == num_samples - 1, LAST_SAMPLE_DELTA, spacing).to(sigma.dtype)
    alpha = 1.0 - torch.exp(-sigma * delta)
    transmittance = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-10], 1), 1)[:, :-1]
    return alpha * transmittance, sigma


def bev_weights(raw_density: torch.Tensor, evaluated: torch.Tensor) -> torch.Tensor:
    """Softmax of the raw density over each ray's evaluated samples (none evaluated: zero weights)."""
    logits = raw_density.masked_fill(~evaluated, -math.inf)
    logits = torch.where(evaluated.any(-1, keepdim=True), logits, torch.zeros_like(logits))
    return torch.softmax(logits, -1) * evaluated


def composite(
    weights: torch.Tensor,
    kept_depth: torch.Tensor,
    rows: torch.Tensor,
    columns: torch.Tensor,
    sample_features: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """L2-normalised weighted feature sum (M, D) and weighted depth (M,) of rays whose evaluated
    samples (``rows``, ``columns``) carry ``sample_features`` (S, D); the others contribute zero."""
    weighted = weights[rows, columns].unsqueeze(1) * sample_features
    feature = torch.zeros(
        len(weights), sample_features.shape[1], device=weights.device, dtype=weighted.dtype
    ).index_add(0, rows, weighted)
    feature = feature / torch.linalg.vector_norm(feature, dim=-1, keepdim=True).clamp(min=1e-7)
    depth = (weights * kept_depth).sum(-1) / weights.sum(-1).clamp(min=1e-7)
    return feature, depth


def render_rays(
    field: FeatureField,
    mlp: FieldMLP,
    sample_xyz: torch.Tensor,
    sample_batch: torch.Tensor,
    ray_azimuth: torch.Tensor,
    yaw: torch.Tensor,
    sample_depth: torch.Tensor,
    radius: float,
    kept: int,
    sparse: bool,
    field_config: FieldConfig,
    compositing: str,
    spacing: float = 0.0,
) -> RenderedRays:
    """Render M rays with N samples each: sample_xyz (M, N, 3), sample_batch / ray_azimuth / yaw (M,),
    sample_depth (N,) the depth of each sample along its ray; compositing "view" or "bev". Only
    evaluated samples are materialised as (S, D) features."""
    selection = select_samples(field, sample_xyz, sample_batch, radius, kept, sparse, field_config)
    rays, kept_count = selection.sample_index.shape
    kept_xyz = torch.gather(sample_xyz, 1, selection.sample_index.unsqueeze(-1).expand(-1, -1, 3))
    rows, columns = torch.nonzero(selection.evaluated, as_tuple=True)
    dtype = mlp.aggregation[0].weight.dtype
    outputs, densities = [], []
    for start in range(0, len(rows), MLP_CHUNK):
        r, c = rows[start : start + MLP_CHUNK], columns[start : start + MLP_CHUNK]
        features, descriptors = neighbour_descriptors(
            field, selection.neighbours.index[r, c], kept_xyz[r, c], ray_azimuth[r], yaw[r], field_config.invalid_offset
        )
        feature, density = mlp(features.to(dtype), descriptors.to(dtype))
        outputs.append(feature)
        densities.append(density)
    dim = field.points.features.shape[1]
    sample_features = torch.cat(outputs) if outputs else torch.zeros(0, dim, device=sample_xyz.device, dtype=dtype)
    raw_density = torch.zeros(rays, kept_count, device=sample_xyz.device, dtype=dtype)
    if outputs:
        raw_density = raw_density.index_put((rows, columns), torch.cat(densities).to(dtype))  # (autocast may give fp16)
    if compositing == "view":
        weights, density = view_weights(
            raw_density, selection.evaluated, selection.sample_index, len(sample_depth), spacing
        )
    else:
        weights, density = bev_weights(raw_density, selection.evaluated), raw_density
    kept_depth = sample_depth.to(sample_xyz.device, dtype)[selection.sample_index]
    feature, depth = composite(weights, kept_depth, rows, columns, sample_features)
    densest_xyz = sample_xyz[torch.arange(rays, device=sample_xyz.device), selection.densest]
    return RenderedRays(
        feature,
        depth,
        weights,
        density,
        selection.sample_index,
        selection.evaluated,
        densest_xyz,
        selection.has_features,
    )


def render_view(
    field: FeatureField,
    mlp: FieldMLP,
    rays: Rays,
    view: ViewConfig,
    field_config: FieldConfig,
    scene: torch.Tensor | None = None,
) -> RenderedRays:
    """Render (B, R) camera rays: uniform z-depth samples over [near, far], alpha compositing.
    ``scene`` (B,): the field scene of each row of rays (default: row b renders scene b)."""
    batch, count = rays.origins.shape[:2]
    depth = torch.linspace(view.near, view.far, view.num_samples, device=rays.origins.device)
    xyz = rays.origins.unsqueeze(-2) + rays.directions.unsqueeze(-2) * depth.view(-1, 1)  # (B, R, N, 3)
    ray_azimuth = torch.atan2(rays.directions[..., 1], rays.directions[..., 0]).reshape(-1)
    yaw = rays.yaw.to(xyz.device).view(-1, 1).expand(-1, count).reshape(-1)
    scene = torch.arange(batch, device=xyz.device) if scene is None else scene.to(xyz.device)
    sample_batch = scene.repeat_interleave(count)
    out = render_rays(
        field,
        mlp,
        xyz.reshape(batch * count, view.num_samples, 3),
        sample_batch,
        ray_azimuth,
        yaw,
        depth,
        view.radius,
        view.kept_samples,
        view.sparse,
        field_config,
        "view",
        view.spacing,
    )
    return RenderedRays(*[value.reshape(batch, count, *value.shape[1:]) for value in out])


def render_bev(
    field: FeatureField,
    mlp: FieldMLP,
    center: torch.Tensor,
    yaw: torch.Tensor,
    top: torch.Tensor,
    bev: BEVConfig,
    field_config: FieldConfig,
) -> RenderedRays:
    """Render the (B, G*G) vertical rays of BEV maps; a ray's azimuth is the agent's yaw."""
    xyz = bev_rays(center, yaw, top, bev)
    batch, count = xyz.shape[:2]
    yaw = yaw.to(xyz.device, torch.float32).view(-1, 1).expand(-1, count).reshape(-1)
    sample_batch = torch.arange(batch, device=xyz.device).repeat_interleave(count)
    below = torch.linspace(0.0, bev.depth, bev.num_samples, device=xyz.device)
    out = render_rays(
        field,
        mlp,
        xyz.reshape(batch * count, bev.num_samples, 3),
        sample_batch,
        yaw,
        yaw,
        below,
        bev.radius,
        bev.kept_samples,
        bev.sparse,
        field_config,
        "bev",
    )
    return RenderedRays(*[value.reshape(batch, count, *value.shape[1:]) for value in out])
