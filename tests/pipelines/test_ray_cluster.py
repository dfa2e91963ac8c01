"""Ingest, training-frames and validate on a real local Ray cluster (a head node and a worker node, 1 CPU each,
on this machine).

The cluster is started once for the module by Ray's own multi-node test harness and stopped after;
every ingest connects to it by address, as a user's driver would.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from g3dlf_data.dataset.manifest import MANIFEST
from g3dlf_data.dataset.validate import validate_dataset
from g3dlf_data.errors import G3dlfError
from g3dlf_data.synth.scannet import write_scannet_release
from g3dlf_data.training.training_frames import DIRECTORY, build_training_frames
from pipelines.ingest_driver import ingest
from pipelines.ray_cluster import ray_mapper

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
NODE = {"num_cpus": 1, "object_store_memory": 80 << 20}


@pytest.fixture(scope="module")
def ray_address():
    """HOST:PORT of a two-node cluster (head + worker, 1 CPU each) on this machine, for the module."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    cluster = Cluster(initialize_head=True, head_node_args={**NODE, "include_dashboard": False})
    cluster.add_node(**NODE)
    cluster.wait_for_nodes()
    yield cluster.address
    cluster.shutdown()


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """Three scenes long enough (160 frames) for a kill to land mid-scene (6 rendered views cycled, so
    images do not match poses: datasets are validated without the re-projection check)."""
    return write_scannet_release(
        tmp_path_factory.mktemp("raw"),
        scenes=3,
        frames=160,
        color_size=(320, 240),
        depth_size=(160, 120),
        distinct_views=6,
        seed=3,
    )


@pytest.fixture(scope="module")
def reference(release, tmp_path_factory) -> dict[str, bytes]:
    """Shards and manifest of the local engine on the same input."""
    out = tmp_path_factory.mktemp("local") / "ds"
    ingest("scannet", release.root, out, progress=False)
    return shard_bytes(out)


def shard_bytes(dataset: Path) -> dict[str, bytes]:
    return {
        p.relative_to(dataset).as_posix(): p.read_bytes()
        for p in sorted(dataset.rglob("*.parquet")) + [dataset / MANIFEST]
    }


def test_ray_and_local_engines_write_identical_bytes(ray_address, release, reference, tmp_path):
    out = tmp_path / "ds"
    report = ingest("scannet", release.root, out, engine="ray", ray_address=ray_address, progress=False)
    assert sorted(report.scenes_written) == [s.scene_id for s in release.scenes]
    assert shard_bytes(out) == reference
    assert validate_dataset(out, reprojection=False).ok


def test_a_reference_folder_on_ray_gives_the_local_engines_bytes(ray_address, release, tmp_path):
    """`ingest reference` of the reference trainer's data/ folder (here exported from the release) on the cluster
    writes exactly what the local engine writes."""
    from pipelines.reference_export import export_reference

    ingest("scannet", release.root, tmp_path / "scannet", progress=False)
    data = tmp_path / "data"
    export_reference(tmp_path / "scannet", data, every=10, size=(160, 120), progress=False)
    local = ingest("reference", data, tmp_path / "local", progress=False)
    on_ray = ingest("reference", data, tmp_path / "ray", engine="ray", ray_address=ray_address, progress=False)
    assert sorted(on_ray.scenes_written) == sorted(local.scenes_written) == [s.scene_id for s in release.scenes]
    assert shard_bytes(tmp_path / "ray") == shard_bytes(tmp_path / "local")
    assert validate_dataset(tmp_path / "ray", reprojection=False).ok


def test_worker_killed_mid_scene_is_retried_to_the_same_bytes(ray_address, release, reference, tmp_path):
    out = tmp_path / "ds"
    killed: list[int] = []

    def kill_first_writer() -> None:
        """SIGKILL the worker process writing a scene; its pid is in the name of the part it is writing."""
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            for partial in out.glob("frames/*/.part-*.partial"):
                pid = int(partial.name.split(".")[-2])
                if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::"):
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
            time.sleep(0.001)

    killer = threading.Thread(target=kill_first_writer)
    killer.start()
    report = ingest("scannet", release.root, out, engine="ray", ray_address=ray_address, progress=False)
    killer.join()
    assert killed, "no worker was caught writing a scene"
    assert not Path(f"/proc/{killed[0]}").exists()
    assert sorted(report.scenes_written) == [s.scene_id for s in release.scenes] and not report.scenes_failed
    assert shard_bytes(out) == reference
    assert not list(out.rglob("*.partial"))


def test_bad_scene_fails_alone_without_retries(ray_address, release, tmp_path):
    root = tmp_path / "raw"
    shutil.copytree(release.root, root)
    victim = release.scenes[1].scene_id
    sens = root / "scans" / victim / f"{victim}.sens"
    sens.write_bytes(sens.read_bytes()[: sens.stat().st_size // 2])
    start = time.perf_counter()
    report = ingest("scannet", root, tmp_path / "ds", engine="ray", ray_address=ray_address, progress=False)
    assert list(report.scenes_failed) == [victim]
    assert f"{victim}.sens" in report.scenes_failed[victim] and "re-download" in report.scenes_failed[victim]
    assert len(report.scenes_written) == 2 and not (tmp_path / "ds" / "frames" / victim).exists()
    assert validate_dataset(tmp_path / "ds", reprojection=False).ok
    assert time.perf_counter() - start < 60


def test_killed_driver_then_rerun_resumes(ray_address, release, reference, tmp_path):
    out = tmp_path / "ds"
    cmd = [
        sys.executable,
        "-m",
        "cli.data",
        "ingest",
        "scannet",
        str(release.root),
        "--out",
        str(out),
        "--engine",
        "ray",
        "--ray-address",
        ray_address,
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not list((out / "_complete").glob("*.json")):
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 1 <= len(list((out / "_complete").glob("*.json"))) < 3, (
        "the kill should land between the first and last scene"
    )
    assert not (out / MANIFEST).exists()
    rerun = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert "already complete (resumed)" in rerun.stdout
    assert shard_bytes(out) == reference
    assert not list(out.rglob("*.partial"))


def test_unreachable_cluster_is_a_clear_error(release, tmp_path):
    with pytest.raises(G3dlfError, match=r"could not reach the Ray cluster at 127\.0\.0\.1:9 .*ray start --head"):
        ingest("scannet", release.root, tmp_path / "ds", engine="ray", ray_address="127.0.0.1:9", progress=False)
    assert not (tmp_path / "ds").exists()


def test_missing_ray_names_the_extra_and_writes_nothing(release, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as it does where Ray is not installed
    with pytest.raises(G3dlfError, match=r"pip install 'g3dlf-data\[ray\]'"):
        ingest("scannet", release.root, tmp_path / "ds", engine="ray", progress=False)
    assert not (tmp_path / "ds").exists()


def cli_output(*args: str) -> str:
    done = subprocess.run([sys.executable, "-m", "cli.data", *args], cwd=REPO, capture_output=True, text=True)
    assert done.returncode in (0, 1), done.stderr
    return done.stdout


def test_training_frames_and_validate_on_ray_match_the_local_engine(ray_address, release, tmp_path):
    """One Ray task per scene for `training-frames` and `validate`, the driver writing only the summary: the
    training frames are byte-identical to the local engine's and the validation report is the same."""
    local = tmp_path / "local"
    ingest("scannet", release.root, local, progress=False)
    on_ray = tmp_path / "ray"
    shutil.copytree(local, on_ray)
    built = build_training_frames(local, color_min_side=60, progress=False)
    frames = cli_output(
        "training-frames", str(on_ray), "--min-side", "60", "--engine", "ray", "--ray-address", ray_address
    )
    assert f"{len(built)} scene(s) built" in frames
    written = sorted(p.relative_to(local).as_posix() for p in (local / DIRECTORY).iterdir())
    assert written == sorted(p.relative_to(on_ray).as_posix() for p in (on_ray / DIRECTORY).iterdir())
    assert all((local / name).read_bytes() == (on_ray / name).read_bytes() for name in written)
    report = cli_output("validate", str(local), "--sample-frames", "2")
    assert "scene0000_00" in report  # the re-projection lines (and problems: views are cycled) of every scene
    assert (
        cli_output("validate", str(local), "--sample-frames", "2", "--engine", "ray", "--ray-address", ray_address)
        == report
    )
    same = validate_dataset(local, sample_frames=2, mapper=ray_mapper(ray_address))
    assert same.checked == validate_dataset(local, sample_frames=2).checked and same.checked["reprojected scenes"] == 3
