import numpy as np
import pytest
from scipy.spatial import cKDTree

from g3dlf_data.errors import DatasetError
from g3dlf_data.regions.queries import (
    DEPTH_FRAMES_CACHED,
    NEAR_GRID_BREAK_EVEN,
    NEAR_GRID_MIN_QUERIES,
    RegionQueries,
    ScenePoints,
)


@pytest.fixture()
def q(tiny_dataset):
    with RegionQueries(tiny_dataset) as queries:
        yield queries


def ids(result):
    return [h.instance_id for h in result.instances]


def test_sphere_is_exact_at_point_level(q):
    # The sphere touches the chair's AABB corner region only where chair points really are.
    r = q.near_point("scene0000_00", (0.5, 0.5, 0.5), 0.3)
    assert ids(r) == [3]
    hit = r.instances[0]
    assert hit.category == "chair" and hit.point_count == 21**3
    # Points within 0.3 m of the centre on the 5 cm grid (as stored, float32), counted independently.
    g = np.arange(0, 1 + 1e-9, 0.05).astype(np.float32).astype(np.float64)
    xx, yy, zz = np.meshgrid(g, g, g, indexing="ij")
    expected = int(((xx - 0.5) ** 2 + (yy - 0.5) ** 2 + (zz - 0.5) ** 2 <= 0.09).sum())
    assert hit.points_in_region == expected


def test_sphere_with_negative_coordinates_and_aabb_only_overlap(q):
    assert ids(q.near_point("scene0000_00", (-2.5, -1.5, 0.4), 0.2)) == [7]
    # Inside the table's AABB corner gap? The table AABB is full, so use a point between chair and box:
    # the AABBs of chair (y<=1) and box (y>=2) do not contain y=1.5, and no points are within 0.4 m.
    assert ids(q.near_point("scene0000_00", (0.5, 1.5, 0.5), 0.4)) == []


def test_box_query_counts_points_and_attaches_texts(q):
    r = q.in_box("scene0000_00", (0.72, 0.92, 0.72), (2.12, 2.12, 2.12))
    assert ids(r) == [3, 5]  # sorted by points inside
    chair, box = r.instances
    assert chair.points_in_region == 6 * 2 * 6 and box.points_in_region == 2 * 3 * 2
    texts = {d["text"] for d in chair.descriptions}
    assert texts == {"the chair in front of the box", "a grey chair"}
    assert [d["text"] for d in r.scene_descriptions] == ["a small room with a chair"]


def test_filters_by_granularity_and_source(q):
    r = q.in_box("scene0000_00", (-5, -5, -5), (5, 5, 5), granularity=["referral"])
    chair = next(h for h in r.instances if h.instance_id == 3)
    assert [d["granularity"] for d in chair.descriptions] == ["referral"]
    assert chair.descriptions[0]["anchor_instance_ids"] == [5]
    assert r.scene_descriptions == []
    r = q.in_box("scene0000_00", (-5, -5, -5), (5, 5, 5), source=["sceneverse/ssg_obj_caption_gpt"])
    assert [d["text"] for h in r.instances for d in h.descriptions] == ["a grey chair"]


def test_view_query_uses_depth_for_occlusion(q):
    r = q.in_view("scene0000_00", 0)
    # The box behind the chair projects into the image but disagrees with the depth; the table is behind the camera
    # side.
    assert ids(r) == [3]
    assert r.instances[0].points_in_region >= 21 * 21 - 2 * 21  # the front face, minus image-border effects


def test_view_query_rejects_invalid_pose_and_missing_frame(q):
    with pytest.raises(DatasetError, match="no valid pose"):
        q.in_view("scene0000_00", 10)
    with pytest.raises(DatasetError, match="no frame 11"):
        q.in_view("scene0000_00", 11)


def test_bev_window_with_yaw(q):
    r = q.in_bev("scene0000_00", 0.5, 0.5, size=1.2)
    assert ids(r) == [3]
    # Rotated by 45 degrees the 1.2 m window reaches 0.85 m along the axes: still only the chair.
    r = q.in_bev("scene0000_00", 0.5, 0.5, size=1.2, yaw=np.pi / 4)
    assert ids(r) == [3] and r.instances[0].points_in_region < 21**3
    big = q.in_bev("scene0000_00", 0.0, 0.0, size=16.8)
    assert sorted(ids(big)) == [3, 5, 7]
    low = q.in_bev("scene0000_00", 0.0, 0.0, size=16.8, z_range=(0.85, 2.0))
    assert sorted(ids(low)) == [3]


def test_instance_at_nearest_within_distance(q):
    pts = np.array([[0.5, 0.5, 0.5], [0.5, 2.2, 0.5], [-2.5, -1.5, 0.9], [5.2, 5.2, 0.2], [0.5, 1.4, 0.5]])
    assert q.instance_at("scene0000_00", pts, 0.2).tolist() == [3, 5, 7, -1, -1]
    assert q.instance_at("scene0000_00", pts, 0.6).tolist() == [3, 5, 7, -1, 3]


def test_instance_at_many_points_is_the_kd_tree_answer(q):
    # enough query points for the sorted search, then for the grid: empty and single-instance cells answered without the
    # tree
    rng = np.random.default_rng(4)
    pts = rng.uniform(-3.0, 3.0, (3 * NEAR_GRID_MIN_QUERIES, 3)).astype(np.float32)
    scene = q.points("scene0000_00")
    for radius in (0.05, 0.2, 0.6):
        dist, idx = cKDTree(scene.xyz).query(pts, k=1, distance_upper_bound=radius)
        expected = np.where(np.isfinite(dist), scene.instance_id[np.minimum(idx, len(scene.xyz) - 1)], -1)
        assert np.array_equal(q.instance_at("scene0000_00", pts, radius), expected)
        scene._grid(radius)
        assert np.array_equal(q.instance_at("scene0000_00", pts, radius), expected)


def test_nearest_instance_builds_its_grid_once_the_queries_would_pay_for_it():
    rng = np.random.default_rng(2)
    xyz = rng.uniform(0, 2, (20000, 3)).astype(np.float32)
    points = ScenePoints(xyz, (xyz[:, 0] > 1).astype(np.int32))
    cells = points._layout(0.2).size
    query = rng.uniform(-0.5, 2.5, (int(NEAR_GRID_BREAK_EVEN * cells * 0.6), 3)).astype(np.float32)
    expected = _tree_answer(points, query, 0.2)
    assert np.array_equal(
        points.nearest_instance(query[: NEAR_GRID_MIN_QUERIES - 1], 0.2), expected[: NEAR_GRID_MIN_QUERIES - 1]
    )
    assert np.array_equal(points.nearest_instance(query, 0.2), expected)
    assert (
        0.2 not in points._grids
    )  # 60 % of the break-even asked: the KD-tree alone (calls under the minimum do not count)
    assert np.array_equal(points.nearest_instance(query, 0.2), expected)
    assert 0.2 in points._grids and 0.3 not in points._grids  # 120 %: built, for that radius only


def test_nearest_instance_grid_agrees_with_the_tree_on_touching_instances():
    # two instances sharing a face, points on a 1 cm lattice, queries at and between the points, and a
    # tiny radius that makes the grid too big for its fine cells (the coarse fallback)
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 2, (20000, 3)).astype(np.float32)
    points = ScenePoints(xyz, np.where(xyz[:, 0] < 1, 1, 2).astype(np.int32))
    query = np.concatenate([xyz[:2000], rng.uniform(-0.5, 2.5, (20000, 3)).astype(np.float32)])
    for radius in (0.001, 0.03, 0.3):
        points._grid(radius)
        assert np.array_equal(points.nearest_instance(query, radius), _tree_answer(points, query, radius)), radius
    answers = points._grid(0.3).answer
    assert (answers == 1).any() and (answers == 2).any()  # the grid does answer, not only the tree


def _tree_answer(points: ScenePoints, query: np.ndarray, radius: float) -> np.ndarray:
    dist, idx = cKDTree(points.xyz).query(query, k=1, distance_upper_bound=radius)
    return np.where(np.isfinite(dist), points.instance_id[np.minimum(idx, len(points.xyz) - 1)], -1)


@pytest.mark.parametrize("offset", [0.0, -1000.0])
def test_nearest_instance_grid_is_exact_among_many_instances(offset):
    # 40 boxes of points in a 6 x 5 x 3 m room, unannotated points left out, far from the origin too
    # (float32 rounding of coordinates near 1 km); queries in the room, off the grid, NaN and float64
    rng = np.random.default_rng(1)
    centres, sizes = rng.uniform([0.5, 0.5, 0.3], [5.5, 4.5, 2.0], (40, 3)), rng.uniform(0.1, 1.0, (40, 3))
    owner = rng.integers(-1, 40, 60000)
    xyz = (
        np.where(
            owner[:, None] >= 0,
            centres[owner] + (rng.random((60000, 3)) - 0.5) * sizes[owner],
            rng.uniform(0, [6, 5, 3], (60000, 3)),
        )
        + offset
    ).astype(np.float32)
    points = ScenePoints(xyz, owner.astype(np.int32))
    # uniform in and around the room, and near the borders between instances (midpoints of two points)
    pairs = rng.integers(0, len(points.xyz), (2, 30000))
    query = np.concatenate(
        [
            rng.uniform(-1, [7, 6, 4], (30000, 3)) + offset,
            (points.xyz[pairs[0]] + points.xyz[pairs[1]]) / 2 + rng.normal(0, 0.02, (30000, 3)),
        ]
    ).astype(np.float32)
    query[:10] = [[1e6, 0, 0], [-1e6, 1e6, -1e6], [np.nan, 0, 0], [0, np.inf, 0], *xyz[:6]]
    finite = np.isfinite(query).all(1)
    for radius in (0.1, 0.5):
        expected = np.full(len(query), -1)  # the KD-tree refuses NaN and inf; the grid answers -1
        expected[finite] = _tree_answer(points, query[finite], radius)
        points._grid(radius)
        assert np.array_equal(points.nearest_instance(query, radius), expected), radius
        assert np.array_equal(points.nearest_instance(query.astype(np.float64), radius), expected), radius
        answered = points._grid(radius).lookup(query)[0] > -2
        assert answered.mean() > 0.5, radius  # most query points never reach the KD-tree


def test_view_queries_keep_recent_depth_decoded(q, monkeypatch):
    first = q.in_view("scene0000_00", 0)
    monkeypatch.setattr(q.reader, "read_frames", lambda *a, **k: pytest.fail("a recent frame's depth was read again"))
    again = q.in_view("scene0000_00", 0)
    assert ids(again) == ids(first) and again.instances[0].points_in_region == first.instances[0].points_in_region
    assert len(q._scene("scene0000_00").depth_m) <= DEPTH_FRAMES_CACHED


def test_unknown_scene_lists_near_matches(q):
    with pytest.raises(DatasetError, match=r"unknown scene 'scene0000_0'.*scene0000_00"):
        q.near_point("scene0000_0", (0, 0, 0), 1.0)


def test_points_of_copies_the_rows_of_indices_of(q):
    points = q.points("scene0000_00")
    wanted = np.array([7, 3, 99])  # instance 99 has no points
    assert np.array_equal(points.points_of(wanted), points.xyz[points.indices_of(wanted)])
    assert points.points_of(np.array([99])).shape == (0, 3)


def test_a_view_query_reads_only_the_row_group_of_its_frame(tmp_path, monkeypatch):
    """`--frame` reads that frame's metadata and depth from its own row group: a 5,500-frame scene costs its
    footer, not a read of every frame's metadata (the whole frames part, as it did)."""
    import pyarrow.parquet as pq

    from g3dlf_data.dataset.catalog import build_catalog
    from g3dlf_data.dataset.shards import write_scene
    from tests.conftest import make_scene

    write_scene(tmp_path, make_scene("scene0000_00"), [], frames_per_row_group=1)  # frames 0, 10, 20
    build_catalog(tmp_path)
    groups, whole = [], []
    read_row_groups, read_table = pq.ParquetFile.read_row_groups, pq.read_table
    monkeypatch.setattr(
        pq.ParquetFile,
        "read_row_groups",
        lambda self, g, **kw: groups.append(list(g)) or read_row_groups(self, g, **kw),
    )
    monkeypatch.setattr(pq, "read_table", lambda source, **kw: whole.append(str(source)) or read_table(source, **kw))
    with RegionQueries(tmp_path) as q:
        seen = q.in_view("scene0000_00", 20)
        with pytest.raises(DatasetError, match=r"no frame 11 \(frames 0\.\.20\); ingest may have kept only every k-th"):
            q.in_view("scene0000_00", 11)
    assert seen.instances and groups == [[2], [2]]  # its metadata, then its depth
    assert not [path for path in whole if "/frames/" in path]
