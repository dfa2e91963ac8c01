"""Training frames on an ingested synthetic ScanNet dataset (native .sens, JPEG colour, zlib depth):
what is written, how episodes use it, and that a stale, missing or half-built set is never used."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from g3dlf_data.dataset.reader import DatasetReader, run_here
from g3dlf_data.scan.imaging import decode_color, decode_depth
from g3dlf_data.storage import PARQUET_OPENS, as_path
from g3dlf_data.training.episodes import EpisodeConfig, EpisodeSampler
from g3dlf_data.training.training_frames import (
    DIRECTORY,
    TrainingFrames,
    build_scene,
    build_training_frames,
    scene_paths,
    source_digest,
)
from g3dlf_data.training.vocab import build_vocab, save_vocab
from pipelines.ingest_driver import ingest
from tests.s3_fixtures import upload_tree
from tests.synthetic import ingested_scannet

MIN_SIDE = 60  # 320x240 colour -> 1/4 = 80x60; 160x120 depth -> 1/2 = 80x60
CONFIG = EpisodeConfig(color_min_side=MIN_SIDE, episodes_per_scene=3)


@pytest.fixture(scope="module")
def ingested(tmp_path_factory) -> Path:
    return ingested_scannet(
        tmp_path_factory.mktemp("training-frames"),
        out="dataset",
        vocab=True,
        scenes=2,
        frames=16,
        color_size=(320, 240),
        depth_size=(160, 120),
        val_scenes=0,
    )[1]


@pytest.fixture()
def dataset(ingested, tmp_path) -> Path:
    copy = tmp_path / "dataset"
    shutil.copytree(ingested, copy)
    return copy


def test_rows_hold_each_frame_at_the_episode_size(dataset):
    results = build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False)
    reader = DatasetReader(dataset)
    assert [(r.scene_id, r.status, r.frames) for r in results] == [(s, "built", 16) for s in reader.scene_ids()]
    scene_id = reader.scene_ids()[0]
    data_path, marker_path = scene_paths(dataset, scene_id)
    marker = json.loads(marker_path.read_text())
    assert (
        marker["sha256"] == hashlib.sha256(data_path.read_bytes()).hexdigest()
        and marker["bytes"] == data_path.stat().st_size
    )
    assert marker["source_frames_sha256"] == source_digest(reader, scene_id) and marker["color_min_side"] == MIN_SIDE
    parquet = pq.ParquetFile(data_path)
    assert parquet.metadata.num_row_groups == 16  # one frame per row group: a random draw reads only its frames
    table = parquet.read()
    assert table["frame_index"].to_pylist() == list(range(16))
    assert set(table["color_reduction"].to_pylist()) == {4} and set(table["depth_reduction"].to_pylist()) == {2}
    source = reader.read_frame_table(scene_id, [3], ("color", "depth"))
    row = table.slice(3, 1).to_pylist()[0]
    small = decode_color(row["color"])
    assert small.shape == (60, 80, 3) and (row["color_width"], row["color_height"]) == (80, 60)
    reference = decode_color(source["color"][0].as_py(), 4)
    assert np.abs(small.astype(int) - reference).mean() < 2.0  # JPEG quality 95 of the same reduced decode
    depth = decode_depth(row["depth"], "zlib_u16le", 80, 60)
    full = decode_depth(source["depth"][0].as_py(), "zlib_u16le", 160, 120)
    assert np.array_equal(depth, full[::2, ::2]) and depth.any()


def test_episodes_read_them_and_keep_everything_else_identical(dataset):
    build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False)
    fast = EpisodeSampler(dataset, CONFIG, seed=3)
    plain = EpisodeSampler(dataset, replace(CONFIG, training_frames=False), seed=3)
    for index in range(len(fast)):
        a, b = fast.episode(index), plain.episode(index)
        assert fast.training_frames.part(a.scene_id) is not None
        assert a.context.color.shape == b.context.color.shape == (len(b.context.frame_index), 60, 80, 3)
        assert np.abs(a.context.color.astype(int) - b.context.color).mean() < 2.0
        assert np.array_equal(a.context.depth_units, b.context.depth_units[:, ::2, ::2])
        k_small, k_full = a.context.depth_intrinsics[0], b.context.depth_intrinsics[0]
        assert (k_small.width, k_small.height) == (80, 60)
        # the same world point lands on pixel (i, j) of the small image and (2i, 2j) of the full one
        assert (k_small.fx, k_small.cx, k_small.cy) == (k_full.fx / 2, k_full.cx / 2, k_full.cy / 2)
        assert np.array_equal(a.target.depth_units, b.target.depth_units)  # the ray labels read full-resolution depth
        assert np.array_equal(a.rays.instance, b.rays.instance) and np.array_equal(a.bev.instance, b.bev.instance)
        assert (
            a.target.color.shape == b.target.color.shape
            and a.context.frame_index.tolist() == b.context.frame_index.tolist()
        )


def test_a_rerun_keeps_what_matches_and_rebuilds_the_rest(dataset):
    first = build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False)
    scene_id = first[0].scene_id
    data_path, marker_path = scene_paths(dataset, first[1].scene_id)
    marker_path.unlink()  # as if a build was killed after this scene's Parquet file and before its marker
    again = build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False)
    assert [r.status for r in again] == ["kept", "built"] and again[1].bytes == first[1].bytes
    other_size = build_scene(dataset, scene_id, color_min_side=30)
    assert other_size.status == "built"  # another colour size replaces the scene's set
    assert TrainingFrames(DatasetReader(dataset), MIN_SIDE).part(scene_id) is None
    assert TrainingFrames(DatasetReader(dataset), 30).part(scene_id) is not None


def test_a_scene_without_a_matching_marker_decodes_the_source(dataset):
    build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False)
    reader = DatasetReader(dataset)
    first, second = reader.scene_ids()
    _, marker_path = scene_paths(dataset, first)
    marker = json.loads(marker_path.read_text())
    marker_path.write_text(json.dumps({**marker, "source_frames_sha256": "0" * 64}))  # made from other frames
    scene_paths(dataset, second)[1].write_text("{not json")
    sampler = EpisodeSampler(dataset, CONFIG)
    for index in range(2):
        episode = sampler.episode(index)
        assert sampler.training_frames.part(episode.scene_id) is None
        assert episode.context.depth_units.shape[1:] == (120, 160)  # the source's own depth
    assert [r.status for r in build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False)] == [
        "built",
        "built",
    ]


def test_a_damaged_file_is_an_error_that_says_what_to_run(dataset):
    build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False)
    scene_id = DatasetReader(dataset).scene_ids()[0]
    data_path, _ = scene_paths(dataset, scene_id)
    table = pq.read_table(data_path)
    damaged = table.set_column(
        table.schema.get_field_index("color"), "color", [[b"\xff\xd8 not a jpeg" for _ in range(table.num_rows)]]
    )
    pq.write_table(damaged, data_path, row_group_size=1)
    with pytest.raises(
        Exception, match=rf"scene {scene_id}: frame \d+: colour payload does not decode as JPEG.*training-frames"
    ):
        EpisodeSampler(dataset, CONFIG).episode(0)


def test_bucket_dataset_gets_the_same_training_frames(dataset, s3_server, s3_bucket):
    build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False)
    local_files = {p.name: p.read_bytes() for p in (dataset / DIRECTORY).iterdir()}
    shutil.rmtree(dataset / DIRECTORY)
    uri = upload_tree(s3_server, dataset, f"{s3_bucket}/ds")
    results = build_training_frames(uri, color_min_side=MIN_SIDE, progress=False)
    assert [r.status for r in results] == ["built", "built"]
    assert {name: (as_path(uri) / DIRECTORY / name).read_bytes() for name in local_files} == local_files
    a, b = (
        EpisodeSampler(uri, CONFIG).episode(1),
        EpisodeSampler(dataset, replace(CONFIG, training_frames=False)).episode(1),
    )
    assert np.array_equal(a.context.depth_units, b.context.depth_units[:, ::2, ::2])


def test_png_depth_kept_at_full_size_is_read_back_as_stored(tmp_path):
    """HM3D stores 16-bit PNG depth; at a size needing no depth reduction the training copy is still a zlib stream."""
    from g3dlf_data.synth.hm3d import write_hm3d
    from pipelines.sources.hm3d import Options as HM3DOptions

    dataset = tmp_path / "hm3d"
    ingest(
        "hm3d",
        write_hm3d(tmp_path / "raw").root,
        dataset,
        HM3DOptions(views_per_scene=2, width=64, height=48),
        progress=False,
    )
    save_vocab(dataset, build_vocab(dataset))
    config = EpisodeConfig(color_min_side=32, episodes_per_scene=2)  # 64x48 colour -> 1/1 (24 < 32), depth 1/1
    build_training_frames(dataset, color_min_side=32, progress=False)
    fast, plain = EpisodeSampler(dataset, config), EpisodeSampler(dataset, replace(config, training_frames=False))
    for index in range(len(fast)):
        a, b = fast.episode(index), plain.episode(index)
        assert fast.training_frames.part(a.scene_id) is not None
        assert np.array_equal(a.context.depth_units, b.context.depth_units)  # r = 1: every pixel, as stored
        assert a.context.depth_intrinsics == b.context.depth_intrinsics
        assert np.array_equal(a.rays.instance, b.rays.instance)


def test_each_scene_task_reads_its_own_scene_only_and_writes_the_same_bytes(dataset, tmp_path):
    """A per-scene unit (a worker's or a Ray task's) gets a reader of its scene alone: the manifest entries all
    tasks carry add up to the manifest once (a fresh `DatasetReader` per scene read the whole manifest and
    scanned every scene's scenes part per scene: quadratic), and no task opens another scene's file."""
    calls: list[tuple] = []

    def recording(function, scene_calls):
        calls.extend(scene_calls)
        return run_here(function, scene_calls)

    reference = tmp_path / "reference"
    shutil.copytree(dataset, reference)
    build_training_frames(reference, color_min_side=MIN_SIDE, progress=False)
    PARQUET_OPENS.clear()
    results = build_training_frames(dataset, color_min_side=MIN_SIDE, progress=False, mapper=recording)
    reader = DatasetReader(dataset)
    assert [call[1] for call in calls] == [[s] for s in reader.scene_ids()] and len(results) == len(calls)
    assert sum(len(call[0].manifest["files"]) for call in calls) == len(reader.manifest["files"])
    assert all({f["scene_id"] for f in call[0].manifest["files"]} == set(call[1]) for call in calls)
    assert dict(PARQUET_OPENS) == {"file": 2 * len(calls)}  # a scene: its frames metadata, its footer
    for path in sorted((reference / DIRECTORY).iterdir()):
        assert (dataset / DIRECTORY / path.name).read_bytes() == path.read_bytes()
