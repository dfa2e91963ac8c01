"""Render benchmark: views/s of the Open3D ray-cast renderer vs trimesh's ray casting, on an HM3D-style scene.

In: ``--views N`` (our renderer, default 24 = two 12-view panoramas), ``--baseline-rays M``.
Out: printed views/s of both renderers at 640x480 and their ratio (target >= 5x).

The scene is a synthetic HM3D house (`g3dlf_data.synth.hm3d`) whose RGB glb is subdivided to
~475k triangles, loaded exactly as the HM3D reader loads it. Both renderers produce the same
things per pixel: first hit on the RGB mesh, nearest-texel colour, z-depth and the semantic id
from a second cast on the semantic mesh. trimesh without embree falls back to its pure-numpy
``ray_triangle`` intersector, far too slow for whole views, so it runs on ``M`` random pixels of
the first view and its views/s is extrapolated from its rays/s (printed as such). That
intersector needs the ``rtree`` index (a dev dependency).

Run: ``python benchmarks/bench_render_hm3d.py [--views N] [--baseline-rays M]`` (about a minute).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from g3dlf_data.dataset.report import SceneReport
from g3dlf_data.scan.geometry import pixel_rays
from g3dlf_data.scan.mesh_raycast import ColorIdTable, RaycastRenderer, TexturedMesh, load_glb
from g3dlf_data.synth.hm3d import write_hm3d
from pipelines.sources.hm3d import VIEWS_PER_PANORAMA, Options, camera_to_world, parse_semantic_txt, pinhole_intrinsics

RGB_SUBDIVISIONS = 6  # the house's 116 RGB triangles x 4^6 = 475,136
CAMERA_SPOTS = np.array([[2.0, 1.5, 1.25], [5.6, 2.9, 1.25], [1.4, 2.2, 1.25], [6.0, 1.0, 1.25]])


def trimesh_first_hits(
    mesh: TexturedMesh, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """First hits with trimesh: (face, distance, Open3D-style barycentrics), inf distance on a miss."""
    import trimesh
    from trimesh.triangles import points_to_barycentric

    try:
        import rtree  # noqa: F401  (the spatial index trimesh's own intersector needs without embree)
    except ImportError:
        raise SystemExit("the trimesh baseline needs the rtree package: pip install -e '.[dev]'") from None
    triangles = mesh.vertices[mesh.faces].astype(np.float64)
    intersector = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).ray
    faces, rays, locations = intersector.intersects_id(origins, directions, multiple_hits=False, return_locations=True)
    how = "trimesh RayMeshIntersector.intersects_id (rtree)"
    face = np.full(len(origins), -1, dtype=np.int64)
    distance = np.full(len(origins), np.inf)
    barycentric = np.zeros((len(origins), 2))
    face[rays] = faces
    distance[rays] = np.einsum("nd,nd->n", locations - origins[rays], directions[rays])
    if len(faces):
        barycentric[rays] = points_to_barycentric(triangles[faces], locations)[:, 1:]
    return face, distance, barycentric, how


def trimesh_render_pixels(
    color_mesh: TexturedMesh, label_mesh: TexturedMesh, table: ColorIdTable, origins, directions, ray_length
):
    """What `RaycastRenderer.render_views` computes, for a subset of pixels, with trimesh casts."""
    face, distance, barycentric, how = trimesh_first_hits(color_mesh, origins, directions)
    hit = face >= 0
    rgb = np.zeros((len(face), 3), dtype=np.uint8)
    rgb[hit] = color_mesh.colors_at(face[hit], barycentric[hit])
    depth = np.where(hit, distance / ray_length, 0.0)
    label_face, _, label_bary, _ = trimesh_first_hits(label_mesh, origins, directions)
    ids = np.full(len(face), -1, dtype=np.int32)
    ids[label_face >= 0] = table.lookup(label_mesh.colors_at(label_face[label_face >= 0], label_bary[label_face >= 0]))
    return rgb, depth, ids, how


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=24, help="views for our renderer (rendered 12 per ray batch)")
    parser.add_argument("--baseline-rays", type=int, default=64, help="random pixels of view 0 cast with trimesh")
    args = parser.parse_args()

    options = Options()
    intrinsics = pinhole_intrinsics(options)
    with tempfile.TemporaryDirectory() as folder:
        scene = write_hm3d(Path(folder), rgb_subdivisions=RGB_SUBDIVISIONS).scenes[0]
        color_mesh, label_mesh = load_glb(scene.glb), load_glb(scene.semantic_glb)
        objects = parse_semantic_txt(scene.semantic_txt, SceneReport(scene.scene_id))
    table = ColorIdTable.from_colors(
        np.array([o.color for o in objects], dtype=np.uint8), np.array([o.instance_id for o in objects])
    )
    print(
        f"mesh: {len(color_mesh.faces):,} RGB triangles, {len(label_mesh.faces):,} semantic triangles; views "
        f"{intrinsics.width}x{intrinsics.height}"
    )

    start = time.perf_counter()
    renderer = RaycastRenderer(color_mesh, label_mesh, table)
    poses = [
        camera_to_world(CAMERA_SPOTS[(k // VIEWS_PER_PANORAMA) % len(CAMERA_SPOTS)], 2 * np.pi * k / VIEWS_PER_PANORAMA)
        for k in range(args.views)
    ]
    first = renderer.render(intrinsics, poses[0])  # builds the BVH, which Open3D does lazily on first use
    print(f"BVH build + first view: {time.perf_counter() - start:.2f} s")
    start = time.perf_counter()
    for batch in range(0, len(poses), VIEWS_PER_PANORAMA):
        renderer.render_views(intrinsics, poses[batch : batch + VIEWS_PER_PANORAMA])
    ours = len(poses) / (time.perf_counter() - start)
    print(f"open3d RaycastingScene: {ours:.3g} views/s  ({len(poses)} views, measured)")

    camera_rays = pixel_rays(intrinsics).reshape(-1, 3)
    ray_length = np.linalg.norm(camera_rays, axis=1)
    pixels = np.random.default_rng(0).choice(len(camera_rays), args.baseline_rays, replace=False)
    directions = (camera_rays[pixels] / ray_length[pixels, None]) @ poses[0][:3, :3].T
    origins = np.tile(poses[0][:3, 3], (len(pixels), 1))
    start = time.perf_counter()
    rgb, depth, ids, how = trimesh_render_pixels(color_mesh, label_mesh, table, origins, directions, ray_length[pixels])
    seconds_per_view = (time.perf_counter() - start) / len(pixels) * len(camera_rays)
    baseline = 1.0 / seconds_per_view
    print(f"{how}: {baseline:.3g} views/s  (extrapolated from {len(pixels)} rays: {seconds_per_view:,.0f} s per view)")

    depth_error = np.abs(depth - first.depth.reshape(-1)[pixels]).max()
    same_ids = (ids == first.ids.reshape(-1)[pixels]).mean()
    print(f"agreement on those pixels: max |depth difference| {depth_error:.2e} m, same ids {same_ids:.0%}")
    ratio = ours / baseline
    print(f"speed-up: {ratio:,.0f}x (target >= 5x: {'met' if ratio >= 5 else 'NOT met'})")


if __name__ == "__main__":
    main()
