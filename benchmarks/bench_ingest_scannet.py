"""Frames/s of ScanNet ingest against copy + fsync, a SensReader-style export and a plain read, in one run.

Three kinds of synthetic scene are written in the native `.sens` format:
- real-size (the default first row): what ScanNet weighs, ~660 KB a frame (1296x968 JPEG of
  textured, grainy content + noisy 640x480 zlib depth) and a ~120k-vertex mesh;
- heavy (second row): the same scene with JPEG quality 95, ~800 KB a frame: a heavier scene
  than the real-size one;
- light (third row): the same resolutions of clean renderings, ~167 KB a frame.
Four ways through one scene are timed (warm page cache for all):
- plain read: sequential 8 MB reads of the `.sens` bytes;
- copy + fsync: writing the same bytes once, durably (the floor for anything that stores them);
- SensReader-style: what the official SensorData.py export does per frame (decode the JPEG and
  write it again as JPEG, decompress depth and write a 16-bit PNG, write the pose as text);
- ours: `pipelines.ingest_driver.ingest` of the scene (frames, points, instances, manifest, catalog), in a
  warm process (libraries imported, as in a worker after its first scene), and as the `g3dlf-data ingest`
  command in a fresh process (every import counted, as a user running it on one scene sees it).
Each is given in wall-clock seconds and process CPU seconds (which other jobs on the machine do
not inflate). Then ours on two real-size scenes with 1 and 2 local workers, and our peak memory at
two frame counts (it must not grow with the number of frames).

    python benchmarks/bench_ingest_scannet.py [--frames 1000] [--baseline-frames 200]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from g3dlf_data.synth.scannet import write_scannet_release  # noqa: E402
from pipelines.sources.scannet import SensFile  # noqa: E402

FULL_COLOR, FULL_DEPTH = (1296, 968), (640, 480)
HEAVY_JPEG_QUALITY = 95  # ~800 KB a frame at real size (quality 92, the real-size default: ~660 KB)


def timed(work) -> tuple[float, float]:
    """(wall seconds, this process's CPU seconds) of ``work()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    work()
    return time.perf_counter() - wall, time.process_time() - cpu


def plain_read(path: Path) -> tuple[float, float]:
    def read() -> None:
        with open(path, "rb", buffering=0) as f:
            while f.read(8 << 20):
                pass

    return timed(read)


def copy_file(path: Path, target: Path) -> tuple[float, float]:
    """Writing the same bytes once, durably (copy + fsync): the floor for any ingest that stores them."""

    def copy() -> None:
        shutil.copyfile(path, target)
        with open(target, "rb") as f:
            os.fsync(f.fileno())

    result = timed(copy)
    target.unlink()
    return result


def sensreader_export(path: Path, out: Path, limit: int) -> tuple[float, float, int]:
    """The official exporter's work per frame: decode + re-encode colour, depth -> 16-bit PNG, pose -> text."""
    import cv2

    sens = SensFile(path)
    for sub in ("color", "depth", "pose"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    indices = list(range(min(limit, sens.num_frames)))
    w, h = sens.depth_width, sens.depth_height
    start, cpu = time.perf_counter(), time.process_time()
    for i, color, depth in sens.payloads(indices):
        image = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR)
        cv2.imwrite(str(out / "color" / f"{i}.jpg"), image)
        depth_image = np.frombuffer(zlib.decompress(depth), "<u2").reshape(h, w)
        cv2.imwrite(str(out / "depth" / f"{i}.png"), depth_image)
        np.savetxt(out / "pose" / f"{i}.txt", sens.poses[i].reshape(4, 4), fmt="%f")
    return time.perf_counter() - start, time.process_time() - cpu, len(indices)


# A warm worker process, as a Ray worker or pool process is after its first scene: the libraries
# ingest uses are imported before the clock starts.
_CHILD = """
import json, sys, time
import duckdb, pyarrow as pa, pyarrow.parquet, pipelines.sources.scannet
from pipelines.ingest_driver import ingest
root, out, workers = sys.argv[1], sys.argv[2], int(sys.argv[3])
pool_start = 0.0
if workers > 1:  # what ingest's spawn pool pays before its first scene, timed apart
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    pool_start = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(exec, ["import duckdb, pyarrow.parquet, pipelines.sources.scannet"] * workers))
    pool_start = time.perf_counter() - pool_start
start, cpu = time.perf_counter(), time.process_time()
report = ingest("scannet", root, out, workers=workers, progress=False)
elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
assert not report.scenes_failed, report.scenes_failed
# VmHWM is this process's own peak (ru_maxrss would include the parent's size at fork time)
peak_kb = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0])
print(json.dumps({"seconds": elapsed, "cpu_seconds": cpu, "peak_rss_mb": peak_kb / 1024, "pool_start_s": pool_start}))
"""


def ours(root: Path, out: Path, workers: int = 1) -> dict:
    """Our ingest in a fresh process; CPU seconds include its worker processes (they are its children)."""
    shutil.rmtree(out, ignore_errors=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(root), str(out), str(workers)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    if proc.returncode:
        raise SystemExit(proc.stderr)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    if workers > 1:  # the pool's processes are the child's children: count them from the outside
        result["cpu_seconds"] = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return result


def ours_cold(root: Path, out: Path) -> tuple[float, float]:
    """`g3dlf-data ingest` as a user types it: a fresh process, every import and the catalog included; wall
    and CPU seconds from the outside."""
    shutil.rmtree(out, ignore_errors=True)
    command = [sys.executable, "-m", "cli.data", "ingest", "scannet", str(root), "--out", str(out), "--no-progress"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    wall = time.perf_counter() - start
    if proc.returncode:
        raise SystemExit(proc.stderr)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime


def sens_of(release) -> Path:
    scene = release.scenes[0]
    return release.scans_dir / scene.scene_id / f"{scene.scene_id}.sens"


def one_scene_rows(name: str, release, work: Path, baseline_frames: int) -> dict:
    """Every contender on the release's one scene; frames/s by wall clock and by CPU seconds."""
    sens = sens_of(release)
    n = SensFile(sens).num_frames
    plain_read(sens)  # warm the page cache for every contender
    plain = min(plain_read(sens) for _ in range(3))
    copy = min(copy_file(sens, work / "copy.sens") for _ in range(2))
    base_wall, base_cpu, base_n = sensreader_export(sens, work / f"sensreader-{name}", baseline_frames)
    shutil.rmtree(work / f"sensreader-{name}")
    runs = [ours(release.root, work / f"ours-{name}") for _ in range(2)]
    best = min(runs, key=lambda r: r["seconds"])
    cold = [ours_cold(release.root, work / f"cold-{name}") for _ in range(2)]
    return {
        "frames": n,
        "mb_per_frame": sens.stat().st_size / n / 1e6,
        "plain": (n / plain[0], n / plain[1]),
        "copy": (n / copy[0], n / max(copy[1], 1e-9)),
        "sensreader": (base_n / base_wall, base_n / base_cpu),
        "ours": (n / best["seconds"], n / min(r["cpu_seconds"] for r in runs)),
        "cold": (n / min(wall for wall, _ in cold), n / min(cpu for _, cpu in cold)),
        "peak_rss_mb": best["peak_rss_mb"],
    }


def print_rows(name: str, r: dict) -> None:
    print(f"\n{name}: {r['frames']} frames, {r['mb_per_frame'] * 1000:.0f} KB a frame")
    print(f"  {'method':<30} {'frames/s (wall)':>16} {'frames per CPU-s':>17}")
    labels = {
        "plain": "plain sequential read",
        "copy": "copy + fsync of the .sens",
        "sensreader": "SensReader-style export",
        "ours": "g3dlf-data ingest (warm)",
        "cold": "g3dlf-data ingest (cold CLI)",
    }
    for key, label in labels.items():
        wall, cpu = r[key]
        print(f"  {label:<30} {wall:>16.1f} {cpu:>17.1f}")
    ours_wall, ours_cpu = r["ours"]
    print(f"  copy + fsync / ours:      {r['copy'][0] / ours_wall:.2f}x wall (target <= 1.3x)")
    print(
        f"  ours / SensReader-style:  {ours_wall / r['sensreader'][0]:.1f}x wall, "
        f"{ours_cpu / r['sensreader'][1]:.1f}x CPU (target >= 10x)"
    )
    cold_wall, cold_cpu = r["cold"]
    print(
        f"  cold CLI / SensReader:    {cold_wall / r['sensreader'][0]:.1f}x wall, "
        f"{cold_cpu / r['sensreader'][1]:.1f}x CPU (target >= 10x; {r['frames'] / cold_wall:.2f} s a scene)"
    )
    print(f"  plain read / ours:        {r['plain'][0] / ours_wall:.2f}x wall")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=1000, help="frames of the one-scene runs")
    parser.add_argument("--baseline-frames", type=int, default=200, help="frames the slow SensReader baseline exports")
    parser.add_argument("--distinct-views", type=int, default=12, help="rendered views cycled through the frames")
    parser.add_argument("--keep", type=Path, default=None, help="write the scenes here instead of a temp folder")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)

        def release(name: str, frames: int, scenes: int = 1, real_size: bool = True, jpeg_quality: int | None = None):
            t = time.perf_counter()
            sizes = {} if real_size else {"color_size": FULL_COLOR, "depth_size": FULL_DEPTH}
            made = write_scannet_release(
                work / name,
                scenes=scenes,
                frames=frames,
                distinct_views=args.distinct_views,
                seed=1,
                real_size=real_size,
                jpeg_quality=jpeg_quality,
                **sizes,
            )
            mb = sens_of(made).stat().st_size / 1e6
            print(
                f"wrote {name}: {scenes} scene(s) x {frames} frames ({mb:.0f} MB .sens each) in "
                f"{time.perf_counter() - t:.1f} s"
            )
            return made

        real = release("real", args.frames)
        heavy = release("heavy", args.frames, jpeg_quality=HEAVY_JPEG_QUALITY)
        light = release("light", args.frames, real_size=False)
        small = release("real-small", max(args.frames // 4, 50))
        two = release("real-two", max(args.frames // 2, 50), scenes=2)

        rows = {
            "real-size": one_scene_rows("real", real, work, args.baseline_frames),
            "heavy": one_scene_rows("heavy", heavy, work, args.baseline_frames),
            "light": one_scene_rows("light", light, work, args.baseline_frames),
        }
        for name, r in rows.items():
            print_rows(name, r)

        frames_two = 2 * max(args.frames // 2, 50)
        print(f"\nours on 2 real-size scenes ({frames_two} frames), local workers:")
        for workers in (1, 2):
            r = ours(two.root, work / f"two-{workers}", workers)
            warm = r["seconds"] - r["pool_start_s"]
            print(
                f"  --workers {workers}: {2 / r['seconds']:.3f} scenes/s, {frames_two / r['seconds']:.0f} frames/s "
                "wall, "
                f"{frames_two / r['cpu_seconds']:.0f} frames per CPU-s"
                + (
                    f" (includes {r['pool_start_s']:.1f} s of pool start-up; {frames_two / warm:.0f} frames/s without)"
                    if r["pool_start_s"]
                    else ""
                )
            )
        low = ours(small.root, work / "ours-small")
        print(
            f"\npeak RSS of ingest: {low['peak_rss_mb']:.0f} MB at {max(args.frames // 4, 50)} frames, "
            f"{rows['real-size']['peak_rss_mb']:.0f} MB at {args.frames} frames (real-size; must not grow with frames)"
        )


if __name__ == "__main__":
    main()
