"""Training episodes per second from the shards vs. per-frame files (the reference trainer's way), the
DataLoader's cost over building the same episodes in-process, JPEG decoders, and worker memory.

Two cases, each ``--scenes`` (>= 4) synthetic ScanNet scenes at the native sensor size (1296x968 colour,
640x480 depth; ``distinct_views`` keeps writing fast), ingested through the real pipeline, with its vocabulary:
- ``light``: today's synthetic rooms (~15k-vertex meshes, clean renders: ~100 KB JPEGs);
- ``real``: `write_scannet_release(real_size=True)`: ScanNet-sized rooms (~120k vertices, 64 instances) and
  frames of ~660 KB (JPEG with sensor grain + noisy depth), what real scans cost to decode.
Every run draws the same episodes (``EpisodeSampler.plan``): K = 30 context views + 1 target.

- Baseline, in one process as the reference trainer reads: the frames are first exported (not timed)
  as ``color/<i>.jpg`` (the stored JPEG bytes), ``depth/<i>.png`` (uint16 mm), ``pose/<i>.txt`` and
  each scene's ``points.npy``; per episode it reads and decodes those files at full size and labels
  the rays and the BEV with a cKDTree built from scratch (same labelling functions, fresh tree).
- In-process: ``EpisodeSampler.episode`` for every episode, in this process, scene after scene (the
  order a loader worker builds them in).
- Ours: `make_loader` with 0, 1 and 2 spawn workers (persistent), each timed an epoch at a time after
  `WARM_EPOCHS` (2) epochs that warm its workers up (imports, readers, and the memory a worker reuses
  from then on: its shared blocks, its heap), for three configs: full-resolution colour
  (``color_min_side=None``: the baseline's work); colour >= 240 px from the source frames (decoded in the
  DCT domain: the reference trainer's own 320x240 frames, which CLIP resizes to 336 px;
  ``training_frames=False``); and the default: the same size from the dataset's training frames
  (`g3dlf-data training-frames`, built once after ingest, its CPU cost printed and set against what
  it saves per frame use). "tax" = loader CPU / in-process CPU of the same config. Each loader row runs
  ``--repeats`` times (default 3; twice that for the two reduced-colour configs, whose epochs are short), in
  turn with the in-process build (run once more at the end); the best of each counts (interference on a
  shared machine only ever adds time), so a disturbed run cannot flip a verdict.
  "faults/ep": minor page faults per episode, all processes (fresh memory each episode shows here first).
- Decoders: CPU ms per frame of this case's JPEGs, full size and 1/4, each checked pixel for pixel
  against OpenCV's decode + BGR->RGB.
- Memory: the peak RSS (VmHWM) of every worker process, for a 1-scene and an all-scene sampler.
- I/O: frame rows read per frame used (frames are read by whole row groups), for this dataset's
  scenes and for a 5,578-frame sequence (ScanNet's scene0000_00) with the same 31-frame draws, at
  the current `FRAMES_PER_ROW_GROUP` (1), at 8 and at 64 (this project's earlier layouts).
- CPU seconds per episode (all processes: workers + main; /proc stat) next to episodes/s: on a machine
  shared with other jobs, wall-clock parallel speed-ups are unreliable, CPU cost per episode is not.

    python benchmarks/bench_episodes.py [--scenes 4] [--frames 100] [--episodes 16] [--cases light,real] [--repeats 3] \
        [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from g3dlf_data.dataset.reader import DatasetReader  # noqa: E402
from g3dlf_data.dataset.shards import FRAMES_PER_ROW_GROUP  # noqa: E402
from g3dlf_data.regions.queries import ScenePoints  # noqa: E402
from g3dlf_data.scan.scene import Intrinsics  # noqa: E402
from g3dlf_data.training.episodes import EpisodeConfig, EpisodeSampler, bev_window, camera_yaw, ray_grid  # noqa: E402
from g3dlf_data.training.loader import SceneGroupedOrder, make_loader  # noqa: E402


def build_dataset(root: Path, scenes: int, frames: int, real_size: bool) -> tuple[Path, float]:
    """Synthesise, ingest and export one case under ``root`` (kept when it is already complete there), then
    build its training frames; returns the dataset and the CPU seconds per frame of that build.
    Imports the generator here: spawn workers re-import this module, and should not pay for open3d."""
    from g3dlf_data.training.training_frames import DIRECTORY, build_training_frames

    dataset, done = root / "dataset", root / "built.txt"
    wanted = f"{scenes} {frames} {real_size} {FRAMES_PER_ROW_GROUP}"
    if not (done.exists() and done.read_text() == wanted):
        build_source(dataset, root, scenes, frames, real_size)
        done.write_text(wanted)
    shutil.rmtree(dataset / DIRECTORY, ignore_errors=True)
    start = time.process_time()
    built = build_training_frames(dataset, progress=False)
    return dataset, (time.process_time() - start) / sum(r.frames for r in built)


def build_source(dataset: Path, root: Path, scenes: int, frames: int, real_size: bool) -> None:
    """Synthesise and ingest the case, with its vocabulary and the baseline's per-frame files."""
    from g3dlf_data.synth.scannet import write_scannet_release
    from g3dlf_data.training.vocab import build_vocab, save_vocab
    from pipelines.ingest_driver import LanguageInputs, ingest

    release = write_scannet_release(
        root / "raw",
        scenes=scenes,
        frames=frames,
        color_size=(1296, 968),
        depth_size=(640, 480),
        distinct_views=6,
        val_scenes=0,
        real_size=real_size,
    )
    ingest(
        "scannet",
        release.root,
        dataset,
        language=LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent),
        workers=2,
        progress=False,
    )
    save_vocab(dataset, build_vocab(dataset))
    export_frame_files(dataset, root / "frames")


def export_frame_files(dataset: Path, out: Path) -> None:
    """The reference trainer's layout per scene: color/<i>.jpg, depth/<i>.png (mm), pose/<i>.txt, intrinsic_depth.txt,
    points.npy."""
    import cv2

    from g3dlf_data.scan.imaging import decode_depth

    reader = DatasetReader(dataset)
    for scene_id in reader.scene_ids():
        folder = out / scene_id
        for sub in ("color", "depth", "pose"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        frames = reader.frames(scene_id)
        k = frames.intrinsics(0, "depth")
        np.savetxt(
            folder / "intrinsic_depth.txt",
            np.array([[k.fx, 0, k.cx, 0], [0, k.fy, k.cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        )
        for start in range(0, len(frames), 64):
            indices = frames.frame_index[start : start + 64].tolist()
            for index, payload in reader.read_frames(scene_id, indices, columns=("color", "depth")).items():
                (folder / "color" / f"{index}.jpg").write_bytes(payload["color"])
                cv2.imwrite(
                    str(folder / "depth" / f"{index}.png"),
                    decode_depth(payload["depth"], "zlib_u16le", k.width, k.height),
                )
                np.savetxt(folder / "pose" / f"{index}.txt", frames.camera_to_world[frames.row(index)])
        p = reader.points(scene_id)
        np.save(folder / "points.npy", np.column_stack([p["x"], p["y"], p["z"], p["instance_id"]]).astype(np.float32))


def baseline_episode(files: Path, plan, config: EpisodeConfig) -> tuple[np.ndarray, np.ndarray]:
    """Read one episode from per-frame files, decode at full size, label with a fresh KD-tree; returns (ray ids, BEV
    ids)."""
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
    bev = bev_window(
        xyz,
        fresh,
        pose[:3, 3],
        camera_yaw(pose),
        cells=config.bev_cells,
        cell_m=config.bev_cell_m,
        span_m=config.bev_span_m,
        radius=config.bev_radius_m,
        instance_id=ids,
    )
    return rays.instance, bev.instance


def rows_read_per_row_used(frames_in_scene: int, episodes: list[np.ndarray], group_rows: int) -> float:
    """Mean over episodes of (rows of the row groups holding the episode's frames) / (frames used)."""
    ratios = []
    for rows in episodes:
        groups = np.unique(rows // group_rows)
        read = sum(min(group_rows, frames_in_scene - g * group_rows) for g in groups.tolist())
        ratios.append(read / len(rows))
    return float(np.mean(ratios))


def child_pids() -> set[int]:
    """The processes this one started (DataLoader workers) that are alive now."""
    pids = set()
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == os.getpid():
                pids.add(int(entry.name))
        except OSError:
            continue
    return pids


def worker_stats(pids: set[int]) -> tuple[list[float], float, int]:
    """(peak resident set (VmHWM) of each of these processes in MB, their total CPU seconds and minor page faults so
    far)."""
    peaks, cpu, faults = [], 0.0, 0
    for pid in pids:
        try:
            status, stat = Path(f"/proc/{pid}/status").read_text(), Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        peaks.append(int(fields["VmHWM"].split()[0]) / 1024)
        after_name = stat.rsplit(")", 1)[1].split()
        faults += int(after_name[7])
        cpu += (int(after_name[11]) + int(after_name[12])) / os.sysconf("SC_CLK_TCK")
    return peaks, cpu, faults


def own_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


WARM_EPOCHS = 2  # over its first episodes a worker's block pool and heap grow to their steady size (fresh pages, page
# faults that a long training run does not pay), so every loader runs this many epochs before one is timed


class WarmLoader:
    """A `make_loader` loader with persistent workers, run `WARM_EPOCHS` epochs (to the end: torch can abort the workers
    of a loader abandoned mid-epoch, see `g3dlf_data.training.loader.collate`), then timed an epoch at a time. Its
    workers
    sleep while other loaders run, so several can be kept and timed in turn."""

    def __init__(self, dataset: Path, config: EpisodeConfig, workers: int, scene_ids=None):
        before = child_pids()
        self.loader = make_loader(
            dataset, config, num_workers=workers, scene_ids=scene_ids, persistent_workers=workers > 0
        )
        for _ in range(WARM_EPOCHS):
            for _ in self.loader:
                pass
        self.pids = child_pids() - before

    def usage(self, walk_first: bool) -> tuple[float, int]:
        """(CPU seconds, minor page faults) of this process and this loader's workers so far. Reading /proc costs this
        process CPU: at the start of a timed span read the workers first (``walk_first``), at its end this process
        first, so the reads stay out of the span."""
        if walk_first:
            _, cpu, faults = worker_stats(self.pids)
            return time.process_time() + cpu, own_faults() + faults
        own_cpu, faults = time.process_time(), own_faults()
        _, cpu, child_faults = worker_stats(self.pids)
        return own_cpu + cpu, faults + child_faults

    def timed_epoch(self) -> tuple[float, float, list, float]:
        """Over one epoch: episodes/s, CPU s/episode (workers + main), the (ray ids, BEV ids) per index, and minor page
        faults per episode (workers + main)."""
        start_cpu, start_faults = self.usage(walk_first=True)
        start = time.perf_counter()
        # copies: a view would keep its batch's shared block from being reused, as a trainer that drops its batches does
        # not
        labels = {
            int(batch["index"][0]): (batch["ray_instance"][0].numpy().copy(), batch["bev_instance"][0].numpy().copy())
            for batch in self.loader
        }
        wall = time.perf_counter() - start
        end_cpu, end_faults = self.usage(walk_first=False)
        n = len(labels)
        return n / wall, (end_cpu - start_cpu) / n, [labels[i] for i in sorted(labels)], (end_faults - start_faults) / n

    def peak_rss(self) -> float:
        """The largest peak RSS (VmHWM) of this loader's workers, MB (0 without workers)."""
        return max(worker_stats(self.pids)[0], default=0.0)

    def close(self) -> None:
        del self.loader  # ends the persistent workers


def in_process(dataset: Path, config: EpisodeConfig) -> tuple[float, float, float]:
    """Episodes/s, CPU s/episode and minor page faults per episode of `EpisodeSampler.episode` in this process (one
    warm-up episode first), in the order `SceneGroupedOrder` gives one worker, so the loader's tax is its own cost
    and not fewer scene loads."""
    sampler = EpisodeSampler(dataset, config)
    order = list(SceneGroupedOrder(len(sampler.scenes), sampler.config.episodes_per_scene, workers=1))
    sampler.episode(order[-1])
    start, start_cpu, start_faults = time.perf_counter(), time.process_time(), own_faults()
    for index in order:
        sampler.episode(index)
    n = len(order)
    return n / (time.perf_counter() - start), (time.process_time() - start_cpu) / n, (own_faults() - start_faults) / n


def scene_load_seconds(dataset: Path, config: EpisodeConfig) -> float:
    """CPU seconds to load a scene for episodes (points, instances, texts) and build its KD-tree, mean over scenes."""
    sampler = EpisodeSampler(dataset, config)
    start = time.process_time()
    for scene_id, _, _ in sampler.scenes:
        sampler._cache.clear()
        _ = sampler._scene(scene_id).points.tree
    return (time.process_time() - start) / len(sampler.scenes)


def decode_floor(payloads: dict, reduction: int, width: int, height: int) -> float:
    """CPU seconds to decode one episode's payloads and nothing else: colour at 1/``reduction`` (ours), depth
    inflated."""
    from g3dlf_data.scan.imaging import decode_color, decode_depth

    start = time.process_time()
    for payload in payloads.values():
        decode_color(payload["color"], reduction)
        decode_depth(payload["depth"], "zlib_u16le", width, height)
    return time.process_time() - start


def training_decode_floor(dataset: Path, plan, target_depth: bytes, width: int, height: int) -> float:
    """CPU seconds to decode one episode's payloads from the training frames: small JPEGs, reduced context depth,
    the target's full-resolution depth."""
    from g3dlf_data.dataset.reader import read_frame_rows
    from g3dlf_data.scan.imaging import decode_color, decode_depth
    from g3dlf_data.training.training_frames import TrainingFrames

    part = TrainingFrames(DatasetReader(dataset), 240).part(plan.scene_id)
    rows = read_frame_rows(
        [part],
        [plan.target_frame, *plan.context_frames],
        ("color", "depth", "depth_width", "depth_height"),
        "training frames",
    ).to_pylist()
    start = time.process_time()
    for row in rows:
        decode_color(row["color"])
    for row in rows[1:]:
        decode_depth(row["depth"], "zlib_u16le", row["depth_width"], row["depth_height"])
    decode_depth(target_depth, "zlib_u16le", width, height)
    return time.process_time() - start


def image_memory_seconds(shapes: list[tuple[tuple, type]], repeats: int = 3) -> tuple[float, float, float, float]:
    """(MB, CPU s to fill fresh torch shared memory of these shapes, reused `shared_blocks` blocks, reused heap
    memory): what a DataLoader worker pays per episode for images the main process receives without a copy,
    torch's way and ours."""
    import torch

    from g3dlf_data.training.shared_blocks import BlockPool

    def fresh_torch_shared(shape: tuple, dtype: type) -> np.ndarray:
        element = torch.empty(0, dtype=torch.from_numpy(np.empty(0, dtype)).dtype)
        return element.new(element._typed_storage()._new_shared(int(np.prod(shape)))).reshape(shape).numpy()

    def fill_episode(allocate) -> None:  # all arrays at once, as an episode holds them; none is left alive after
        arrays = [allocate(shape, dtype) for shape, dtype in shapes]
        for array in arrays:
            array.fill(1)

    pool, heap = BlockPool(), {}
    megabytes = sum(np.prod(shape) * np.dtype(dtype).itemsize for shape, dtype in shapes) / 1e6
    costs = []
    for allocate in (
        fresh_torch_shared,
        pool.array,
        lambda shape, dtype: heap.setdefault((shape, dtype), np.empty(shape, dtype)),
    ):
        fill_episode(allocate)  # the pool's blocks and the heap arrays exist, and have been written, before the clock
        start = time.process_time()
        for _ in range(repeats):
            fill_episode(allocate)
        costs.append((time.process_time() - start) / repeats)
    pool.close()
    return megabytes, costs[0], costs[1], costs[2]


def decoder_table(jpegs: list[bytes], reduction: int) -> list[tuple[str, float, float, bool]]:
    """(decoder, CPU ms/frame full size, CPU ms/frame at 1/``reduction``, same pixels as the reference) per decoder."""
    import io

    import cv2
    from PIL import Image

    from g3dlf_data.scan.imaging import decode_color

    reduced_bgr = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
    reduced_gray = {
        2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
        4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
        8: cv2.IMREAD_REDUCED_GRAYSCALE_8,
    }

    def pillow(data: bytes, r: int) -> np.ndarray:
        image = Image.open(io.BytesIO(data))
        if r > 1:
            image.draft("RGB", (-(-image.width // r), -(-image.height // r)))
        return np.asarray(image.convert("RGB"))

    def reference(data: bytes, r: int) -> np.ndarray:
        flag = cv2.IMREAD_COLOR if r == 1 else reduced_bgr[r]
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), flag), cv2.COLOR_BGR2RGB)

    first = reference(jpegs[0], 1)
    buffers = {r: np.empty((-(-first.shape[0] // r), -(-first.shape[1] // r), 3), np.uint8) for r in (1, reduction)}
    decoders = {
        "OpenCV IMREAD_COLOR + cvtColor BGR->RGB (before)": reference,
        "OpenCV IMREAD_COLOR_RGB (/ IMREAD_REDUCED_*)": lambda data, r: cv2.imdecode(
            np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB | (reduced_gray[r] if r > 1 else 0)
        ),
        "Pillow + draft()": pillow,
        "simplejpeg into the episode buffer (ours)": lambda data, r: decode_color(data, r, out=buffers[r]),
    }
    rows = []
    for name, decode in decoders.items():
        same, per_frame = True, []
        for r in (1, reduction):
            for data in jpegs[:3]:
                same &= bool(np.array_equal(decode(data, r), reference(data, r)))
            best = np.inf
            for _ in range(3):
                start = time.process_time()
                for data in jpegs:
                    decode(data, r)
                best = min(best, (time.process_time() - start) / len(jpegs) * 1000)
            per_frame.append(best)
        rows.append((name, per_frame[0], per_frame[1], same))
    return rows


def run_case(name: str, root: Path, args, real_size: bool) -> dict[str, bool]:
    """Build (or reuse) one case, print its tables, return which targets it met."""
    t = time.perf_counter()
    dataset, prepare_cpu = build_dataset(root, args.scenes, args.frames, real_size)
    files = root / "frames"
    per_scene = -(-args.episodes // args.scenes)
    full = EpisodeConfig(color_min_side=None, episodes_per_scene=per_scene)
    from_source = EpisodeConfig(episodes_per_scene=per_scene, training_frames=False)
    default = EpisodeConfig(episodes_per_scene=per_scene)
    sampler = EpisodeSampler(dataset, full)
    plans = [sampler.plan(i) for i in range(len(sampler))]
    reader = DatasetReader(dataset)
    first = plans[0]
    payloads = reader.read_frames(
        first.scene_id, [first.target_frame, *first.context_frames], columns=("color", "depth")
    )
    jpegs = [p["color"] for p in payloads.values()]
    frame_kb = np.mean([len(p["color"]) + len(p["depth"]) for p in payloads.values()]) / 1000
    vertices = len(reader.points(first.scene_id)["x"])
    instances = len(reader.instances(first.scene_id))
    print(
        f"\n=== case {name}: {args.scenes} ScanNet scenes x {args.frames} frames at 1296x968 / 640x480; {vertices} "
        "mesh vertices, "
        f"{instances} instances ({first.scene_id}); {frame_kb:.0f} KB a frame (JPEG "
        f"{np.mean([len(j) for j in jpegs]) / 1000:.0f} KB); "
        f"{len(plans)} episodes of 30 context views + 1 target ({time.perf_counter() - t:.0f} s to build/export, not "
        "timed)"
    )

    reduction = 4  # the default: 1296x968 -> 324x242
    print(f"{'JPEG decoder (CPU ms per frame)':<52} {'full':>7} {'1/4':>7}  same pixels")
    for decoder, full_ms, reduced_ms, same in decoder_table(jpegs, reduction):
        print(f"{decoder:<52} {full_ms:7.2f} {reduced_ms:7.2f}  {same}")
    print("(PyTurboJPEG needs the libturbojpeg system library, absent here; simplejpeg bundles libjpeg-turbo)")

    def baseline() -> tuple[float, float, list]:
        start, start_cpu = time.perf_counter(), time.process_time()
        labels = [baseline_episode(files, plan, full) for plan in plans]
        return len(plans) / (time.perf_counter() - start), (time.process_time() - start_cpu) / len(plans), labels

    first_rate, first_cpu, baseline_labels = baseline()
    rows, met = [], {}
    configs = (
        ("full-resolution colour", full),
        ("colour >= 240 px from the source frames", from_source),
        ("default (training frames, colour >= 240 px)", default),
    )
    for config_name, config in configs:
        # Each row is measured in turn with the others, --repeats times at full resolution and twice that in the
        # reduced-colour configs (their epochs cost a quarter or less, and a fixed cost weighs most in them); the
        # in-process build runs once more at the end. The best of each counts (highest episodes/s, lowest CPU
        # s/episode): interference only ever adds time, so a disturbed run cannot decide a ratio (the baseline is
        # measured before and after everything).
        loaders = {workers: WarmLoader(dataset, config, workers) for workers in (0, 1, 2)}
        own_runs, loader_runs = [], {workers: [] for workers in loaders}
        for _ in range(args.repeats if config.color_min_side is None else 2 * args.repeats):
            own_runs.append(in_process(dataset, config))
            for workers, runs in loader_runs.items():
                runs.append(loaders[workers].timed_epoch())
        own_runs.append(in_process(dataset, config))
        peaks = {workers: loader.peak_rss() for workers, loader in loaders.items()}
        for loader in loaders.values():
            loader.close()
        own_rate, own_cpu, own_fault_count = (
            max(r[0] for r in own_runs),
            min(r[1] for r in own_runs),
            min(r[2] for r in own_runs),
        )
        rows.append(
            (f"in-process EpisodeSampler.episode, {config_name}", own_rate, own_cpu, None, None, None, own_fault_count)
        )
        for workers, runs in loader_runs.items():
            rate, cpu, faults = max(r[0] for r in runs), min(r[1] for r in runs), min(r[3] for r in runs)
            agree = all(
                np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
                for run in runs
                for a, b in zip(run[2], baseline_labels)
            )
            rows.append(
                (
                    f"make_loader, {config_name}, {workers} worker(s)",
                    rate,
                    cpu,
                    cpu / own_cpu,
                    peaks[workers] if workers else None,
                    agree,
                    faults,
                )
            )
    second_rate, second_cpu, _ = baseline()
    # the better of a baseline run before and after ours: conservative ratios on a machine shared with other jobs
    baseline_rate, baseline_cpu = max(first_rate, second_rate), min(first_cpu, second_cpu)
    print(
        f"{'':<62} {'episodes/s':>10} {'speed-up':>8} {'CPU s/ep':>8} {'CPU ratio':>9} {'tax':>5} {'faults/ep':>9} "
        f"{'peak RSS/worker':>15}"
    )
    print(
        f"{'baseline: per-frame files, fresh cKDTree, 1 process':<62} {baseline_rate:10.2f} {'x1.0':>8} "
        f"{baseline_cpu:8.3f} {'x1.0':>9}"
    )
    for label, rate, cpu, tax, peak, agree, faults in rows:
        print(
            f"{label:<62} {rate:10.2f} {f'x{rate / baseline_rate:.1f}':>8} {cpu:8.3f} "
            f"{f'x{baseline_cpu / cpu:.1f}':>9} "
            f"{'' if tax is None else f'x{tax:.2f}':>5} {faults:9.0f} {'' if peak is None else f'{peak:12.0f} MB':>15}"
            + ("" if agree is None else f"  labels = baseline: {agree}")
        )
    by_label = {label: (rate, cpu, tax, peak, agree) for label, rate, cpu, tax, peak, agree, _ in rows}
    two_default = by_label["make_loader, default (training frames, colour >= 240 px), 2 worker(s)"]
    two_source = by_label["make_loader, colour >= 240 px from the source frames, 2 worker(s)"]
    two_full = by_label["make_loader, full-resolution colour, 2 worker(s)"]
    loader_rows = [v for k, v in by_label.items() if k.startswith("make_loader") and "0 worker" not in k]
    met[f"{name}: default, 2 workers >= 3x episodes/s"] = two_default[0] >= 3 * baseline_rate
    met[f"{name}: default, 2 workers >= 3x CPU per episode"] = baseline_cpu >= 3 * two_default[1]
    met[f"{name}: full resolution, 2 workers >= 1.0x (CPU per episode)"] = baseline_cpu >= two_full[1]
    met[f"{name}: loader tax <= 1.15x in-process CPU (worst worker count)"] = max(v[2] for v in loader_rows) <= 1.15
    met[f"{name}: labels = baseline"] = all(v[4] for v in loader_rows)
    saved = (two_source[1] - two_default[1]) / len(payloads)
    print(
        f"training frames: built once at {prepare_cpu * 1e3:.1f} CPU ms a frame (`g3dlf-data training-frames`); an "
        "episode's "
        f"frame use costs {saved * 1e3:.1f} CPU ms less with them, so each frame's build is paid back after "
        f"{prepare_cpu / saved if saved > 0 else float('inf'):.1f} uses of that frame in episodes"
    )

    depth_k = reader.frames(first.scene_id).intrinsics(0, "depth")
    floor = decode_floor(payloads, reduction, depth_k.width, depth_k.height)
    small_floor = training_decode_floor(
        dataset, first, payloads[first.target_frame]["depth"], depth_k.width, depth_k.height
    )
    print(
        f"decoding alone, per episode: from the source frames (31 JPEGs at 1/4 + 31 depth streams) {floor:.3f} CPU s, "
        "a cap of "
        f"x{baseline_cpu / floor:.1f} over the baseline; from the training frames (31 small JPEGs, 30 half-size depth "
        "streams "
        f"+ the target's full one) {small_floor:.3f} CPU s, a cap of x{baseline_cpu / small_floor:.1f}"
    )
    frames_in_episode = len(payloads)
    for config_name, side, depth_side in (
        ("full-resolution", 1, 1),
        ("colour >= 240 px, source", reduction, 1),
        ("default (training frames)", reduction, 2),
    ):
        shapes = [
            ((frames_in_episode, -(-968 // side), -(-1296 // side), 3), np.uint8),
            ((frames_in_episode, depth_k.height // depth_side, depth_k.width // depth_side), np.uint16),
        ]
        megabytes, fresh_s, block_s, heap_s = image_memory_seconds(shapes)
        print(
            f"images of a {config_name} episode: {megabytes:.0f} MB; a worker writing them into fresh torch shared "
            "memory (so the "
            f"main process gets them without a copy) pays {fresh_s:.3f} CPU s, into its reused shared blocks (ours) "
            f"{block_s:.3f} s, "
            f"in-process into reused heap memory {heap_s:.3f} s"
        )
    load = scene_load_seconds(dataset, default)
    print(
        f"scene loading (points, instances, texts, KD-tree): {load:.3f} CPU s, {load / two_default[1]:.0%} of a "
        "default episode; "
        f"make_loader's SceneGroupedOrder loads each scene once per worker instead of once per episode"
    )
    memory_episodes = 2 * args.scenes
    memory_peaks = []
    for memory_config, scene_ids in (
        (replace(default, episodes_per_scene=memory_episodes), [plans[0].scene_id]),
        (replace(default, episodes_per_scene=2), None),
    ):
        loader = WarmLoader(dataset, memory_config, 1, scene_ids=scene_ids)
        memory_peaks.append(loader.peak_rss())
        loader.close()
    one_scene_peak, all_scene_peak = memory_peaks
    peak = max([one_scene_peak, all_scene_peak] + [v[3] for v in loader_rows])
    print(
        f"peak RSS per worker: 1 scene {one_scene_peak:.0f} MB, {args.scenes} scenes {all_scene_peak:.0f} MB, any run "
        f"above {peak:.0f} MB "
        f"(scene cache of 2: independent of dataset size; target < 1024 MB)"
    )
    met[f"{name}: peak RSS per worker < 1 GB"] = peak < 1024
    rng = np.random.default_rng(0)
    long_scene = 5578
    long_draws = [np.sort(rng.choice(long_scene, 31, replace=False)) for _ in plans]
    ours_draws = [np.array([p.target_frame, *p.context_frames]) for p in plans]  # frame index == row (every frame kept)
    io = {
        rows: (
            rows_read_per_row_used(args.frames, ours_draws, rows),
            rows_read_per_row_used(long_scene, long_draws, rows),
        )
        for rows in sorted({FRAMES_PER_ROW_GROUP, 8, 64})
    }
    print(
        "frame rows read per frame used: "
        + "; ".join(
            f"{rows} frames per row group: {a:.1f} ({args.frames}-frame scenes), {b:.1f} ({long_scene}-frame scene)"
            for rows, (a, b) in io.items()
        )
    )
    return met


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument(
        "--cases",
        default="light,real",
        help="comma-separated: light (today's synthetic rooms), real (real-size scenes)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="runs of each full-resolution loader row (twice that for the other configs), in turn with an in-process "
        "build (one more at the end); the best of each counts",
    )
    parser.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="build the datasets here and reuse them on later runs (default: a temporary folder)",
    )
    args = parser.parse_args()
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    if args.scenes < 4:
        parser.error("--scenes must be at least 4")
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if not cases or any(c not in ("light", "real") for c in cases):
        parser.error(f"--cases takes light and/or real, got {args.cases!r}")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        met: dict[str, bool] = {}
        for case in cases:
            met.update(run_case(case, root / case, args, real_size=case == "real"))
    print("\ntargets: " + "; ".join(f"{target}: {'met' if ok else 'MISSED'}" for target, ok in met.items()))
    print(
        f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; when other jobs hold the "
        "cores, workers "
        f"cannot run in parallel and the CPU ratio (CPU seconds per episode, all processes) is the load-independent "
        "figure"
    )


if __name__ == "__main__":
    main()
