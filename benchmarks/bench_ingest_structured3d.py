"""Views/s of Structured3D ingest against a Pointcept-style per-view .npy export, in the same run.

A synthetic scene with >= 200 perspective views (default 10 rooms x 20 views at 960x540; the release
renders 1280x720, pass --size 1280x720 for that) is written in the release's native layout. Two ways
through the same files are timed, one after the other, with a warm page cache for both:
- Pointcept-style: per view, read rgb/depth/semantic/instance PNGs with PIL into NumPy, build the camera
  from camera_pose.txt (docs/dataset-formats.md §2.3), back-project the depth to world points as
  Pointcept's preprocessing does, and write ``<out>/<room>_<position>/{color,depth,instance,semantic,
  pose,intrinsics,coord}.npy``;
- ours: `pipelines.ingest_driver.ingest("structured3d", ...)` of the perspective views (frames with their
  PNG bytes verbatim, voxel-fused instance point cloud, instances, manifest, catalog).
Target: ours >= 2x the Pointcept-style views/s. When it misses (or with --profile), our ingest is run
once more under cProfile and the functions of pipelines/sources/structured3d.py, g3dlf_data/scan/fusion.py and
g3dlf_data/dataset/shards.py are listed by own time.

    python benchmarks/bench_ingest_structured3d.py [--rooms 10] [--views-per-room 20] [--size 960x540] [--profile]
"""

from __future__ import annotations

import os

# One BLAS/OpenMP thread per process for both contenders (set before numpy loads): ingest runs one worker
# process per core, and multi-threaded BLAS on a busy 2-core machine made a (N,3)x(3,3) product 10x slower.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import pstats  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from g3dlf_data.synth.structured3d import write_structured3d  # noqa: E402
from pipelines.ingest_driver import ingest  # noqa: E402
from pipelines.sources.structured3d import Options  # noqa: E402

TARGET_RATIO = 2.0
PROFILED_FILES = (
    "pipelines/sources/structured3d.py",
    "g3dlf_data/scan/fusion.py",
    "g3dlf_data/dataset/shards.py",
    "g3dlf_data/scan/geometry.py",
)


def perspective_views(scene_dir: Path) -> list[Path]:
    return sorted(scene_dir.glob("2D_rendering/*/perspective/full/*"))


def warm_cache(views: list[Path]) -> int:
    """Read every file once so that neither contender pays for the first disk read."""
    return sum(len(f.read_bytes()) for view in views for f in view.iterdir())


def camera_from_pose_file(path: Path, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """camera_to_world (OpenCV, metres) and K from ``camera_pose.txt``, as §2.3 describes (float focal lengths)."""
    values = np.array(path.read_text().split(), dtype=np.float64)
    eye, toward, up, xfov, yfov = values[0:3], values[3:6], values[6:9], values[9], values[10]
    forward = toward / np.linalg.norm(toward)
    right = np.cross(forward, up / np.linalg.norm(up))
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(forward, right), forward]).T
    pose[:3, 3] = eye / 1000.0
    k = np.array([[width / 2 / np.tan(xfov), 0, width / 2], [0, height / 2 / np.tan(yfov), height / 2], [0, 0, 1]])
    return pose, k


def pointcept_style_export(views: list[Path], out: Path) -> float:
    """Seconds to turn every view into a folder of .npy arrays plus its back-projected world points."""
    from PIL import Image

    start = time.perf_counter()
    for view in views:
        color = np.array(Image.open(view / "rgb_rawlight.png"))[:, :, :3]
        depth = np.array(Image.open(view / "depth.png"))
        semantic = np.array(Image.open(view / "semantic.png"))
        instance = np.array(Image.open(view / "instance.png"))
        height, width = depth.shape
        pose, k = camera_from_pose_file(view / "camera_pose.txt", width, height)
        rows, cols = np.nonzero(depth)
        z = depth[rows, cols].astype(np.float32) / 1000.0
        camera = np.column_stack([(cols - k[0, 2]) / k[0, 0] * z, (rows - k[1, 2]) / k[1, 1] * z, z])
        coord = (camera @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
        folder = out / f"{view.parents[2].name}_{view.name}"
        folder.mkdir(parents=True)
        for name, array in (
            ("color", color),
            ("depth", depth),
            ("semantic", semantic),
            ("instance", instance),
            ("pose", pose),
            ("intrinsics", k),
            ("coord", coord),
        ):
            np.save(folder / f"{name}.npy", array)
    return time.perf_counter() - start


def our_ingest(root: Path, out: Path) -> float:
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    report = ingest("structured3d", root, out, Options(views=("perspective",)), progress=False)
    elapsed = time.perf_counter() - start
    if report.scenes_failed:
        raise SystemExit(f"ingest failed: {report.scenes_failed}")
    return elapsed


def profile_ingest(root: Path, out: Path, limit: int = 25) -> None:
    """Where our ingest spends its time: own time of our functions, then the heaviest callees overall."""
    shutil.rmtree(out, ignore_errors=True)
    profiler = cProfile.Profile()
    profiler.runcall(ingest, "structured3d", root, out, Options(views=("perspective",)), progress=False)
    stats = pstats.Stats(profiler)
    total = stats.total_tt
    rows = []
    for (filename, line, name), (_, calls, own, cumulative, _) in stats.stats.items():
        if any(filename.endswith(suffix) for suffix in PROFILED_FILES):
            rows.append((cumulative, own, calls, f"{Path(filename).parent.name}/{Path(filename).name}:{line} {name}"))
    print(f"\ncProfile of our ingest ({total:.1f} s under the profiler): our functions by cumulative time")
    print(f"{'cumulative s':>12} {'share':>6} {'own s':>7} {'calls':>7}  function")
    for cumulative, own, calls, label in sorted(rows, reverse=True)[:limit]:
        print(f"{cumulative:>12.2f} {cumulative / total:>6.0%} {own:>7.2f} {calls:>7}  {label}")
    print("\nheaviest functions overall by own time:")
    stats.sort_stats("tottime").print_stats(12)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rooms", type=int, default=10)
    parser.add_argument("--views-per-room", type=int, default=20)
    parser.add_argument("--size", default="960x540", help="perspective view WIDTHxHEIGHT (release: 1280x720)")
    parser.add_argument("--profile", action="store_true", help="profile our ingest even when it meets the target")
    parser.add_argument("--keep", type=Path, default=None, help="write everything here instead of a temp folder")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        start = time.perf_counter()
        release = write_structured3d(
            work / "raw",
            rooms=args.rooms,
            views_per_room=args.views_per_room,
            size=(width, height),
            panorama=False,
            seed=1,
        )
        views = perspective_views(release.scenes[0].folder)
        size_mb = warm_cache(views) / 1e6
        print(
            f"wrote {len(views)} perspective views at {width}x{height} ({size_mb:.0f} MB) in "
            f"{time.perf_counter() - start:.1f} s"
        )
        warmup = write_structured3d(
            work / "warmup_raw", rooms=1, views_per_room=2, size=(width, height), panorama=False, seed=2
        )
        our_ingest(warmup.root, work / "warmup")  # imports and first-call costs out of the timed run
        ours_s = our_ingest(release.root, work / "ours")
        baseline_s = pointcept_style_export(views, work / "pointcept")
        ours, baseline = len(views) / ours_s, len(views) / baseline_s
        print(f"\n{'method':<34} {'views/s':>8} {'seconds':>8}")
        print(f"{'Pointcept-style per-view .npy':<34} {baseline:>8.1f} {baseline_s:>8.1f}")
        print(f"{'g3dlf-data ingest':<34} {ours:>8.1f} {ours_s:>8.1f}")
        print(f"\nours / Pointcept-style: {ours / baseline:.2f}x (target >= {TARGET_RATIO:.0f}x)")
        if args.profile or ours / baseline < TARGET_RATIO:
            profile_ingest(release.root, work / "profiled")


if __name__ == "__main__":
    main()
