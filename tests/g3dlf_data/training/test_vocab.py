"""The object vocabulary: normalisation, counts over sources, stable ids, exclusions, storage and errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from g3dlf_data.dataset.catalog import build_catalog
from g3dlf_data.dataset.shards import write_scene
from g3dlf_data.errors import DatasetError
from g3dlf_data.scan.scene import Instance, PointCloud, Scene
from g3dlf_data.training.vocab import VOCAB_FILE, build_vocab, load_vocab, normalise_category, save_vocab


def scene_with(scene_id: str, source: str, categories: list[str]) -> Scene:
    """One point per instance; the instance ids are 0..n-1 and ``categories`` their names."""
    n = len(categories)
    points = PointCloud(
        np.arange(3 * n, dtype=np.float32).reshape(n, 3),
        np.zeros((n, 3), np.uint8),
        np.arange(n, dtype=np.int32),
        np.zeros(n, np.int16),
    )
    instances = [Instance(i, name, name) for i, name in enumerate(categories)]
    return Scene(scene_id, source, "train", lambda: iter(()), points, instances, [], {"raw_to_world": np.eye(4)})


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("vocab") / "dataset"
    write_scene(
        out, scene_with("scene0000_00", "scannet", ["Office_Chair", "office chair ", "table", "lamp", "table"]), []
    )
    write_scene(out, scene_with("scene_00000", "structured3d", ["table", "unknown", "window"]), [])
    write_scene(
        out, scene_with("00800-abcdefghijk", "hm3d", ["office  chair", "Table", "potted\tplant", "Unknown", "  "]), []
    )
    build_catalog(out)
    return out


def test_normalise_category():
    assert normalise_category("  Office_Chair ") == "office chair"
    assert normalise_category("potted\t  plant") == "potted plant"
    assert normalise_category("TV__stand") == "tv stand"
    assert normalise_category("   ") == ""


def test_counts_ids_sources_and_spellings(mixed):
    vocab = build_vocab(mixed)
    assert vocab.names == ["lamp", "office chair", "potted plant", "table", "window"]  # sorted -> ids 0..4
    by_name = {c.name: c for c in vocab.categories}
    assert [c.id for c in vocab.categories] == [0, 1, 2, 3, 4]
    assert by_name["office chair"].count == 3 and by_name["office chair"].sources == {"hm3d": 1, "scannet": 2}
    assert by_name["office chair"].spellings == ["Office_Chair", "office  chair", "office chair "]
    assert by_name["table"].count == 4 and by_name["table"].sources == {"hm3d": 1, "scannet": 2, "structured3d": 1}
    excluded = {(e.name, e.reason, e.count) for e in vocab.excluded}
    assert excluded == {("unknown", "placeholder", 2), ("", "empty", 1)}
    assert vocab.index("OFFICE_chair") == 1 and vocab.index("sofa") is None
    assert vocab.indices(["table", "sofa", "Lamp"]).tolist() == [3, -1, 0]


def test_min_count_excludes_and_reports(mixed):
    vocab = build_vocab(mixed, min_count=2)
    assert vocab.names == ["office chair", "table"] and [c.id for c in vocab.categories] == [0, 1]
    below = sorted((e.name, e.count) for e in vocab.excluded if e.reason == "below_min_count")
    assert below == [("lamp", 1), ("potted plant", 1), ("window", 1)]
    assert vocab.min_count == 2


def test_saved_file_and_rebuild_gives_the_same_ids(mixed):
    path = save_vocab(mixed, build_vocab(mixed, min_count=1))
    assert path == mixed / VOCAB_FILE and not list(mixed.glob(".*.partial"))
    data = json.loads(path.read_text())
    assert data["format"] == "g3dlf-vocab" and data["min_count"] == 1 and data["num_categories"] == 5
    assert data["name_column"] == "instances.category" and "sorted" in data["id_rule"]
    assert data["categories"][3] == {
        "id": 3,
        "name": "table",
        "count": 4,
        "sources": {"hm3d": 1, "scannet": 2, "structured3d": 1},
        "spellings": ["Table", "table"],
    }
    assert len(data["dataset_manifest_sha256"]) == 64
    first = path.read_bytes()
    save_vocab(mixed, build_vocab(mixed, min_count=1))
    assert path.read_bytes() == first
    loaded = load_vocab(mixed)
    assert loaded.names == build_vocab(mixed).names and loaded.index("Potted Plant") == 2
    assert [e.reason for e in loaded.excluded] == [e.reason for e in build_vocab(mixed).excluded]


def test_missing_vocabulary(tmp_path):
    with pytest.raises(DatasetError, match=r"vocab\.json: no vocabulary; run `g3dlf-data vocab ") as err:
        load_vocab(tmp_path)
    assert str(tmp_path / VOCAB_FILE) in str(err.value)


def test_unreadable_vocabulary_names_the_file(tmp_path):
    path = tmp_path / VOCAB_FILE
    path.write_text("{not json")
    with pytest.raises(
        DatasetError, match=r"vocab\.json: vocabulary is not valid JSON .*run `g3dlf-data vocab .*` to rewrite it"
    ):
        load_vocab(tmp_path)
    path.write_text(json.dumps({"format": "something-else", "version": 1}))
    with pytest.raises(DatasetError, match=r"vocab\.json: not a g3dlf-vocab v1 file \(found \('something-else', 1\)\)"):
        load_vocab(tmp_path)
    path.write_text(
        json.dumps({"format": "g3dlf-vocab", "version": 1, "min_count": 1, "categories": [{"id": 0}], "excluded": []})
    )
    with pytest.raises(DatasetError, match=r"vocab\.json: vocabulary entry is malformed"):
        load_vocab(tmp_path)


def test_bad_min_count(mixed):
    with pytest.raises(DatasetError, match="--min-count must be at least 1, got 0"):
        build_vocab(mixed, min_count=0)
