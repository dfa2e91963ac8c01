"""Voxel fusion of labelled points: batches of (xyz, rgb, instance, semantic, room) in, one PointCloud out.

Sources without a labelled mesh (Structured3D, any RGB-D renderer) get their instance-ID point cloud by
back-projecting every view; the views overlap heavily and hold far more points than we want to keep.
`VoxelFusion` takes the points view by view and keeps only per-voxel sums and per-(voxel, label)
counts, so memory grows with the occupied volume, not with the number of views. The result has one
point per occupied voxel: the mean position, the mean colour, and the majority instance id, NYU40 id
and room id of the points that fell into it.

Majority ties go to the larger label, so an annotated instance beats ``UNANNOTATED`` (-1), a labelled
class beats void (0) and a known room beats -1 when they are equally frequent. A batch may pass None
for a label it does not know (e.g. a view without an instance image): its points then cast no vote
for that label, and a voxel nobody voted on gets the "none" value (-1 instance, 0 class, -1 room).
Everything is vectorised (sorting and ``bincount``); there is no Python loop over points or voxels.
"""

from __future__ import annotations

import numpy as np

from g3dlf_data.scan.scene import UNANNOTATED, PointCloud

_AXIS_BITS = 21  # three signed 21-bit voxel indices packed into one int64 key
_AXIS_OFFSET = 1 << (_AXIS_BITS - 1)
_LABELS = {"instance": UNANNOTATED, "semantic": 0, "room": -1}  # label -> value of a voxel without votes
_SUMS = 7  # x, y, z, r, g, b, point count


def _count_pairs(
    groups: np.ndarray, values: np.ndarray, labels: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique (group, label) pairs, sorted by group then label, with summed weights (default: 1 per row).

    ``groups`` are dense codes into the sorted ``values`` (as np.unique's inverse gives); each pair is
    packed into one int64 so that a single sort does the work. Returns (values[group], label, count).
    """
    if not len(groups):
        return values[:0].astype(np.int64), labels[:0].astype(np.int64), np.zeros(0, np.int64)
    low = int(labels.min())
    span = int(labels.max()) - low + 1
    ranked = None
    if span * len(values) >= 1 << 62:  # ids too spread to pack: pack their ranks instead
        ranked, codes = np.unique(labels, return_inverse=True)
        low, span = 0, len(ranked)
    else:
        codes = labels - low
    packed = groups.astype(np.int64) * span + codes
    if weights is None:
        pairs, counts = np.unique(packed, return_counts=True)
    else:
        pairs, inverse = np.unique(packed, return_inverse=True)
        counts = np.bincount(inverse, weights=weights, minlength=len(pairs))
    pair_labels = pairs % span + low
    return values[pairs // span], (pair_labels if ranked is None else ranked[pair_labels]), counts.astype(np.int64)


def _majority_from_counts(keys: np.ndarray, labels: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per unique key, the label with the highest count (ties: the larger label). Keys come out sorted."""
    order = np.lexsort((labels, counts, keys))
    keys, labels = keys[order], labels[order]
    last = np.flatnonzero(np.r_[keys[1:] != keys[:-1], True]) if len(keys) else np.zeros(0, np.int64)
    return keys[last], labels[last]


def majority_by_group(groups: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The most frequent label of every group (ties: the larger label): returns (sorted unique groups, labels)."""
    groups = np.asarray(groups)
    labels = np.asarray(labels)
    if groups.shape != labels.shape:
        raise ValueError(f"groups {groups.shape} and labels {labels.shape} differ in shape")
    unique_groups, codes = np.unique(groups, return_inverse=True)
    return _majority_from_counts(*_count_pairs(codes, unique_groups, labels))


class VoxelFusion:
    """Streams labelled point batches into a voxel grid; `result()` gives the fused cloud.

    ``compact_rows`` bounds how many not-yet-merged per-batch voxel rows are held before they are
    merged, which keeps memory near the size of the final cloud.
    """

    def __init__(self, voxel_size: float, compact_rows: int = 4_000_000) -> None:
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.compact_rows = compact_rows
        self._voxel_keys = np.zeros(0, np.int64)
        self._voxel_sums = np.zeros((0, _SUMS), np.float64)
        self._label_counts = {
            name: (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)) for name in _LABELS
        }
        self._pending: list[tuple[np.ndarray, np.ndarray, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]] = []
        self._pending_rows = 0
        self.points_added = 0

    def _keys(self, xyz: np.ndarray) -> np.ndarray:
        cells = np.floor(xyz / self.voxel_size).astype(np.int64)
        if len(cells) and (cells.min() < -_AXIS_OFFSET or cells.max() >= _AXIS_OFFSET):
            raise ValueError(
                f"points span more than {2 * _AXIS_OFFSET} voxels of {self.voxel_size} m along an axis; "
                "use a larger voxel_size or check the units (metres expected)"
            )
        cells += _AXIS_OFFSET
        return (cells[:, 0] << (2 * _AXIS_BITS)) | (cells[:, 1] << _AXIS_BITS) | cells[:, 2]

    def add(
        self,
        xyz: np.ndarray,
        rgb: np.ndarray,
        instance: np.ndarray | None,
        semantic: np.ndarray | None,
        room: np.ndarray | None,
    ) -> None:
        """Add one batch: (N, 3) metres, (N, 3) 0-255 colours and (N,) integer labels (None: no vote)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        rgb = np.asarray(rgb).reshape(-1, 3)
        labels = {"instance": instance, "semantic": semantic, "room": room}
        labels = {
            name: np.asarray(values, dtype=np.int64).reshape(-1)
            for name, values in labels.items()
            if values is not None
        }
        if len(rgb) != len(xyz) or any(len(values) != len(xyz) for values in labels.values()):
            raise ValueError("xyz, rgb and label arrays must have one row per point")
        if not len(xyz):
            return
        keys = self._keys(xyz)
        voxel_keys, inverse = np.unique(keys, return_inverse=True)
        columns = (*xyz.T, *rgb.T.astype(np.float64), np.ones(len(xyz)))
        sums = np.stack([np.bincount(inverse, weights=column, minlength=len(voxel_keys)) for column in columns], axis=1)
        counts = {name: _count_pairs(inverse, voxel_keys, values) for name, values in labels.items()}
        self._pending.append((voxel_keys, sums, counts))
        self._pending_rows += len(voxel_keys)
        self.points_added += len(xyz)
        if self._pending_rows > self.compact_rows:
            self._compact()

    def _compact(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self._voxel_keys, *(batch[0] for batch in self._pending)])
        sums = np.concatenate([self._voxel_sums, *(batch[1] for batch in self._pending)])
        self._voxel_keys, inverse = np.unique(keys, return_inverse=True)
        self._voxel_sums = np.stack(
            [np.bincount(inverse, weights=sums[:, column], minlength=len(self._voxel_keys)) for column in range(_SUMS)],
            axis=1,
        )
        for name in _LABELS:
            parts = [self._label_counts[name], *(batch[2][name] for batch in self._pending if name in batch[2])]
            keys, labels, counts = (np.concatenate(column) for column in zip(*parts))
            self._label_counts[name] = _count_pairs(
                np.searchsorted(self._voxel_keys, keys), self._voxel_keys, labels, counts
            )
        self._pending = []
        self._pending_rows = 0

    def __len__(self) -> int:
        """Occupied voxels so far."""
        self._compact()
        return len(self._voxel_keys)

    def result(self) -> PointCloud:
        """One point per occupied voxel, in voxel-key order (x-major): mean xyz/rgb, majority labels."""
        self._compact()
        count = self._voxel_sums[:, 6:7]
        majority = {}
        for name, none_value in _LABELS.items():
            keys, labels = _majority_from_counts(*self._label_counts[name])
            majority[name] = np.full(len(self._voxel_keys), none_value, np.int64)
            majority[name][np.searchsorted(self._voxel_keys, keys)] = labels
        return PointCloud(
            xyz=(self._voxel_sums[:, :3] / np.maximum(count, 1)).astype(np.float32),
            rgb=np.clip(np.rint(self._voxel_sums[:, 3:6] / np.maximum(count, 1)), 0, 255).astype(np.uint8),
            instance_id=majority["instance"].astype(np.int32),
            nyu40_id=majority["semantic"].astype(np.int16),
            room_id=majority["room"].astype(np.int32),
        )


def fuse_labelled_points(
    xyz: np.ndarray, rgb: np.ndarray, instance: np.ndarray, semantic: np.ndarray, room: np.ndarray, voxel_size: float
) -> PointCloud:
    """One-shot voxel fusion of points already in memory (see `VoxelFusion` for streaming)."""
    fusion = VoxelFusion(voxel_size)
    fusion.add(xyz, rgb, instance, semantic, room)
    return fusion.result()


def cap_points(cloud: PointCloud, max_points: int, seed: int = 0) -> PointCloud:
    """A uniform random subset of at most ``max_points`` points (order kept), reproducible from ``seed``."""
    if len(cloud) <= max_points:
        return cloud
    keep = np.sort(np.random.default_rng(seed).choice(len(cloud), size=max_points, replace=False))

    def take(values: np.ndarray | None) -> np.ndarray | None:
        return None if values is None else values[keep]

    return PointCloud(
        xyz=cloud.xyz[keep],
        rgb=cloud.rgb[keep],
        instance_id=cloud.instance_id[keep],
        nyu40_id=cloud.nyu40_id[keep],
        segment_id=take(cloud.segment_id),
        room_id=take(cloud.room_id),
    )
