"""Frames/s of `ingest reference` against a copy + fsync and the reference trainer's own loading of the same files.

Input: a real-size reference ``data/`` folder made the way users get one: synthetic ScanNet scenes at the size of
real scans (``synth scannet --real-size``: 1296x968 grainy JPEG colour, noisy 640x480 depth, ~120k-vertex
meshes) ingested and exported with `export-reference` at its default 320x240 (``--every`` 1 by default, so a
short synthetic scan yields as many frames as a long real one does at every 20th). Four ways through the same
files are timed, warm page cache for all, wall clock and process CPU seconds:
- plain read: every file of the scenes read once (the floor for reading them);
- copy + fsync: every file copied and fsynced (writing the same bytes once, durably: the floor for any ingest that
  stores them);
- reference-style load: what the reference trainer does with a scene (``cv2.imread`` of each JPEG and depth PNG,
  ``np.loadtxt`` of each pose, ``torch.load`` of the two ``.pth``, the 3dff JSON parsed once);
- ours: `pipelines.ingest_driver.ingest` of the folder (frames, points, instances, descriptions, manifest,
  catalog) in a warm process (libraries imported, as in a worker after its first scene).

    python benchmarks/bench_ingest_reference.py [--scenes 2] [--frames 300] [--every 1]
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
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from g3dlf_data.synth.scannet import write_scannet_release  # noqa: E402
from pipelines.ingest_driver import LanguageInputs, ingest  # noqa: E402
from pipelines.reference_export import (  # noqa: E402
    ALIGN_FILE,
    ANNOTATION_FILES,
    FRAMES_DIR,
    LABELS_DIR,
    POINTS_DIR,
    export_reference,
)


def timed(work) -> tuple[float, float]:
    """(wall seconds, this process's CPU seconds) of ``work()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    work()
    return time.perf_counter() - wall, time.process_time() - cpu


def scene_files(data: Path) -> list[Path]:
    """Every file `ingest reference` reads for the folder's scenes (frames, point clouds, label maps, align matrices,
    3dff language)."""
    files = sorted(p for p in (data / FRAMES_DIR).rglob("*") if p.is_file())
    files += sorted((data / POINTS_DIR).glob("*.pth")) + sorted((data / LABELS_DIR).glob("*.pth"))
    return [*files, data / ALIGN_FILE, data / ANNOTATION_FILES["scannet"]]


def plain_read(files: list[Path]) -> tuple[float, float]:
    def read() -> None:
        for path in files:
            with open(path, "rb", buffering=0) as f:
                while f.read(8 << 20):
                    pass

    return timed(read)


def copy_fsync(files: list[Path], data: Path, target: Path) -> tuple[float, float]:
    def copy() -> None:
        for path in files:
            out = target / path.relative_to(data)
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, out)
            with open(out, "rb") as f:
                os.fsync(f.fileno())

    result = timed(copy)
    shutil.rmtree(target)
    return result


def reference_style_load(data: Path) -> tuple[float, float]:
    """The reference trainer's reads of every scene: decode each frame, parse each pose, load the two .pth."""
    import cv2
    import torch

    def load() -> None:
        json.loads((data / ANNOTATION_FILES["scannet"]).read_bytes())
        for scene in sorted((data / FRAMES_DIR).iterdir()):
            for color in sorted((scene / "color").iterdir()):
                k = color.stem
                cv2.imread(str(color))
                cv2.imread(str(scene / "depth" / f"{k}.png"), cv2.IMREAD_UNCHANGED)
                np.loadtxt(scene / "pose" / f"{k}.txt")
            for folder in (POINTS_DIR, LABELS_DIR):
                torch.load(data / folder / f"{scene.name}.pth", weights_only=False)  # our own files: trusted here

    return timed(load)


_CHILD = """
import json, sys, time
import duckdb, pyarrow as pa, pyarrow.parquet, torch, pipelines.sources.reference
from pipelines.ingest_driver import ingest
pa.array([b""])
root, out = sys.argv[1], sys.argv[2]
start, cpu = time.perf_counter(), time.process_time()
report = ingest("reference", root, out, progress=False)
elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
assert not report.scenes_failed, report.scenes_failed
peak_kb = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0])
print(json.dumps({"seconds": elapsed, "cpu_seconds": cpu, "peak_rss_mb": peak_kb / 1024}))
"""


def ours(data: Path, out: Path) -> dict:
    """Our ingest in a fresh, warm process."""
    shutil.rmtree(out, ignore_errors=True)
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(data), str(out)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    if proc.returncode:
        raise SystemExit(proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=2, help="scenes of the folder")
    parser.add_argument("--frames", type=int, default=300, help="raw frames per synthetic scan")
    parser.add_argument("--every", type=int, default=1, help="export-reference --every (the layout's frame step)")
    parser.add_argument("--distinct-views", type=int, default=12, help="rendered views cycled through the frames")
    parser.add_argument("--keep", type=Path, default=None, help="write the folders here instead of a temp folder")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        release = write_scannet_release(
            work / "raw", scenes=args.scenes, frames=args.frames, distinct_views=args.distinct_views, real_size=True
        )
        language = LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent)
        ingest("scannet", release.root, work / "scannet-ds", language=language, progress=False)
        data = work / "data"
        export_reference(work / "scannet-ds", data, every=args.every, progress=False)
        shutil.rmtree(work / "raw")
        shutil.rmtree(work / "scannet-ds")
        files = scene_files(data)
        frames = len(list((data / FRAMES_DIR).glob("*/color/*.jpg")))
        megabytes = sum(p.stat().st_size for p in files) / 1e6
        print(
            f"reference folder: {args.scenes} scene(s), {frames} frames, {megabytes:.0f} MB in {len(files)} files "
            f"(made in {time.perf_counter() - start:.0f} s)"
        )
        plain_read(files)  # warm the page cache for every contender
        rows = {
            "plain read of the files": min(plain_read(files) for _ in range(3)),
            "copy + fsync of the files": min(copy_fsync(files, data, work / "copy") for _ in range(2)),
            "reference-style load": min(reference_style_load(data) for _ in range(2)),
        }
        runs = [ours(data, work / "ours") for _ in range(2)]
        best = min(runs, key=lambda r: r["seconds"])
        rows["g3dlf-data ingest reference"] = (best["seconds"], min(r["cpu_seconds"] for r in runs))
        print(f"  {'method':<30} {'seconds':>8} {'frames/s (wall)':>16} {'frames per CPU-s':>17}")
        for label, (wall, cpu) in rows.items():
            print(f"  {label:<30} {wall:>8.2f} {frames / wall:>16.1f} {frames / max(cpu, 1e-9):>17.1f}")
        ours_wall = best["seconds"]
        copy_wall = rows["copy + fsync of the files"][0]
        print(f"  ours / copy + fsync:          {ours_wall / copy_wall:.2f}x wall (target <= 1.5x)")
        print(f"  ours / reference-style load:  {ours_wall / rows['reference-style load'][0]:.2f}x wall")
        print(f"  peak RSS of ingest: {best['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
