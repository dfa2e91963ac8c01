"""Latency of region queries and throughput of `instance_at`, through the library API.

A synthetic scene of >= 200k points and 50 instances is written through the shard writer; each
query kind runs many times at random places (p50/p95 of wall-clock, and p50 of this process's CPU time,
which other jobs on a shared machine do not inflate), and `instance_at` is compared with a brute-force
numpy nearest-point baseline on the same query points, in the same run. View queries run twice: on
frames never queried before (each reads and decodes its depth) and on recent frames (their decoded
depth is kept, `DEPTH_FRAMES_CACHED`). `instance_at` is timed with the KD-tree on all cores and on one
thread, with the share of query points its grid answers without the tree; a last line states each
target's margin in wall-clock and in CPU time.

    python benchmarks/bench_query_region.py [--points 200000] [--instances 50] [--queries 200]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from g3dlf_data.dataset.catalog import build_catalog  # noqa: E402
from g3dlf_data.dataset.shards import write_scene  # noqa: E402
from g3dlf_data.regions.queries import _SEARCH, NEAR_GRID_BREAK_EVEN, RegionQueries  # noqa: E402
from g3dlf_data.scan.scene import Frame, Instance, Intrinsics, PointCloud, Scene  # noqa: E402

ROOM = np.array([8.0, 6.0, 3.0])
FRAMES = 64


def synthetic_scene(num_points: int, num_instances: int, rng: np.random.Generator) -> Scene:
    """Instances are boxes of random size scattered in an 8 x 6 x 3 m room; 10 % of points unannotated."""
    centres = rng.uniform([0.5, 0.5, 0.3], ROOM - [0.5, 0.5, 1.0], (num_instances, 3))
    sizes = rng.uniform(0.2, 1.2, (num_instances, 3))
    owner = rng.integers(-1, num_instances, num_points)
    owner[rng.random(num_points) < 0.1] = -1
    xyz = np.where(
        owner[:, None] >= 0,
        centres[owner] + (rng.random((num_points, 3)) - 0.5) * sizes[owner],
        rng.uniform(0, ROOM, (num_points, 3)),
    )
    points = PointCloud(
        xyz.astype(np.float32),
        np.zeros((num_points, 3), np.uint8),
        owner.astype(np.int32),
        np.zeros(num_points, np.int16),
    )
    instances = [Instance(i, f"object{i}", f"object{i}", 40) for i in range(num_instances)]
    depth_k = Intrinsics(320, 240, 288.0, 288.0, 159.5, 119.5)

    def frames():
        for i in range(FRAMES):
            pose = np.eye(4)
            yaw = i * 2 * np.pi / FRAMES
            # camera looks horizontally from the room centre, rotating about z
            forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
            pose[:3, :3] = np.column_stack([right, [0, 0, -1], forward])
            pose[:3, 3] = [4.0, 3.0, 1.4]
            depth = np.full((240, 320), 3000, np.uint16)
            yield Frame(
                i,
                pose,
                True,
                b"\xff\xd8\xff\xd9",
                "jpeg",
                depth_k,
                zlib.compress(depth.tobytes(), 4),
                "zlib_u16le",
                depth_k,
                1000.0,
            )

    return Scene("bench0000_00", "scannet", "train", frames, points, instances, [], {"raw_to_world": np.eye(4)})


def percentiles(times: list[float]) -> tuple[float, float]:
    ms = np.array(times) * 1000
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


def timed(run, repeats: int) -> tuple[float, float, float]:
    """(p50 ms, p95 ms wall-clock, p50 ms CPU) of ``run()`` over ``repeats`` calls."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        run()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return (*percentiles(wall), percentiles(cpu)[0])


def brute_force_instance_at(
    xyz: np.ndarray, ids: np.ndarray, query: np.ndarray, max_dist: float, chunk: int = 256
) -> np.ndarray:
    out = np.full(len(query), -1, dtype=np.int32)
    for s in range(0, len(query), chunk):
        d2 = ((query[s : s + chunk, None, :] - xyz[None, :, :]) ** 2).sum(-1)
        nearest = d2.argmin(1)
        ok = d2[np.arange(len(nearest)), nearest] <= max_dist**2
        out[s : s + chunk][ok] = ids[nearest[ok]]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--instances", type=int, default=50)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--lookup-points", type=int, default=1_000_000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "dataset"
        scene = synthetic_scene(args.points, args.instances, rng)
        write_scene(out, scene, [])
        build_catalog(out)
        with RegionQueries(out) as q:
            sid = scene.scene_id
            q.points(sid)  # first touch loads the scene's points (reported separately)
            t = time.perf_counter()
            q._cache.clear()
            q.points(sid)
            load_ms = (time.perf_counter() - t) * 1000
            fresh_frames = iter(rng.permutation(FRAMES).tolist())
            kinds = {
                "point (r=1 m)": lambda: q.near_point(sid, rng.uniform(0, ROOM), 1.0),
                "box (2 m cube)": lambda: (lambda c: q.in_box(sid, c - 1, c + 1))(rng.uniform(0, ROOM)),
                "bev (16.8 m, yaw)": lambda: q.in_bev(
                    sid, *rng.uniform(0, ROOM[:2]), size=16.8, yaw=rng.uniform(-np.pi, np.pi)
                ),
                "bev (4 m, yaw)": lambda: q.in_bev(
                    sid, *rng.uniform(0, ROOM[:2]), size=4.0, yaw=rng.uniform(-np.pi, np.pi)
                ),
                "frame, new frames": lambda: q.in_view(sid, next(fresh_frames)),
                "frame, recent frames": lambda: q.in_view(sid, int(rng.integers(0, 8))),
            }
            print(
                f"scene: {args.points} points, {args.instances} instances, {FRAMES} frames; first load of the scene's "
                f"points: {load_ms:.1f} ms"
            )
            print(f"{'query':<22} {'p50 ms':>8} {'p95 ms':>8} {'p50 CPU ms':>11}   (target p50 < 5 ms)")
            figures = {}
            for name, run in kinds.items():
                if name != "frame, new frames":
                    run()
                figures[name] = p50, p95, cpu50 = timed(
                    run, FRAMES - 1 if name == "frame, new frames" else args.queries
                )
                print(
                    f"{name:<22} {p50:8.2f} {p95:8.2f} {cpu50:11.2f}   "
                    f"{'OK' if p50 < 5 else 'MISSED'}{'' if cpu50 < 5 else ' (CPU too)'}"
                )

            pts = q.points(sid)
            lookup = rng.uniform(0, ROOM, (args.lookup_points, 3)).astype(np.float32)
            t = time.perf_counter()
            q.instance_at(sid, lookup, 0.5)  # a first call: the KD-tree alone (the grid does not pay off yet)
            tree_rate = len(lookup) / (time.perf_counter() - t)
            t = time.process_time()
            by_grid = float((pts._grid(0.5).lookup(lookup)[0] > _SEARCH).mean())  # the grid later calls get
            build_s = time.process_time() - t
            rates, cpu_rates, one_core = [], [], []
            for _ in range(3):
                t, c = time.perf_counter(), time.process_time()
                ours = q.instance_at(sid, lookup, 0.5)
                rates.append(len(lookup) / (time.perf_counter() - t))
                cpu_rates.append(len(lookup) / (time.process_time() - c))
                t = time.perf_counter()
                pts.nearest_instance(lookup, 0.5, workers=1)
                one_core.append(len(lookup) / (time.perf_counter() - t))
            sample = lookup[:2000]
            t = time.perf_counter()
            brute = brute_force_instance_at(pts.xyz, pts.instance_id, sample, 0.5)
            brute_rate = len(sample) / (time.perf_counter() - t)
            agree = float((brute == ours[:2000]).mean())
            rate, cpu_rate = max(rates), max(cpu_rates)
            print(
                f"instance_at: {rate / 1e6:.2f} M points/s wall-clock, {cpu_rate / 1e6:.2f} M points per CPU-second "
                f"(all threads; target >= 1 M/s), {max(one_core) / 1e6:.2f} M points/s with one KD-tree thread; "
                f"vs brute-force numpy {brute_rate / 1e3:.1f} k points/s -> {rate / brute_rate:.0f}x; agreement "
                f"{agree:.4f}"
            )
            print(
                f"instance_at: the grid answers {by_grid:.1%} of these points, the KD-tree searches the rest; it took "
                f"{build_s:.2f} CPU s to build, once per scene and radius, after calls of {NEAR_GRID_BREAK_EVEN:g} "
                "points a "
                f"cell (here {NEAR_GRID_BREAK_EVEN * pts._layout(0.5).size / 1e6:.1f} M) went to the KD-tree alone: "
                f"{tree_rate / 1e6:.2f} M points/s on the first call (building the KD-tree too)"
            )
            new_p50, _, new_cpu = figures["frame, new frames"]
            print(
                f"margin: instance_at x{rate / 1e6:.1f} the 1 M/s target wall-clock, x{cpu_rate / 1e6:.1f} per "
                "CPU-second (so it "
                f"holds with one free core); frame, new frames p50 x{5 / new_p50:.1f} under 5 ms wall-clock, "
                f"x{5 / new_cpu:.1f} in CPU "
                f"(a busy machine inflates wall-clock, not CPU ms; the CPU ms hold on any 2-core machine as fast per "
                "core as this one)"
            )
            if agree < 1:
                raise SystemExit("instance_at disagrees with the brute-force nearest point")


if __name__ == "__main__":
    main()
