"""Datasets on an S3-API bucket (moto on 127.0.0.1, every byte over HTTP) against the same input on local disk:
the same bytes, the same answers, and the same guarantees when an ingest is killed or the store goes away."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from g3dlf_data.dataset.manifest import MANIFEST, load_manifest
from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.dataset.usable_frames import USABILITY_COLUMNS
from g3dlf_data.dataset.validate import dataset_info, validate_dataset
from g3dlf_data.errors import DatasetError
from g3dlf_data.regions.queries import RegionQueries
from g3dlf_data.storage import as_path
from g3dlf_data.training.episodes import EpisodeSampler
from g3dlf_data.training.loader import episode_to_dict
from g3dlf_data.training.vocab import build_vocab, save_vocab
from pipelines.ingest_driver import LanguageInputs, ingest
from tests.pipelines.test_ingest_driver import language, release, shard_bytes  # noqa: F401  (release: the same synthetic input)
from tests.s3_fixtures import RestartableServer, object_bytes, upload_tree

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def local_dataset(release, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "ds"
    ingest("scannet", release.root, out, language=language(release), progress=False)
    save_vocab(out, build_vocab(out))
    return out


def remote_parts(server, uri: str) -> dict[str, bytes]:
    bucket, _, prefix = uri.removeprefix("s3://").partition("/")
    keys = [k for k in server.keys(bucket, prefix + "/") if k.endswith(".parquet") or k.endswith("/" + MANIFEST)]
    return {k.removeprefix(prefix + "/"): object_bytes(server, f"s3://{bucket}/{k}") for k in keys}


def same_values(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_values(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_values(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return np.array_equal(a.numpy(), b.numpy(), equal_nan=a.is_floating_point())
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b, equal_nan=True)
    return a == b


def test_bucket_dataset_is_byte_identical_and_answers_the_same(release, local_dataset, s3_bucket, s3_server):
    # raw input local, dataset on the bucket; and raw input on the bucket too (ScanNet .sens read by ranged GETs)
    out = f"{s3_bucket}/ds"
    ingest("scannet", release.root, out, language=language(release), progress=False)
    raw = upload_tree(s3_server, release.root, f"{s3_bucket}/raw")
    scanrefer = f"{raw}/{release.scanrefer_file.relative_to(release.root).as_posix()}"
    sceneverse = f"{raw}/{release.sceneverse_root.parent.relative_to(release.root).as_posix()}"
    from_bucket = f"{s3_bucket}/ds-from-bucket"
    report = ingest("scannet", raw, from_bucket, language=LanguageInputs(scanrefer, sceneverse), progress=False)
    assert sorted(report.scenes_written) == [s.scene_id for s in release.scenes] and not report.scenes_failed
    expected = shard_bytes(local_dataset)
    assert remote_parts(s3_server, out) == expected  # same sha256 in the manifest, same bytes part for part
    assert remote_parts(s3_server, from_bucket) == expected
    save_vocab(out, build_vocab(out))
    assert object_bytes(s3_server, f"{out}/vocab.json") == (local_dataset / "vocab.json").read_bytes()

    remote_info, local_info = dataset_info(out), dataset_info(local_dataset)
    assert remote_info.pop("dataset") == out
    local_info.pop("dataset")
    assert remote_info == local_info
    checked = validate_dataset(out)
    assert checked.ok, checked.problems
    assert not checked.warnings and checked.checked == validate_dataset(local_dataset).checked
    assert checked.reprojection == validate_dataset(local_dataset).reprojection

    scene = release.scenes[1]
    obj = scene.objects[0]
    frames = DatasetReader(local_dataset).frames(scene.scene_id)
    view = int(frames.frame_index[frames.pose_valid][1])
    with RegionQueries(out) as remote, RegionQueries(local_dataset) as local:
        for query in (
            lambda q: q.in_box(scene.scene_id, obj.aabb[0], obj.aabb[1]),
            lambda q: q.near_point(scene.scene_id, np.mean(obj.aabb, 0), 1.5),
            lambda q: q.in_view(scene.scene_id, view),
            lambda q: q.in_bev(scene.scene_id, 0.0, 0.0),
        ):
            assert query(remote).to_json() == query(local).to_json()
        sql = "SELECT scene_id, count(*), sum(x) FROM points WHERE instance_id >= 0 GROUP BY ALL ORDER BY ALL"
        assert remote.con.execute(sql).fetchall() == local.con.execute(sql).fetchall()  # the view over remote parts

    remote_reader, local_reader = DatasetReader(out), DatasetReader(local_dataset)
    wanted = [11, 0, 5]
    assert remote_reader.read_frames(scene.scene_id, wanted) == local_reader.read_frames(scene.scene_id, wanted)
    remote_episodes, local_episodes = EpisodeSampler(out), EpisodeSampler(local_dataset)
    for index in range(3):
        assert same_values(
            episode_to_dict(remote_episodes.episode(index)), episode_to_dict(local_episodes.episode(index))
        )


def test_bucket_catalog_and_footers_come_from_the_local_cache(local_dataset, s3_bucket, s3_server, release):
    out = f"{s3_bucket}/ds"
    upload_tree(s3_server, local_dataset, out)
    cache = Path(os.environ["G3DLF_DATA_CACHE"])
    with RegionQueries(out) as q:
        q.in_box(release.scenes[0].scene_id, (-9, -9, -9), (9, 9, 9))
    DatasetReader(out).read_frames(release.scenes[0].scene_id, [3])
    assert len(list((cache / "objects").glob("*.duckdb"))) == 1 and len(list((cache / "footers").glob("*"))) == 1
    bucket = out.removeprefix("s3://").split("/")[0]
    s3_server.client().delete_object(Bucket=bucket, Key="ds/catalog.duckdb")  # the cached copy serves from now on
    with RegionQueries(out) as q:
        assert q.in_box(release.scenes[0].scene_id, (-9, -9, -9), (9, 9, 9)).instances


def test_bucket_frame_metadata_is_read_once_then_comes_from_the_local_cache(
    local_dataset, s3_bucket, s3_server, release
):
    out = f"{s3_bucket}/ds"
    upload_tree(s3_server, local_dataset, out)
    scene_ids = [s.scene_id for s in release.scenes]
    local = DatasetReader(local_dataset)
    expected_frames = local.frames(scene_ids[0]).table
    expected_columns = local.frame_columns(scene_ids, USABILITY_COLUMNS)

    def same(a, b) -> bool:  # values compared as printed: NaN (invalid poses) equals NaN
        return a.schema == b.schema and repr(a.to_pydict()) == repr(b.to_pydict())

    for reader in (DatasetReader(out), DatasetReader(out)):  # a second reader, like another process, finds it cached
        start = len(s3_server.requests)
        assert same(reader.frames(scene_ids[0]).table, expected_frames)
        columns = reader.frame_columns(scene_ids, USABILITY_COLUMNS)
        assert list(columns) == scene_ids and all(same(columns[s], expected_columns[s]) for s in scene_ids)
    assert not s3_server.requests_since(start, "/frames/")
    assert len(list((Path(os.environ["G3DLF_DATA_CACHE"]) / "frame-metadata").glob("*.parquet"))) == len(scene_ids)


def ingest_command(release, out: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cli.data",
        "ingest",
        "scannet",
        str(release.root),
        "--out",
        out,
        "--scanrefer",
        str(release.scanrefer_file),
        "--sceneverse",
        str(release.sceneverse_root.parent),
        "--no-progress",
    ]


def markers(server, uri: str) -> list[str]:
    bucket, _, prefix = uri.removeprefix("s3://").partition("/")
    return server.keys(bucket, f"{prefix}/_complete/")


def assert_no_half_visible_scene(server, uri: str) -> None:
    """Every scene with a marker has all its parts; parts of unmarked scenes are invisible to readers."""
    bucket, _, prefix = uri.removeprefix("s3://").partition("/")
    present = set(server.keys(bucket, prefix + "/"))
    for key in markers(server, uri):
        marker = json.loads(object_bytes(server, f"s3://{bucket}/{key}"))
        assert all(f"{prefix}/{f['path']}" in present for f in marker["files"])


def test_killed_bucket_ingest_then_rerun_is_clean(release, local_dataset, s3_bucket, s3_server):
    out = f"{s3_bucket}/killed"
    cmd = ingest_command(release, out)
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not markers(s3_server, out):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(markers(s3_server, out)) < 3, "the kill should land before the last scene completes"
    assert_no_half_visible_scene(s3_server, out)
    with pytest.raises(DatasetError, match="half-written dataset"):
        load_manifest(out)
    rerun = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert "already complete (resumed)" in rerun.stdout
    assert remote_parts(s3_server, out) == shard_bytes(local_dataset)
    result = validate_dataset(out)
    assert result.ok and not result.warnings, (result.problems, result.warnings)  # orphans of the killed scene are gone


def test_store_going_away_mid_ingest_fails_clearly_and_rerun_is_clean(release, local_dataset, tmp_path):
    store = RestartableServer()
    server = store.start()
    env = {**os.environ, **server.env(), "G3DLF_DATA_CACHE": str(tmp_path / "cache")}
    server.client().create_bucket(Bucket="restart")
    out = "s3://restart/ds"
    try:
        proc = subprocess.Popen(
            ingest_command(release, out), cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not markers(server, out):
            time.sleep(0.05)
        store.stop()  # the store goes away (connection refused) part-way through the run
        start = time.time()
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode != 0 and time.time() - start < 60  # bounded retries, no hang
        last = stderr.strip().splitlines()[-1]
        assert last.startswith("error: s3://restart/ds") and "unreachable" in last, stderr[-2000:]
        server = store.start()  # back, with what it held
        assert markers(server, out) and len(markers(server, out)) < 3
        assert_no_half_visible_scene(server, out)
        rerun = subprocess.run(ingest_command(release, out), cwd=REPO, env=env, capture_output=True, text=True)
        assert rerun.returncode == 0, rerun.stderr
        assert "already complete (resumed)" in rerun.stdout
        assert remote_parts(server, out) == shard_bytes(local_dataset)
    finally:
        store.stop()


def test_cli_errors_on_bucket_are_one_line(s3_bucket):
    run = subprocess.run(
        [sys.executable, "-m", "cli.data", "info", "s3://no-such-bucket-anywhere/ds"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2
    assert run.stderr.strip() == (
        "error: s3://no-such-bucket-anywhere/ds/manifest.json: bucket 'no-such-bucket-anywhere' "
        "does not exist; create it or correct the URI"
    )
    run = subprocess.run(
        [sys.executable, "-m", "cli.data", "validate", f"{s3_bucket}/empty"], cwd=REPO, capture_output=True, text=True
    )
    assert run.returncode == 2 and run.stderr.strip().splitlines() == [
        f"error: {s3_bucket}/empty: not a g3dlf-data dataset (no manifest.json); create one with `g3dlf-data ingest "
        "...`"
    ]
    assert as_path(s3_bucket).exists()


def test_cli_commands_take_bucket_datasets(local_dataset, s3_bucket, s3_server, release, tmp_path):
    from typer.testing import CliRunner

    from cli.data import app

    uri = upload_tree(s3_server, local_dataset, f"{s3_bucket}/ds")
    runner = CliRunner()
    scene = release.scenes[0].scene_id

    def ok(*args: str) -> str:
        result = runner.invoke(app, ["--cache", str(tmp_path / "cache"), *args])
        assert result.exit_code == 0, result.output
        return result.output

    catalog = object_bytes(s3_server, f"{uri}/catalog.duckdb")
    assert ok("catalog", "rebuild", uri).strip() == f"rebuilt {uri}/catalog.duckdb"
    assert object_bytes(s3_server, f"{uri}/manifest.json") == (local_dataset / MANIFEST).read_bytes()
    assert object_bytes(s3_server, f"{uri}/catalog.duckdb") != catalog  # rebuilt for the bucket (no local views)
    assert ok("vocab", uri).startswith(f"wrote {uri}/vocab.json")
    assert object_bytes(s3_server, f"{uri}/vocab.json") == (local_dataset / "vocab.json").read_bytes()
    assert (tmp_path / "cache" / "objects").is_dir()  # --cache took effect
    query = ["--scene", scene, "--point", "1", "1", "1", "--radius", "2", "--format", "json"]
    assert ok("query-region", uri, *query) == ok("query-region", str(local_dataset), *query)
    ok("render-episode", uri, "--scene", scene, "--out", str(tmp_path / "remote.png"))
    ok("render-episode", str(local_dataset), "--scene", scene, "--out", str(tmp_path / "local.png"))
    assert (tmp_path / "remote.png").read_bytes() == (tmp_path / "local.png").read_bytes()
    ok("export-reference", uri, str(tmp_path / "remote-ref"), "--every", "4", "--no-progress")
    ok("export-reference", str(local_dataset), str(tmp_path / "local-ref"), "--every", "4", "--no-progress")
    exported = {
        p.relative_to(tmp_path / "local-ref").as_posix() for p in (tmp_path / "local-ref").rglob("*") if p.is_file()
    }
    assert exported == {
        p.relative_to(tmp_path / "remote-ref").as_posix() for p in (tmp_path / "remote-ref").rglob("*") if p.is_file()
    }
    for name in exported - {"g3dlf-export.json"}:  # the record names the dataset it came from
        assert (tmp_path / "remote-ref" / name).read_bytes() == (tmp_path / "local-ref" / name).read_bytes(), name


@pytest.mark.parametrize("source", ["structured3d", "hm3d"])
def test_raw_scans_read_from_a_bucket_give_the_same_dataset(source, s3_bucket, s3_server, tmp_path):
    """Structured3D and HM3D releases on a bucket ingest to the same bytes as from a local folder."""
    from g3dlf_data.synth.hm3d import write_hm3d
    from g3dlf_data.synth.structured3d import write_structured3d
    from pipelines.sources.hm3d import Options as HM3DOptions

    if source == "structured3d":
        raw, options = write_structured3d(tmp_path / "raw", rooms=2, views_per_room=2, seed=5).root, None
    else:
        raw, options = write_hm3d(tmp_path / "raw").root, HM3DOptions(views_per_scene=1, width=64, height=48)
    ingest(source, raw, tmp_path / "local", options, progress=False)
    uri = upload_tree(s3_server, raw, f"{s3_bucket}/raw-{source}")
    ingest(source, uri, tmp_path / "from-bucket", options, progress=False)
    local, remote = load_manifest(tmp_path / "local"), load_manifest(tmp_path / "from-bucket")
    # every part the same bytes (sha256), the scenes table's raw-file list included
    assert remote["files"] == local["files"] and remote["num_scenes"] == local["num_scenes"] >= 1


def test_one_scene_on_a_bucket_requests_nothing_of_the_other_scenes(local_dataset, s3_bucket, s3_server):
    """A region query and a one-scene sampler on a bucket dataset: no request names another scene's object and
    nothing is listed (they used to scan every scene's scenes part); a second sampler start-up on the same scene
    requests no scenes or frames object at all (its start index is in the local cache)."""
    uri = upload_tree(s3_server, local_dataset, f"{s3_bucket}/ds")
    scenes = DatasetReader(local_dataset).scene_ids()
    scene, others = scenes[0], scenes[1:]
    start = len(s3_server.requests)
    with RegionQueries(uri) as q:
        q.near_point(scene, (0.0, 0.0, 0.5), 1.0)
        q.in_view(scene, int(DatasetReader(local_dataset).frames(scene).frame_index[0]))
    EpisodeSampler(uri, scene_ids=[scene]).episode(0)
    asked = s3_server.requests_since(start)
    assert asked and not [r.path for r in asked if any(f"/{other}/" in r.path for other in others)]
    assert not [r for r in asked if "list-type" in r.query or r.query.startswith("prefix")]
    start = len(s3_server.requests)
    EpisodeSampler(uri, scene_ids=[scene])
    assert not [r.path for r in s3_server.requests_since(start) if "/scenes/" in r.path or "/frames/" in r.path]
