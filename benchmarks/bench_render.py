"""Rendering throughput of the g3D-LF network: frames/s for rays-for-view, view, panorama, rays-for-BEV and BEV.

A synthetic 6 x 5 x 3 m box room is seen by 29 context frames (ray-cast z-depth, random CLIP patch
features) that build the feature field of one scene; the network has random weights and runs in
eval mode without gradients. One untimed warm-up call per search radius builds the field's k-NN
indices; then each path is timed over a few calls. Sparse sampling (the configs' default) is
compared with dense sampling (every one of the ray's samples through MLP_view) on rays-for-view
and view in the same run.

    python benchmarks/bench_render.py [--device cpu|cuda] [--configs tiny,paper] [--repeats 2]

On CPU the paper config is slow by nature (a 128 M parameter model on a few cores): views run
``--repeats`` times, the panorama, BEV and dense paths once (tiny runs 5x ``--repeats``). With
``--device cuda`` (paper config by default) the paper's RTX 4090 figures (Table 8) are printed
next to ours.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.network.config import G3DLFConfig, get_config  # noqa: E402
from model.network.g3dlf import G3DLF, panorama_inputs, view_inputs  # noqa: E402

ROOM = torch.tensor([6.0, 5.0, 3.0])
CONTEXT_FRAMES = 29
DEPTH_SIZE = (240, 320)  # height, width
PAPER_RTX4090_FPS = {"rays-for-view": 73.6, "view": 71.1, "panorama": 5.9, "rays-for-BEV": 6.3, "BEV": 6.1}


def look_pose(position: torch.Tensor, yaw: float, pitch: float) -> torch.Tensor:
    """OpenCV camera_to_world at ``position`` heading ``yaw``, tilted down by ``pitch`` radians."""
    forward = torch.tensor([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch)])
    right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0])
    down = torch.linalg.cross(forward, right)
    pose = torch.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, position
    return pose


def box_depth(pose: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """z-depth (H, W) of the inside walls, floor and ceiling of the room box, seen from inside."""
    height, width = DEPTH_SIZE
    fx, fy, cx, cy = intrinsics[:4].tolist()
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij"
    )
    camera = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)  # z = 1: the ray parameter is z-depth
    direction = camera @ pose[:3, :3].T
    origin = pose[:3, 3]
    bound = torch.where(direction > 0, ROOM, torch.zeros(3))
    exit_t = torch.where(direction.abs() > 1e-9, (bound - origin) / direction, torch.full_like(direction, math.inf))
    return exit_t.min(-1).values


def synthetic_context(
    config: G3DLFConfig, device: torch.device, seed: int = 0
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Context frames on a 1 m circle around the room centre, looking outwards; plus a target pose and its
    intrinsics."""
    generator = torch.Generator().manual_seed(seed)
    height, width = DEPTH_SIZE
    intrinsics = torch.tensor([288.0, 288.0, (width - 1) / 2, (height - 1) / 2, width, height])
    centre = ROOM / 2
    poses, depths = [], []
    for frame in range(CONTEXT_FRAMES):
        angle = 2 * math.pi * frame / CONTEXT_FRAMES
        position = centre + torch.tensor([math.cos(angle), math.sin(angle), 0.0])
        position[2] = 1.5
        pose = look_pose(position, angle + 0.3, 0.25)
        poses.append(pose)
        depths.append(box_depth(pose, intrinsics))
    grid, dim = config.clip.patch_grid, config.feature_dim
    context = {
        "patch_features": torch.randn(1, CONTEXT_FRAMES, grid, grid, dim, generator=generator).to(device),
        "depth": torch.stack(depths).unsqueeze(0).to(device),
        "camera_to_world": torch.stack(poses).unsqueeze(0).to(device),
        "depth_intrinsics": intrinsics.expand(1, CONTEXT_FRAMES, 6).to(device),
    }
    target = look_pose(torch.tensor([3.3, 2.3, 1.5]), 0.7, 0.2)  # a novel view between the context cameras
    return context, target.unsqueeze(0).to(device), intrinsics.unsqueeze(0).to(device)


def seconds_per_call(run: Callable[[], object], repeats: int, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        run()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / repeats


def bench_config(name: str, device: torch.device, repeats: int) -> list[tuple[str, str, str, float]]:
    config = get_config(name)
    torch.manual_seed(0)
    sparse_model = G3DLF(config).to(device).eval()
    dense_config = config.replace(view=replace(config.view, sparse=False))
    dense_model = G3DLF(dense_config).to(device).eval()
    dense_model.load_state_dict(sparse_model.state_dict())
    context, target, intrinsics = synthetic_context(config, device)
    field = sparse_model.build_field(context)
    view = view_inputs(target, intrinsics, config)
    panorama = panorama_inputs(target, intrinsics, torch.zeros(1, dtype=torch.long, device=device), config)
    centre = torch.tensor([[3.0, 2.5]], device=device)
    bev = {"center": centre, "yaw": torch.tensor([0.7], device=device), "top": torch.tensor([1.5], device=device)}
    if name == "tiny":
        repeats *= 5  # milliseconds per call: more calls for steadier numbers
    slow = 1 if name == "paper" and device.type == "cpu" else repeats
    paths = [
        ("rays-for-view", "sparse", lambda: sparse_model.render_view_rays(field, view), repeats),
        ("view", "sparse", lambda: sparse_model.forward_view(field, view), repeats),
        ("panorama", "sparse", lambda: sparse_model.forward_panorama(field, panorama), slow),
        ("rays-for-BEV", "sparse", lambda: sparse_model.render_bev_rays(field, bev), slow),
        ("BEV", "sparse", lambda: sparse_model.forward_bev(field, bev), slow),
        ("rays-for-view", "dense", lambda: dense_model.render_view_rays(field, view), slow),
        ("view", "dense", lambda: dense_model.forward_view(field, view), slow),
    ]
    rows = []
    with torch.no_grad():
        # warm-up, untimed: builds the field's k-NN indices (one per search radius), allocator, kernels
        kept = sparse_model.render_view_rays(field, view).evaluated.sum().item()
        sparse_model.forward_bev(field, bev)
        print(
            f"[{name}] field: {len(field)} feature points; view: {config.view.grid**2} rays x "
            f"{config.view.num_samples} samples, "
            f"{kept} samples through MLP_view when sparse; parameters: "
            f"{sum(p.numel() for p in sparse_model.parameters()) / 1e6:.1f} M",
            flush=True,
        )
        for path, sampling, run, count in paths:
            seconds = seconds_per_call(run, count, device)
            rows.append((name, path, sampling, seconds))
            print(f"  {path:<14} {sampling:<6} {seconds * 1000:10.1f} ms  {1 / seconds:8.2f} FPS", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--configs", help="comma-separated model configs (default: tiny,paper on cpu, paper on cuda)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--repeats", type=int, default=2, help="timed calls per path")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device visible to torch")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    print(f"device: {name}")
    configs = args.configs or ("paper" if device.type == "cuda" else "tiny,paper")
    rows = [row for name in configs.split(",") for row in bench_config(name.strip(), device, args.repeats)]

    print(
        f"\n{'config':<7} {'path':<14} {'sampling':<8} {'FPS':>9}"
        + (f" {'paper RTX 4090':>15}" if device.type == "cuda" else "")
    )
    for name, path, sampling, seconds in rows:
        paper = (
            f" {PAPER_RTX4090_FPS[path]:>15.1f}"
            if device.type == "cuda" and name == "paper" and sampling == "sparse"
            else ""
        )
        print(f"{name:<7} {path:<14} {sampling:<8} {1 / seconds:>9.2f}{paper}")
    for name in dict.fromkeys(row[0] for row in rows):
        timing = {(path, sampling): seconds for config, path, sampling, seconds in rows if config == name}
        for path in ("rays-for-view", "view"):
            speedup = timing[(path, "dense")] / timing[(path, "sparse")]
            target = " (target >= 10x)" if name == "paper" else " (tiny: the MLP is too small for sampling to matter)"
            print(f"{name}: sparse sampling is {speedup:.1f}x faster than dense on {path}{target}")


if __name__ == "__main__":
    main()
