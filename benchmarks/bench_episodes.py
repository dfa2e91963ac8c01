"""Training episodes per second from the shards vs. per-frame files (the reference trainer's way), and worker memory.

Dataset: ``--scenes`` (>= 4) synthetic ScanNet scenes at the native sensor size (1296x968 colour,
640x480 depth; ``distinct_views`` keeps writing fast), ingested through the real pipeline, with its
vocabulary. Every run draws the same episodes (``EpisodeSampler.plan``): K = 30 context views + 1 target.

- Baseline, in one process as the reference trainer reads: the frames are first exported (not timed)
  as ``color/<i>.jpg`` (the stored JPEG bytes), ``depth/<i>.png`` (uint16 mm), ``pose/<i>.txt`` and
  each scene's ``points.npy``; per episode it reads and decodes those files at full size and labels
  the rays and the BEV with a cKDTree built from scratch (same labelling functions, fresh tree).
- Ours: `make_loader` with 1 and 2 spawn workers, timed from the first episode delivered (worker
  start-up excluded), for full-resolution colour (``color_min_side=None``: the baseline's work) and
  the default (colour decoded in the DCT domain down to >= 240 px: the reference trainer's own
  320x240 frames, which CLIP resizes to 336 px).
- Memory: the peak RSS (VmHWM) of every worker process, for a 1-scene and an all-scene sampler.
- I/O: frame rows read per frame used (frames are read by whole row groups), for this dataset's
  scenes and for a 5,578-frame sequence (ScanNet's scene0000_00) with the same 31-frame draws, at
  the current `FRAMES_PER_ROW_GROUP` and at 64 (this project's earlier layout).
- CPU seconds per episode (all processes: workers + main; /proc stat) next to episodes/s: on a machine
  shared with other jobs, wall-clock parallel speed-ups are unreliable, CPU cost per episode is not.

    python benchmarks/bench_episodes.py [--scenes 4] [--frames 100] [--episodes 16]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from g3dlf_data.episodes import EpisodeConfig, EpisodeSampler, bev_window, camera_yaw, ray_grid  # noqa: E402
from g3dlf_data.query import ScenePoints  # noqa: E402
from g3dlf_data.reader import DatasetReader  # noqa: E402
from g3dlf_data.scene import Intrinsics  # noqa: E402
from g3dlf_data.shards import FRAMES_PER_ROW_GROUP  # noqa: E402
from g3dlf_data.torch_data import make_loader  # noqa: E402


def build_dataset(root: Path, scenes: int, frames: int) -> Path:
    """Imports the generator here: spawn workers re-import this module, and should not pay for open3d."""
    from g3dlf_data.ingest import LanguageInputs, ingest
    from g3dlf_data.synth.scannet import write_scannet_release
    from g3dlf_data.vocab import build_vocab, save_vocab

    release = write_scannet_release(root / "raw", scenes=scenes, frames=frames, color_size=(1296, 968), depth_size=(640, 480),
                                    distinct_views=6, val_scenes=0)
    dataset = root / "dataset"
    ingest("scannet", release.root, dataset, language=LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent),
           workers=2, progress=False)
    save_vocab(dataset, build_vocab(dataset))
    return dataset


def export_frame_files(dataset: Path, out: Path) -> None:
    """The reference trainer's layout per scene: color/<i>.jpg, depth/<i>.png (mm), pose/<i>.txt, intrinsic_depth.txt, points.npy."""
    import cv2

    from g3dlf_data.imaging import decode_depth

    reader = DatasetReader(dataset)
    for scene_id in reader.scene_ids():
        folder = out / scene_id
        for sub in ("color", "depth", "pose"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        frames = reader.frames(scene_id)
        k = frames.intrinsics(0, "depth")
        np.savetxt(folder / "intrinsic_depth.txt", np.array([[k.fx, 0, k.cx, 0], [0, k.fy, k.cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
        for start in range(0, len(frames), 64):
            indices = frames.frame_index[start:start + 64].tolist()
            for index, payload in reader.read_frames(scene_id, indices, columns=("color", "depth")).items():
                (folder / "color" / f"{index}.jpg").write_bytes(payload["color"])
                cv2.imwrite(str(folder / "depth" / f"{index}.png"), decode_depth(payload["depth"], "zlib_u16le", k.width, k.height))
                np.savetxt(folder / "pose" / f"{index}.txt", frames.camera_to_world[frames.row(index)])
        p = reader.points(scene_id)
        np.save(folder / "points.npy", np.column_stack([p["x"], p["y"], p["z"], p["instance_id"]]).astype(np.float32))


def baseline_episode(files: Path, plan, config: EpisodeConfig) -> tuple[np.ndarray, np.ndarray]:
    """Read one episode from per-frame files, decode at full size, label with a fresh KD-tree; returns (ray ids, BEV ids)."""
    import cv2

    folder = files / plan.scene_id
    kd = np.loadtxt(folder / "intrinsic_depth.txt")
    views = []
    for index in (plan.target_frame, *plan.context_frames):
        color = cv2.cvtColor(cv2.imread(str(folder / "color" / f"{index}.jpg"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        depth = cv2.imread(str(folder / "depth" / f"{index}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
        views.append((color, depth, np.loadtxt(folder / "pose" / f"{index}.txt")))
    points = np.load(folder / "points.npy")
    xyz, ids = points[:, :3], points[:, 3].astype(np.int32)
    fresh = ScenePoints(xyz, ids)  # its cKDTree is built from scratch on the first query
    _, depth, pose = views[0]
    intrinsics = Intrinsics(depth.shape[1], depth.shape[0], kd[0, 0], kd[1, 1], kd[0, 2], kd[1, 2])
    rays = ray_grid(depth, intrinsics, pose, fresh, shape=config.ray_grid, radius=config.view_radius_m)
    bev = bev_window(xyz, fresh, pose[:3, 3], camera_yaw(pose), cells=config.bev_cells, cell_m=config.bev_cell_m,
                     span_m=config.bev_span_m, radius=config.bev_radius_m, instance_id=ids)
    return rays.instance, bev.instance


def rows_read_per_row_used(frames_in_scene: int, episodes: list[np.ndarray], group_rows: int) -> float:
    """Mean over episodes of (rows of the row groups holding the episode's frames) / (frames used)."""
    ratios = []
    for rows in episodes:
        groups = np.unique(rows // group_rows)
        read = sum(min(group_rows, frames_in_scene - g * group_rows) for g in groups.tolist())
        ratios.append(read / len(rows))
    return float(np.mean(ratios))


def worker_stats() -> tuple[list[float], float]:
    """(peak resident set (VmHWM) of each child process in MB, their total CPU seconds so far)."""
    peaks, cpu = [], 0.0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status, stat = (entry / "status").read_text(), (entry / "stat").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        if int(fields.get("PPid", "0").strip()) == os.getpid() and "VmHWM" in fields:
            peaks.append(int(fields["VmHWM"].split()[0]) / 1024)
            utime, stime = stat.rsplit(")", 1)[1].split()[11:13]
            cpu += (int(utime) + int(stime)) / os.sysconf("SC_CLK_TCK")
    return peaks, cpu


def run_loader(dataset: Path, config: EpisodeConfig, workers: int, scene_ids=None) -> tuple[float, float, float, list]:
    """Over the whole loader (run to the end: torch can abort workers of a loader abandoned mid-epoch, see
    `g3dlf_data.torch_data.collate`): episodes/s and CPU s/episode (workers + main) after the first delivery,
    peak worker RSS in MB, and the (ray ids, BEV ids) of each episode."""
    loader = make_loader(dataset, config, num_workers=workers, scene_ids=scene_ids)
    labels = []
    for batch in loader:
        labels.append((batch["ray_instance"][0].numpy(), batch["bev_instance"][0].numpy()))
        if len(labels) in (1, len(loader)):  # /proc is read twice only: a walk costs ~10 ms of the main process
            peaks, cpu = worker_stats()
            cpu += time.process_time()
            if len(labels) == 1:
                first, first_cpu = time.perf_counter(), cpu
    episodes = len(labels) - 1
    return episodes / (time.perf_counter() - first), (cpu - first_cpu) / episodes, max(peaks), labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=16)
    args = parser.parse_args()
    if args.scenes < 4:
        parser.error("--scenes must be at least 4")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        dataset = build_dataset(root, args.scenes, args.frames)
        files = root / "frames_square"
        export_frame_files(dataset, files)
        per_scene = -(-args.episodes // args.scenes)
        print(f"dataset: {args.scenes} ScanNet scenes x {args.frames} frames at 1296x968 / 640x480, exported to per-frame files "
              f"({time.perf_counter() - t:.0f} s, not timed); {per_scene * args.scenes} episodes of 30 context views + 1 target")
        full = EpisodeConfig(color_min_side=None, episodes_per_scene=per_scene)
        default = EpisodeConfig(episodes_per_scene=per_scene)
        sampler = EpisodeSampler(dataset, full)
        plans = [sampler.plan(i) for i in range(len(sampler))]

        def baseline() -> tuple[float, float, list]:
            start, start_cpu = time.perf_counter(), time.process_time()
            labels = [baseline_episode(files, plan, full) for plan in plans]
            return len(plans) / (time.perf_counter() - start), (time.process_time() - start_cpu) / len(plans), labels

        first_rate, first_cpu, baseline_labels = baseline()
        results, lines = {}, []
        for name, config in (("full-resolution colour", full), ("default (colour >= 240 px)", default)):
            for workers in (1, 2):
                rate, cpu, peak, labels = run_loader(dataset, config, workers)
                agree = all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(labels, baseline_labels))
                results[name, workers] = rate
                lines.append((f"ours, {name}, {workers} worker(s)", rate, cpu, peak, agree))
        second_rate, second_cpu, _ = baseline()
        # the better of a baseline run before and after ours: conservative ratios on a machine shared with other jobs
        baseline_rate, baseline_cpu = max(first_rate, second_rate), min(first_cpu, second_cpu)
        print(f"{'':<52} {'episodes/s':>10} {'speed-up':>8} {'CPU s/ep':>8} {'CPU ratio':>9} {'peak RSS/worker':>15}")
        print(f"{'baseline: per-frame files, fresh cKDTree, 1 process':<52} {baseline_rate:10.2f} {'x1.0':>8} {baseline_cpu:8.3f} {'x1.0':>9}")
        for label, rate, cpu, peak, agree in lines:
            print(f"{label:<52} {rate:10.2f} {f'x{rate / baseline_rate:.1f}':>8} {cpu:8.3f} {f'x{baseline_cpu / cpu:.1f}':>9} "
                  f"{peak:12.0f} MB  labels = baseline: {agree}")
        memory_episodes = 2 * args.scenes
        *_, one_scene_peak, _ = run_loader(dataset, replace(default, episodes_per_scene=memory_episodes), 1, scene_ids=[plans[0].scene_id])
        *_, all_scene_peak, _ = run_loader(dataset, replace(default, episodes_per_scene=2), 1)
        print(f"peak RSS per worker: 1 scene {one_scene_peak:.0f} MB, {args.scenes} scenes {all_scene_peak:.0f} MB "
              f"(scene cache of 2: independent of dataset size; target < 1024 MB)")
        rng = np.random.default_rng(0)
        long_scene = 5578
        long_draws = [np.sort(rng.choice(long_scene, 31, replace=False)) for _ in plans]
        ours_draws = [np.array([p.target_frame, *p.context_frames]) for p in plans]  # frame index == row (every frame kept)
        io = {rows: (rows_read_per_row_used(args.frames, ours_draws, rows), rows_read_per_row_used(long_scene, long_draws, rows))
              for rows in (FRAMES_PER_ROW_GROUP, 64)}
        print("frame rows read per frame used: " + "; ".join(f"{rows} frames per row group: {a:.1f} ({args.frames}-frame scenes), "
                                                          f"{b:.1f} ({long_scene}-frame scene)" for rows, (a, b) in io.items()))
        best = max(results.values())
        print(f"best speed-up over the baseline: x{best / baseline_rate:.1f} (target >= 3). Load average at the end: "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; when other jobs hold the cores, workers cannot run in "
              f"parallel and the CPU ratio (CPU seconds per episode, all processes) is the load-independent figure")


if __name__ == "__main__":
    main()
