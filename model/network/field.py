"""The g3D-LF feature field: CLIP patch features lifted to 3D, and their radius-limited k-nearest search.

In: context frames as tensors in our conventions (world z-up metres, OpenCV camera_to_world,
z-depth in metres with 0 = no reading, pinhole intrinsics as ``(fx, fy, cx, cy, width, height)``),
and the CLIP patch grid of each frame.
Out:
- `lift_patches` -> `FeaturePoints`: one point per patch with a depth reading,
  ``[feature, xyz, azimuth, scale]`` (Eq. 1 of the paper), flattened over a batch of scenes with a
  ``batch`` index per point.
- `FeatureField`: the growing point set of B scenes (``add`` = M_t = M_{t-1} U new points) with
  `FeatureField.neighbours` (k nearest within a radius, TRUE distances) and `FeatureField.occupied`
  (the sparse-sampling occupancy test).
- `VoxelHash`: the pure-torch k-NN behind it (CPU and GPU): points hashed into cells of half the
  search radius, each query scans the cells of its 5 x 5 x 5 block that reach within the radius,
  candidates are expanded in bounded chunks and the k nearest kept per query by one sort.
  No Python loop over points or queries.

Orientation is camera-relative: a point's azimuth is the horizontal direction from the camera that
saw it to the point (atan2 over world x/y, counter-clockwise from +x). Its scale is the metric
width of its patch, ``z * (image_width / patch_grid) / fx``, with the patch grid (24), not the ray grid.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

SUBDIVISION = 2  # hash cells per search radius
BLOCK_OFFSETS = torch.stack(
    torch.meshgrid(*[torch.arange(-SUBDIVISION, SUBDIVISION + 1)] * 3, indexing="ij"), -1
).reshape(-1, 3)
LOOKUP_CHUNK = 16384  # queries whose cell blocks are looked up at once


class FeaturePoints(NamedTuple):
    """Feature points of several scenes, flat; ``batch`` says which scene each point belongs to."""

    features: torch.Tensor  # (N, D)
    xyz: torch.Tensor  # (N, 3) float32, world metres
    azimuth: torch.Tensor  # (N,) radians, direction camera -> point over the floor plane
    scale: torch.Tensor  # (N,) metres, patch footprint at the point's depth
    batch: torch.Tensor  # (N,) int64 scene index


class Neighbours(NamedTuple):
    """k nearest points per query, nearest first; missing ones have distance inf and index -1."""

    distance: torch.Tensor  # (Q, k) true Euclidean distances
    index: torch.Tensor  # (Q, k) int64 into the searched points

    @property
    def valid(self) -> torch.Tensor:
        return self.index >= 0


def lift_patches(
    patch_features: torch.Tensor,
    depth: torch.Tensor,
    camera_to_world: torch.Tensor,
    depth_intrinsics: torch.Tensor,
    image_intrinsics: torch.Tensor | None = None,
    frame_valid: torch.Tensor | None = None,
    min_depth: float = 0.002,
) -> FeaturePoints:
    """One feature point per patch of each frame (shapes for B scenes x F frames).

    patch_features: (B, F, G, G, D), patch (i, j) covers rows i/G..(i+1)/G and columns j/G..(j+1)/G
        of the image CLIP saw. depth: (B, F, H, W) z-depth in metres (0 = hole), registered with
        that image (same camera centre and pose). camera_to_world: (B, F, 4, 4) OpenCV.
    depth_intrinsics: (B, F, 6) for the depth map; image_intrinsics: (B, F, 6) for the image CLIP
        saw (default: the depth camera). Each patch's centre ray is cast in the image camera and its
        depth read at the nearest depth pixel that ray hits. Frames with ``frame_valid`` False or a
        non-finite pose, and patches without depth, give no point.
    """
    batch_size, frames, grid, grid_w, dim = patch_features.shape
    if grid != grid_w or depth.shape[:2] != (batch_size, frames):
        raise ValueError(
            f"patch_features (B, F, G, G, D) {tuple(patch_features.shape)} and depth (B, F, H, W) "
            f"{tuple(depth.shape)} disagree"
        )
    device = patch_features.device
    depth = depth.to(device, torch.float32)
    pose = camera_to_world.to(device, torch.float32)
    depth_k = depth_intrinsics.to(device, torch.float32)
    image_k = depth_k if image_intrinsics is None else image_intrinsics.to(device, torch.float32)
    height, width = depth.shape[-2:]
    if not torch.all((depth_k[..., 4] == width) & (depth_k[..., 5] == height)):
        raise ValueError(f"depth_intrinsics width/height must equal the depth map size {width} x {height}")

    centre = (torch.arange(grid, device=device, dtype=torch.float32) + 0.5) / grid  # fraction of the image
    u = centre.view(1, 1, 1, grid) * image_k[..., 4, None, None] - 0.5  # (B, F, 1, G) pixel centres
    v = centre.view(1, 1, grid, 1) * image_k[..., 5, None, None] - 0.5  # (B, F, G, 1)
    ray_x = ((u - image_k[..., 2, None, None]) / image_k[..., 0, None, None]).expand(-1, -1, grid, grid)
    ray_y = ((v - image_k[..., 3, None, None]) / image_k[..., 1, None, None]).expand(-1, -1, grid, grid)
    col = torch.round(ray_x * depth_k[..., 0, None, None] + depth_k[..., 2, None, None])
    row = torch.round(ray_y * depth_k[..., 1, None, None] + depth_k[..., 3, None, None])
    inside = (col >= 0) & (col <= width - 1) & (row >= 0) & (row <= height - 1)
    pixel = (row.clamp(0, height - 1) * width + col.clamp(0, width - 1)).long().reshape(batch_size, frames, -1)
    z = torch.gather(depth.reshape(batch_size, frames, -1), 2, pixel).reshape(batch_size, frames, grid, grid)

    valid = inside & torch.isfinite(z) & (z > min_depth)
    frame_ok = torch.isfinite(pose).flatten(-2).all(-1)
    if frame_valid is not None:
        frame_ok &= frame_valid.to(device, torch.bool)
    valid &= frame_ok[..., None, None]

    camera = torch.stack([ray_x * z, ray_y * z, z], -1)  # (B, F, G, G, 3)
    rotation = torch.nan_to_num(pose[..., :3, :3])[:, :, None, None]
    origin = torch.nan_to_num(pose[..., :3, 3])[:, :, None, None]
    world = (rotation @ camera.unsqueeze(-1)).squeeze(-1) + origin
    offset = world - origin
    azimuth = torch.atan2(offset[..., 1], offset[..., 0])
    scale = z * (image_k[..., 4, None, None] / grid) / image_k[..., 0, None, None]
    scene = torch.arange(batch_size, device=device).view(-1, 1, 1, 1).expand(-1, frames, grid, grid)
    return FeaturePoints(patch_features[valid], world[valid], azimuth[valid], scale[valid], scene[valid])


class VoxelHash:
    """Radius-limited k-NN over points of several scenes (a query only sees points of its own scene).

    Points are hashed into cubic cells of side radius / SUBDIVISION. A query scans the
    (2 * SUBDIVISION + 1)^3 block of cells around its own, minus the cells whose box lies farther
    than the radius from it, so the search is exact with about 2.6x fewer candidates than a
    27-cell search with radius-sized cells. Cell lookups run once per distinct query cell (samples
    along rays share cells). Keys are mixed-radix numbers (scene, x, y, z) over a grid padded by
    SUBDIVISION empty layers on every side, so a neighbour key off the grid lands on a padding
    cell and needs no range check.
    """

    def __init__(self, xyz: torch.Tensor, batch: torch.Tensor, radius: float, max_candidates: int = 2_000_000) -> None:
        self.xyz = xyz.to(torch.float32)
        self.radius = float(radius)
        self.cell = self.radius / SUBDIVISION
        self.max_candidates = int(max_candidates)
        device = xyz.device
        cells = torch.floor(self.xyz / self.cell).long()
        low = cells.min(0).values if len(xyz) else torch.zeros(3, dtype=torch.long, device=device)
        high = cells.max(0).values if len(xyz) else torch.zeros(3, dtype=torch.long, device=device)
        self.origin = low - SUBDIVISION
        self.dims = high - low + 1 + 2 * SUBDIVISION
        offsets = BLOCK_OFFSETS.to(device)
        self.offset_keys = self._key(torch.zeros(len(offsets), dtype=torch.long, device=device), offsets)
        keys = self._key(batch.to(device).long(), cells - self.origin)
        self.order = torch.argsort(keys)
        self.sorted_xyz = self.xyz[self.order]  # points of one cell are contiguous rows
        self.keys, self.counts = torch.unique_consecutive(keys[self.order], return_counts=True)
        self.starts = torch.cumsum(self.counts, 0) - self.counts

    def _key(self, batch: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        return ((batch * self.dims[0] + local[..., 0]) * self.dims[1] + local[..., 1]) * self.dims[2] + local[..., 2]

    def query(
        self, queries: torch.Tensor, query_batch: torch.Tensor, k: int, radius: float | None = None
    ) -> Neighbours:
        """The k nearest points strictly within ``radius`` (default: the index's) of each (Q, 3) query."""
        radius = self.radius if radius is None else float(radius)
        if radius > self.radius * (1 + 1e-6):
            raise ValueError(f"radius {radius} exceeds the radius {self.radius} this VoxelHash was built for")
        device = queries.device
        distance = torch.full((len(queries), k), math.inf, device=device)
        index = torch.full((len(queries), k), -1, dtype=torch.long, device=device)
        if len(self.keys) == 0 or len(queries) == 0:
            return Neighbours(distance, index)
        scaled = queries.to(torch.float32) / self.cell
        cells = torch.floor(scaled)
        local = cells.long() - self.origin
        on_grid = torch.nonzero(((local >= 0) & (local < self.dims)).all(1)).squeeze(1)  # the others have no neighbours
        query_batch = query_batch.to(device).long()
        reach = (radius / self.cell) ** 2
        for start in range(0, len(on_grid), LOOKUP_CHUNK):
            ids = on_grid[start : start + LOOKUP_CHUNK]
            cell_keys, which = torch.unique(self._key(query_batch[ids], local[ids]), return_inverse=True)
            block = cell_keys.unsqueeze(1) + self.offset_keys  # (U, block) keys around each distinct query cell
            slot = torch.searchsorted(self.keys, block).clamp(max=len(self.keys) - 1)
            count = torch.where(self.keys[slot] == block, self.counts[slot], 0)
            near = _block_gap_squared(scaled[ids] - cells[ids]) < reach  # (Q, block): the cell box is within the radius
            self._nearest(queries, ids, self.starts[slot][which], count[which] * near, k, radius, distance, index)
        return Neighbours(distance, index)

    def _nearest(self, queries, ids, cell_start, cell_count, k, radius, out_distance, out_index) -> None:
        """Expand the candidates of queries ``ids`` in chunks of about max_candidates pairs; keep the k nearest.
        (1-D gathers use ``index_select``: several times faster than advanced indexing on CPU.)"""
        block = cell_count.shape[1]
        local_queries = queries.index_select(0, ids)
        per_query = cell_count.sum(1)
        chunk_of_query = torch.div(torch.cumsum(per_query, 0) - per_query, self.max_candidates, rounding_mode="floor")
        for chunk in torch.unique(chunk_of_query[per_query > 0]).tolist():  # chunk ids rise with the query position
            first, end = (int(torch.searchsorted(chunk_of_query, chunk, right=side)) for side in (False, True))
            counts = cell_count[first:end].reshape(-1)
            pairs = torch.nonzero(counts).squeeze(1)  # (query, cell) pairs with points
            counts = counts.index_select(0, pairs)
            starts = cell_start[first:end].reshape(-1).index_select(0, pairs)
            pair = torch.repeat_interleave(counts)  # pair of each candidate
            position = (
                starts.index_select(0, pair)
                + torch.arange(len(pair), device=counts.device)
                - (torch.cumsum(counts, 0) - counts).index_select(0, pair)
            )
            owner = (first + torch.div(pairs, block, rounding_mode="floor")).index_select(0, pair)  # non-decreasing
            offset = self.sorted_xyz.index_select(0, position) - local_queries.index_select(0, owner)
            close = torch.nonzero(torch.linalg.vector_norm(offset, dim=1) < radius).squeeze(1)
            owner, position = owner.index_select(0, close), position.index_select(0, close)
            dist = torch.linalg.vector_norm(offset.index_select(0, close), dim=1)
            self._keep_k(owner, self.order.index_select(0, position), dist, k, ids, radius, out_distance, out_index)

    @staticmethod
    def _keep_k(owner, point, dist, k, ids, radius, out_distance, out_index) -> None:
        """Per-query top-k of candidates grouped by (non-decreasing) ``owner``: one sort on
        owner * 2r + distance orders each group by distance; each group's first k are kept."""
        if len(owner) == 0:
            return
        order = torch.argsort(owner.to(torch.float64) * (2 * radius) + dist.to(torch.float64))
        point, dist = point.index_select(0, order), dist.index_select(0, order)
        counts = torch.bincount(owner)
        rank = torch.arange(len(owner), device=owner.device) - (torch.cumsum(counts, 0) - counts).index_select(0, owner)
        keep = torch.nonzero(rank < k).squeeze(1)
        target = ids.index_select(0, owner.index_select(0, keep))
        column = rank.index_select(0, keep)
        out_distance[target, column] = dist.index_select(0, keep)
        out_index[target, column] = point.index_select(0, keep)


def _block_gap_squared(fraction: torch.Tensor) -> torch.Tensor:
    """(Q, block) squared distance, in cell units, from each query (its position ``fraction`` in
    [0, 1)^3 inside its cell) to the box of every cell of the block around it."""
    steps = torch.arange(-SUBDIVISION, SUBDIVISION + 1, device=fraction.device, dtype=fraction.dtype)
    f = fraction.unsqueeze(-1)  # (Q, 3, 1)
    gap = (
        torch.where(steps > 0, steps - f, torch.where(steps < 0, -steps - 1 + f, torch.zeros_like(f))) ** 2
    )  # (Q, 3, 2s+1)
    total = gap[:, 0, :, None, None] + gap[:, 1, None, :, None] + gap[:, 2, None, None, :]
    return total.reshape(len(fraction), -1)


class FeatureField:
    """Feature points of B scenes that grow frame by frame, with cached k-NN indices.

    Indices are built lazily per search radius (a `VoxelHash` with cells of that radius) and
    dropped whenever points are added.
    """

    def __init__(
        self,
        batch_size: int,
        feature_dim: int,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        max_candidates: int = 2_000_000,
    ) -> None:
        self.batch_size = batch_size
        self.max_candidates = max_candidates
        empty = torch.zeros(0, device=device)
        self.points = FeaturePoints(
            torch.zeros(0, feature_dim, device=device, dtype=dtype),
            torch.zeros(0, 3, device=device),
            empty,
            empty,
            torch.zeros(0, dtype=torch.long, device=device),
        )
        self._indices: dict[tuple, VoxelHash] = {}

    def __len__(self) -> int:
        return len(self.points.xyz)

    @property
    def device(self) -> torch.device:
        return self.points.xyz.device

    def add(self, points: FeaturePoints) -> FeatureField:
        """M_t = M_{t-1} U new points (in place; returns self)."""
        if len(points.xyz) and int(points.batch.max()) >= self.batch_size:
            raise ValueError(
                f"points belong to scene {int(points.batch.max())} but the field holds {self.batch_size} scenes"
            )
        self.points = FeaturePoints(
            *[torch.cat([old, new.to(old.device, old.dtype)]) for old, new in zip(self.points, points)]
        )
        self._indices.clear()
        return self

    def points_per_scene(self) -> torch.Tensor:
        return torch.bincount(self.points.batch, minlength=self.batch_size)

    def _index(self, key: tuple, build) -> VoxelHash:
        """The cached index under ``key``, built by ``build()`` on first use."""
        if key not in self._indices:
            self._indices[key] = build()
        return self._indices[key]

    def _voxel_corners(self, voxel: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Unique ``trunc(xyz / voxel) * voxel`` per scene: the reference's occupancy point set."""
        cells = torch.trunc(self.points.xyz / voxel).long()
        unique = torch.unique(torch.cat([self.points.batch.unsqueeze(1), cells], 1), dim=0)
        return unique[:, 1:].to(torch.float32) * voxel, unique[:, 0]

    def neighbours(self, queries: torch.Tensor, query_batch: torch.Tensor, k: int, radius: float) -> Neighbours:
        """k nearest feature points of each query's own scene, strictly within ``radius`` metres."""
        index = self._index(
            ("points", radius), lambda: VoxelHash(self.points.xyz, self.points.batch, radius, self.max_candidates)
        )
        return index.query(queries, query_batch, k, radius)

    def occupied(
        self,
        queries: torch.Tensor,
        query_batch: torch.Tensor,
        radius: float,
        radius_mode: str = "true",
        occupancy_voxel: float = 0.1,
    ) -> torch.Tensor:
        """(Q,) bool: may a sample hold features? ``"true"``: a feature point lies within ``radius``.
        ``"squared"`` (reference): a voxel corner lies within sqrt(radius), i.e. squared distance < radius."""
        if radius_mode == "true":
            return self.neighbours(queries, query_batch, 1, radius).valid[:, 0]
        reach = math.sqrt(radius)
        index = self._index(
            ("corners", occupancy_voxel, reach),
            lambda: VoxelHash(*self._voxel_corners(occupancy_voxel), reach, self.max_candidates),
        )
        return index.query(queries, query_batch, 1, reach).valid[:, 0]

    def gather(self, index: torch.Tensor) -> FeaturePoints:
        """Point attributes at ``index`` (any shape, -1 allowed: those entries hold point 0's values, or
        zeros in an empty field, and must be masked)."""
        if len(self) == 0:
            return FeaturePoints(*[values.new_zeros(*index.shape, *values.shape[1:]) for values in self.points])
        safe = index.clamp(min=0)
        return FeaturePoints(*[values[safe] for values in self.points])
