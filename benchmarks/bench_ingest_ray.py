"""Scenes/s of `ingest --engine ray` on 1 and 2 CPUs against `--engine local --workers 1/2`, same scenes, one run.

A synthetic ScanNet release of several scenes is written in the native format. For each CPU count
the local engine (worker processes) and the Ray engine (a local Ray cluster of that many CPUs,
started before the clock, as a running cluster would be) ingest the same scenes into fresh
datasets; both produce identical bytes. Printed: scenes/s, Ray / local time at equal CPUs
(target <= 1.2x), the engine's overhead per scene ((Ray - local) seconds / scenes, the local
pool's start-up, timed apart, taken out, since Ray's workers are already up) and Ray's own round
trip of an empty task (the scheduling floor). Figures are wall-clock: the engines run one after
the other in the same run, so a busy machine slows both; rerun on a quiet one for absolute figures.

    python benchmarks/bench_ingest_ray.py [--scenes 8] [--frames 120]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from g3dlf_data.synth.scannet import write_scannet_release  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# One driver process per engine and CPU count; Ray's cluster is started (and its workers warmed up)
# before timing, the local pool is created inside `ingest` as a user's run does.
_CHILD = """
import json, os, sys, time
import duckdb, pyarrow as pa, pyarrow.parquet, pipelines.sources.scannet
from pipelines.ingest_driver import ingest
pa.array([b""])
engine, cpus, root, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
empty_task_ms = None
if engine == "ray":
    import ray
    from pipelines.ray_cluster import provide_run_token
    provide_run_token()  # a throwaway token for this cluster, as ingest's own local clusters get: nothing in ~/.ray
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    @ray.remote(num_cpus=1)
    def warm():
        import duckdb, pyarrow as pa, pyarrow.parquet, pipelines.sources.scannet
        pa.array([b""])
        return os.getpid()
    while len(set(ray.get([warm.remote() for _ in range(4 * cpus)]))) < cpus:
        pass
    @ray.remote(num_cpus=1)
    def empty():
        return None
    ray.get(empty.remote())
    start = time.perf_counter()
    ray.get([empty.remote() for _ in range(200)])
    empty_task_ms = (time.perf_counter() - start) / 200 * 1000 * cpus
pool_start = 0.0
if engine == "local" and cpus > 1:  # what ingest's spawn pool pays before its first scene, timed apart
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    pool_start = time.perf_counter()
    with ProcessPoolExecutor(cpus, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(exec, ["import duckdb, pyarrow.parquet, pipelines.sources.scannet"] * cpus))
    pool_start = time.perf_counter() - pool_start
wall = time.perf_counter()
report = ingest("scannet", root, out, workers=cpus, progress=False, engine=engine)
wall = time.perf_counter() - wall
assert not report.scenes_failed, report.scenes_failed
print(json.dumps({"seconds": wall, "scenes": len(report.scenes_written), "empty_task_ms": empty_task_ms,
                  "pool_start_s": pool_start}))
"""


def run(engine: str, cpus: int, root: Path, out: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, engine, str(cpus), str(root), str(out)], capture_output=True, text=True, cwd=REPO
    )
    if proc.returncode:
        raise SystemExit(proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def shard_bytes(dataset: Path) -> dict[str, bytes]:
    return {p.relative_to(dataset).as_posix(): p.read_bytes() for p in sorted(dataset.rglob("*.parquet"))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--frames", type=int, default=120, help="frames per scene")
    parser.add_argument("--real-size", action="store_true", help="ScanNet-sized frames and meshes (slower to write)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per engine and CPU count (the fastest counts)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        t = time.perf_counter()
        release = write_scannet_release(
            work / "raw", scenes=args.scenes, frames=args.frames, distinct_views=8, seed=2, real_size=args.real_size
        )
        print(f"wrote {args.scenes} scenes x {args.frames} frames in {time.perf_counter() - t:.1f} s")
        print(
            f"\n{'CPUs':>4} {'local scenes/s':>15} {'ray scenes/s':>13} {'ray / local time':>17} "
            f"{'overhead per scene':>19} {'empty Ray task':>15}"
        )
        for cpus in (1, 2):
            local = min(
                (run("local", cpus, release.root, work / f"local{cpus}") for _ in range(args.repeats)),
                key=lambda r: r["seconds"],
            )
            ray = min(
                (run("ray", cpus, release.root, work / f"ray{cpus}") for _ in range(args.repeats)),
                key=lambda r: r["seconds"],
            )
            assert shard_bytes(work / f"local{cpus}") == shard_bytes(work / f"ray{cpus}"), "engines disagree"
            n = local["scenes"]
            overhead_ms = (ray["seconds"] - (local["seconds"] - local["pool_start_s"])) / n * 1000
            print(
                f"{cpus:>4} {n / local['seconds']:>15.2f} {n / ray['seconds']:>13.2f} "
                f"{ray['seconds'] / local['seconds']:>16.2f}x "
                f"{overhead_ms:>16.0f} ms {ray['empty_task_ms']:>12.1f} ms"
                + (
                    f"   (local includes {local['pool_start_s']:.1f} s of pool start-up)"
                    if local["pool_start_s"]
                    else ""
                )
            )
        print("\ntarget: ray / local time <= 1.2x at equal CPUs (shards byte-identical between engines: checked)")


if __name__ == "__main__":
    main()
