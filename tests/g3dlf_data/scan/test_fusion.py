"""Voxel fusion: majority labels, means, streaming = one-shot, caps and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from g3dlf_data.scan.fusion import VoxelFusion, cap_points, fuse_labelled_points, majority_by_group
from g3dlf_data.scan.scene import UNANNOTATED


def _cloud_rows(cloud):
    """Rows sorted by position, for order-free comparison."""
    order = np.lexsort(cloud.xyz.T[::-1])
    return cloud.xyz[order], cloud.rgb[order], cloud.instance_id[order], cloud.nyu40_id[order], cloud.room_id[order]


def test_majority_labels_mean_colour_and_position_per_voxel():
    # Voxel A (cell 0,0,0 of 0.1 m): instance 5 x3 vs 7 x1; semantic 4 x2 vs 9 x2 (tie -> larger, 9).
    # Voxel B (cell -1,0,0): an unannotated point and an annotated one tie -> the annotated id wins.
    xyz = np.array(
        [
            [0.01, 0.02, 0.03],
            [0.05, 0.05, 0.05],
            [0.09, 0.01, 0.02],
            [0.02, 0.08, 0.06],
            [-0.05, 0.01, 0.01],
            [-0.03, 0.03, 0.03],
        ]
    )
    rgb = np.array([[10, 0, 0], [20, 0, 0], [30, 0, 0], [41, 255, 0], [0, 0, 100], [0, 0, 201]], np.uint8)
    instance = np.array([5, 5, 7, 5, UNANNOTATED, 3])
    semantic = np.array([4, 9, 4, 9, 0, 0])
    room = np.array([11, 11, 11, 12, -1, 12])
    cloud = fuse_labelled_points(xyz, rgb, instance, semantic, room, voxel_size=0.1)

    assert len(cloud) == 2
    xyz_out, rgb_out, instance_out, semantic_out, room_out = _cloud_rows(cloud)
    assert cloud.xyz.dtype == np.float32 and cloud.rgb.dtype == np.uint8
    assert cloud.instance_id.dtype == np.int32 and cloud.nyu40_id.dtype == np.int16 and cloud.room_id.dtype == np.int32
    np.testing.assert_allclose(xyz_out[0], [-0.04, 0.02, 0.02], atol=1e-6)
    np.testing.assert_allclose(xyz_out[1], xyz[:4].mean(0), atol=1e-6)
    np.testing.assert_array_equal(rgb_out, [[0, 0, 150], [25, 64, 0]])  # 150.5 -> 150 (round half even), 25.25 -> 25
    np.testing.assert_array_equal(instance_out, [3, 5])
    np.testing.assert_array_equal(semantic_out, [0, 9])
    np.testing.assert_array_equal(room_out, [12, 11])


def test_streamed_batches_equal_one_shot_fusion_including_compaction():
    rng = np.random.default_rng(3)
    n = 20_000
    xyz = rng.uniform(-2.0, 3.0, (n, 3))
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    instance = rng.integers(-1, 6, n)
    semantic = rng.integers(0, 41, n)
    room = rng.integers(0, 3, n)
    one_shot = fuse_labelled_points(xyz, rgb, instance, semantic, room, voxel_size=0.25)

    streamed = VoxelFusion(0.25, compact_rows=500)  # forces several merges
    for chunk in np.array_split(np.arange(n), 7):
        streamed.add(xyz[chunk], rgb[chunk], instance[chunk], semantic[chunk], room[chunk])
    assert streamed.points_added == n
    result = streamed.result()

    assert len(result) == len(one_shot) == len(np.unique(np.floor(xyz / 0.25), axis=0))
    for streamed_column, one_shot_column in zip(_cloud_rows(result), _cloud_rows(one_shot)):
        np.testing.assert_allclose(streamed_column, one_shot_column, atol=1e-5)


def test_a_batch_without_a_label_casts_no_vote():
    fusion = VoxelFusion(1.0)
    xyz = np.array([[0.5, 0.5, 0.5], [0.6, 0.5, 0.5], [2.5, 0.5, 0.5]])
    fusion.add(xyz[:1], np.zeros((1, 3)), np.array([4]), np.array([7]), np.array([1]))
    fusion.add(xyz[1:], np.zeros((2, 3)), None, np.array([7, 3]), None)  # e.g. a view without instance.png
    cloud = fusion.result()
    np.testing.assert_array_equal(cloud.instance_id, [4, UNANNOTATED])  # one vote beats two abstentions
    np.testing.assert_array_equal(cloud.nyu40_id, [7, 3])
    np.testing.assert_array_equal(cloud.room_id, [1, -1])


def test_negative_coordinates_fall_in_floor_cells():
    cloud = fuse_labelled_points(
        np.array([[-0.001, 0, 0], [0.001, 0, 0]]),
        np.zeros((2, 3)),
        np.array([1, 2]),
        np.array([1, 2]),
        np.array([0, 0]),
        0.05,
    )
    assert len(cloud) == 2  # -0.001 is in cell -1, +0.001 in cell 0


def test_majority_by_group_breaks_ties_towards_the_larger_label():
    groups, labels = majority_by_group(np.array([4, 4, 4, 1, 1, 9]), np.array([2, 2, 3, 0, 5, -1]))
    np.testing.assert_array_equal(groups, [1, 4, 9])
    np.testing.assert_array_equal(labels, [5, 2, -1])
    wide = np.array([2**61, 2**61, 5, -(2**61), -(2**61)])  # too spread to pack directly
    groups, labels = majority_by_group(np.array([0, 0, 0, 1, 1]), wide)
    np.testing.assert_array_equal(labels, [2**61, -(2**61)])
    groups, labels = majority_by_group(np.zeros(0, np.int32), np.zeros(0, np.int16))
    assert groups.shape == labels.shape == (0,)


def test_cap_points_keeps_a_reproducible_ordered_subset():
    xyz = np.arange(300, dtype=np.float64).reshape(100, 3)
    cloud = fuse_labelled_points(xyz, np.zeros((100, 3)), np.arange(100), np.zeros(100), np.zeros(100), voxel_size=0.5)
    capped = cap_points(cloud, 10, seed=1)
    assert len(capped) == 10
    np.testing.assert_array_equal(capped.instance_id, np.sort(capped.instance_id))  # order kept
    np.testing.assert_array_equal(capped.xyz[:, 0], capped.instance_id * 3)  # rows stay aligned
    np.testing.assert_array_equal(cap_points(cloud, 10, seed=1).instance_id, capped.instance_id)
    assert cap_points(cloud, 500) is cloud


def test_bad_input_is_refused_with_the_reason():
    with pytest.raises(ValueError, match="voxel_size must be positive"):
        VoxelFusion(0.0)
    fusion = VoxelFusion(0.001)
    with pytest.raises(ValueError, match="one row per point"):
        fusion.add(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="metres expected"):
        fusion.add(np.array([[5000.0, 0, 0]]), np.zeros((1, 3)), np.zeros(1), np.zeros(1), np.zeros(1))
    assert len(fusion) == 0 and len(fusion.result()) == 0
