"""The same dataset on an S3-API bucket vs on local disk: ingest, episodes, frame I/O and region queries.

A loopback S3-API server (moto's werkzeug app in its own process, so its Python does not share this
process's GIL) serves the bucket; a thin WSGI wrapper around it counts the bytes it sends for frames
parts, so "frames fetched" is measured on the wire. Input: ``--scenes`` synthetic ScanNet scenes at the
native sensor size (1296x968 JPEG colour, 640x480 zlib depth: ~660 KB a frame; ``distinct_views`` keeps
writing fast), raw files local. Every figure is a ratio measured in this run:

- ingest to ``s3://`` vs to a local folder (frames/s; target >= 0.7x), byte-identical manifests checked;
- episodes/s from the bucket vs local (same `EpisodeSampler` draws, scenes already loaded; target >= 0.5x);
- frames fetched per frame used (bytes of frames parts served / mean stored bytes of a frame row; target
  <= 1.5), next to the rows of the row groups a local read touches per frame used (the layout's own figure);
- region-query p50 (`in_box`, random boxes, scene and catalog cached) remote vs local (target <= 2x).

CPU seconds are printed next to wall clock (this process, and the server process on its own): on a
machine shared with other jobs the CPU figures are the steadier ones. moto is a Python server and much
slower per request than a real object store; the remote figures are a pessimistic bound.

    python benchmarks/bench_remote.py [--scenes 2] [--frames 120] [--episodes 12] [--queries 200]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from g3dlf_data.episodes import EpisodeConfig, EpisodeSampler  # noqa: E402
from g3dlf_data.ingest import LanguageInputs, ingest  # noqa: E402
from g3dlf_data.manifest import MANIFEST  # noqa: E402
from g3dlf_data.query import RegionQueries  # noqa: E402
from g3dlf_data.reader import DatasetReader  # noqa: E402
from g3dlf_data.storage import as_path  # noqa: E402
from g3dlf_data.synth.scannet import write_scannet_release  # noqa: E402
from g3dlf_data.vocab import build_vocab, save_vocab  # noqa: E402

SERVER = r'''
import json, sys, threading
from werkzeug.serving import make_server
from moto.moto_server.werkzeug_app import DomainDispatcherApplication, MotoRequestHandler, create_backend_app

moto = DomainDispatcherApplication(create_backend_app)
counts = {"frames_bytes": 0, "requests": 0}
lock = threading.Lock()

def app(environ, start_response):
    path = environ.get("PATH_INFO", "")
    if path.startswith("/_bench/"):
        if path == "/_bench/reset":
            with lock:
                counts.update(frames_bytes=0, requests=0)
        body = json.dumps(counts).encode()
        start_response("200 OK", [("Content-Type", "application/json"), ("Content-Length", str(len(body)))])
        return [body]
    chunks = list(moto(environ, start_response))
    with lock:
        counts["requests"] += 1
        if environ["REQUEST_METHOD"] == "GET" and "/frames/" in path:
            counts["frames_bytes"] += sum(len(c) for c in chunks)
    return chunks

make_server("127.0.0.1", int(sys.argv[1]), app, threaded=True, request_handler=MotoRequestHandler).serve_forever()
'''


class Server:
    """The loopback S3-API server process, its counters and its CPU time."""

    def __init__(self) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.endpoint = f"http://127.0.0.1:{self.port}"
        self.process = subprocess.Popen([sys.executable, "-c", SERVER, str(self.port)], stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while True:
            try:
                self.counters()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        os.environ.update(AWS_ENDPOINT_URL=self.endpoint, AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench",
                          AWS_DEFAULT_REGION="us-east-1")
        urllib.request.urlopen(urllib.request.Request(f"{self.endpoint}/bench", method="PUT")).read()  # CreateBucket

    def counters(self, reset: bool = False) -> dict:
        return json.loads(urllib.request.urlopen(f"{self.endpoint}/_bench/{'reset' if reset else 'counters'}").read())

    def cpu_s(self) -> float:
        fields = Path(f"/proc/{self.process.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        self.process.kill()
        self.process.wait()


class Clock:
    """Wall clock, this process's CPU time and the server's CPU time over a block."""

    def __init__(self, server: Server) -> None:
        self.server = server

    def __enter__(self) -> "Clock":
        self.wall, self.cpu, self.server_cpu = time.perf_counter(), time.process_time(), self.server.cpu_s()
        return self

    def __exit__(self, *exc) -> None:
        self.wall = time.perf_counter() - self.wall
        self.cpu = time.process_time() - self.cpu
        self.server_cpu = self.server.cpu_s() - self.server_cpu


def ratio_line(name: str, remote: float, local: float, unit: str, target: str) -> None:
    print(f"  {name:<34} remote {remote:10.3f}   local {local:10.3f} {unit:<10} ratio {remote / local:6.2f}x   (target {target})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--queries", type=int, default=200)
    args = parser.parse_args()
    server = Server()
    try:
        with tempfile.TemporaryDirectory(prefix="bench-remote-") as tmp:
            os.environ["G3DLF_DATA_CACHE"] = str(Path(tmp) / "cache")
            run(Path(tmp), server, args)
    finally:
        server.stop()


def run(tmp: Path, server: Server, args) -> None:
    release = write_scannet_release(tmp / "raw", scenes=args.scenes, frames=args.frames, color_size=(1296, 968),
                                    depth_size=(640, 480), distinct_views=6, val_scenes=0)
    language = LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent)
    local, remote = tmp / "dataset", "s3://bench/dataset"
    total_frames = args.scenes * args.frames
    print(f"{args.scenes} scenes x {args.frames} frames (1296x968 / 640x480), server {server.endpoint} (moto, own process)")

    print("ingest (1 worker, raw files local):")
    with Clock(server) as local_ingest:
        ingest("scannet", release.root, local, language=language, progress=False)
    with Clock(server) as remote_ingest:
        ingest("scannet", release.root, remote, language=language, progress=False)
    same = (as_path(remote) / MANIFEST).read_bytes() == (local / MANIFEST).read_bytes()
    ratio_line("frames/s", total_frames / remote_ingest.wall, total_frames / local_ingest.wall, "frames/s", ">= 0.7x")
    ratio_line("CPU s (this process)", remote_ingest.cpu, local_ingest.cpu, "s", "-")
    print(f"  server CPU during the bucket ingest: {remote_ingest.server_cpu:.2f} s; manifests byte-identical: {same}")
    remote_rg1 = "s3://bench/dataset-rg1"
    with Clock(server) as rg1_ingest:
        ingest("scannet", release.root, remote_rg1, language=language, progress=False, frames_per_row_group=1)
    ratio_line("frames/s, 1 frame per row group", total_frames / rg1_ingest.wall, total_frames / local_ingest.wall, "frames/s",
               "-")
    for dataset in (local, remote, remote_rg1):
        save_vocab(dataset, build_vocab(dataset))

    print(f"episodes ({args.episodes}, after one warm-up episode per scene):")
    config = EpisodeConfig(episodes_per_scene=args.episodes)
    samplers = {"local": EpisodeSampler(local, config), "remote": EpisodeSampler(remote, config),
                "remote_rg1": EpisodeSampler(remote_rg1, config)}
    for sampler in samplers.values():
        for index in range(args.scenes):
            sampler.episode(index)
    clocks, fetched, used = {}, {}, 0
    for name, sampler in samplers.items():
        server.counters(reset=True)
        with Clock(server) as clock:
            episodes = [sampler.episode(index) for index in range(args.scenes, args.scenes + args.episodes)]
        clocks[name] = clock
        fetched[name] = server.counters()["frames_bytes"]
        used = sum(1 + len(e.context.frame_index) for e in episodes)
    fetched_bytes = fetched["remote"]
    ratio_line("episodes/s", args.episodes / clocks["remote"].wall, args.episodes / clocks["local"].wall, "ep/s", ">= 0.5x")
    ratio_line("CPU s per episode (this process)", clocks["remote"].cpu / args.episodes, clocks["local"].cpu / args.episodes,
               "s", "-")
    print(f"  server CPU per remote episode: {clocks['remote'].server_cpu / args.episodes:.3f} s")
    reader = DatasetReader(local)
    frame_bytes = reader.manifest["tables"]["frames"]["bytes"] / reader.manifest["tables"]["frames"]["rows"]
    rows_touched = sum(rows_in_groups_read(reader, e.scene_id, [e.target.frame_index, *e.context.frame_index]) for e in episodes)
    print(f"  frames fetched per frame used: {fetched_bytes / frame_bytes / used:.2f} (target <= 1.5; {fetched_bytes / 1e6:.1f} MB "
          f"for {used} frames used); rows of the row groups read per frame used, local: {rows_touched / used:.2f}")
    print(f"  with 1 frame per row group (`ingest --frames-per-row-group 1`): frames fetched per frame used "
          f"{fetched['remote_rg1'] / frame_bytes / used:.2f} (target <= 1.5)")
    ratio_line("episodes/s, 1 frame per row group", args.episodes / clocks["remote_rg1"].wall, args.episodes / clocks["local"].wall,
               "ep/s", ">= 0.5x")

    print(f"region queries (in_box, {args.queries} random boxes, warm):")
    rng = np.random.default_rng(0)
    scene_ids = reader.scene_ids()
    boxes = [(scene_ids[i % len(scene_ids)], *sorted_box(rng)) for i in range(args.queries)]
    p50 = {}
    for name, dataset in (("local", local), ("remote", remote)):
        with RegionQueries(dataset) as q:
            for scene_id in scene_ids:
                q.in_box(scene_id, (0, 0, 0), (1, 1, 1))  # loads the scene (and, remote, the cached catalog)
            times = []
            for scene_id, lo, hi in boxes:
                start = time.perf_counter()
                q.in_box(scene_id, lo, hi)
                times.append(time.perf_counter() - start)
        p50[name] = float(np.median(times)) * 1e3
    ratio_line("p50 latency", p50["remote"], p50["local"], "ms", "<= 2x")


def rows_in_groups_read(reader: DatasetReader, scene_id: str, frames: list[int]) -> int:
    """Rows of the row groups `read_frame_table` reads for ``frames`` (whole row groups are the unit)."""
    wanted = np.asarray(frames)[:, None]
    total = 0
    for part in reader._frame_parts(scene_id):
        groups = np.flatnonzero(((wanted >= part.frame_min) & (wanted <= part.frame_max)).any(0))
        total += sum(part.metadata.row_group(int(g)).num_rows for g in groups)
    return total


def sorted_box(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    a, b = rng.uniform(-1, 6, 3), rng.uniform(-1, 6, 3)
    return np.minimum(a, b), np.maximum(a, b)


if __name__ == "__main__":
    main()
