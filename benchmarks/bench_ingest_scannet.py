"""Frames/s of ScanNet ingest against a SensReader-style export and a plain read, in the same run.

A synthetic scene of >= 1,000 full-resolution frames (1296x968 JPEG colour, 640x480 zlib depth) is
written in the native `.sens` format. Three ways through it are timed (warm page cache for all):
- plain read: sequential 8 MB reads of the `.sens` bytes (the floor);
- SensReader-style: what the official SensorData.py export does per frame (decode the JPEG and
  write it again as JPEG, decompress depth and write a 16-bit PNG, write the pose as text);
- ours: `g3dlf_data.ingest.ingest` of the scene (frames, points, instances, manifest, catalog).
Peak memory of our ingest is measured in a child process at two frame counts, to show it does not
grow with the number of frames.

    python benchmarks/bench_ingest_scannet.py [--frames 1000] [--baseline-frames 200]
"""

from __future__ import annotations

import argparse
import json
import os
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
from pipelines.scannet import SensFile  # noqa: E402

FULL_COLOR, FULL_DEPTH = (1296, 968), (640, 480)


def plain_read(path: Path) -> float:
    start = time.perf_counter()
    with open(path, "rb", buffering=0) as f:
        while f.read(8 << 20):
            pass
    return time.perf_counter() - start


def copy_file(path: Path, target: Path) -> float:
    """Writing the same bytes once, durably (copy + fsync): the floor for any ingest that stores them."""
    start = time.perf_counter()
    shutil.copyfile(path, target)
    with open(target, "rb") as f:
        os.fsync(f.fileno())
    elapsed = time.perf_counter() - start
    target.unlink()
    return elapsed


def sensreader_export(path: Path, out: Path, limit: int) -> tuple[float, int]:
    """The official exporter's work per frame: decode + re-encode colour, depth -> 16-bit PNG, pose -> text."""
    import cv2

    sens = SensFile(path)
    for sub in ("color", "depth", "pose"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    indices = list(range(min(limit, sens.num_frames)))
    w, h = sens.depth_width, sens.depth_height
    start = time.perf_counter()
    for i, color, depth in sens.payloads(indices):
        image = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR)
        cv2.imwrite(str(out / "color" / f"{i}.jpg"), image)
        depth_image = np.frombuffer(zlib.decompress(depth), "<u2").reshape(h, w)
        cv2.imwrite(str(out / "depth" / f"{i}.png"), depth_image)
        np.savetxt(out / "pose" / f"{i}.txt", sens.poses[i].reshape(4, 4), fmt="%f")
    return time.perf_counter() - start, len(indices)


_CHILD = """
import json, sys, time
from g3dlf_data.ingest import ingest
root, out = sys.argv[1], sys.argv[2]
start = time.perf_counter()
report = ingest("scannet", root, out, progress=False)
elapsed = time.perf_counter() - start
assert not report.scenes_failed, report.scenes_failed
# VmHWM is this process's own peak (ru_maxrss would include the parent's size at fork time)
peak_kb = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0])
print(json.dumps({"seconds": elapsed, "peak_rss_mb": peak_kb / 1024}))
"""


def ours(root: Path, out: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(root), str(out)], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[1])
    if proc.returncode:
        raise SystemExit(proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--baseline-frames", type=int, default=200, help="frames the slow SensReader baseline exports")
    parser.add_argument("--distinct-views", type=int, default=12, help="rendered views cycled through the frames")
    parser.add_argument("--keep", type=Path, default=None, help="write the scenes here instead of a temp folder")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        runs = {}
        for frames in sorted({max(args.frames // 4, 50), args.frames}):
            t = time.perf_counter()
            release = write_scannet_release(work / f"raw{frames}", scenes=1, frames=frames, color_size=FULL_COLOR,
                                            depth_size=FULL_DEPTH, distinct_views=args.distinct_views, seed=1)
            scene = release.scenes[0]
            sens = release.scans_dir / scene.scene_id / f"{scene.scene_id}.sens"
            print(f"wrote {frames} frames ({sens.stat().st_size / 1e6:.0f} MB .sens) in {time.perf_counter() - t:.1f} s")
            plain_read(sens)  # warm the page cache for every contender
            runs[frames] = (release, sens, ours(release.root, work / f"ours{frames}"))
        release, sens, result = runs[args.frames]
        n = args.frames
        plain = min(plain_read(sens) for _ in range(3))
        copy = min(copy_file(sens, work / "copy.sens") for _ in range(2))
        baseline_s, baseline_n = sensreader_export(sens, work / "sensreader", args.baseline_frames)
        ours_fps = n / result["seconds"]
        plain_fps = n / plain
        baseline_fps = baseline_n / baseline_s
        print(f"\n{'method':<28} {'frames/s':>10}")
        print(f"{'plain sequential read':<28} {plain_fps:>10.0f}   (warm page cache)")
        print(f"{'copy + fsync of the .sens':<28} {n / copy:>10.0f}   (writing the same bytes once)")
        print(f"{'SensReader-style export':<28} {baseline_fps:>10.1f}   ({baseline_n} frames)")
        print(f"{'g3dlf-data ingest':<28} {ours_fps:>10.0f}")
        print(f"\nours / SensReader-style: {ours_fps / baseline_fps:.1f}x (target >= 10x)")
        print(f"plain read / ours:       {plain_fps / ours_fps:.2f}x (target <= 3x)")
        print(f"copy + fsync / ours:     {n / copy / ours_fps:.2f}x (how far ours is from just storing the bytes)")
        small = min(runs)
        print(f"peak RSS of ingest: {runs[small][2]['peak_rss_mb']:.0f} MB at {small} frames, "
              f"{result['peak_rss_mb']:.0f} MB at {n} frames (must not grow with frames)")


if __name__ == "__main__":
    main()
