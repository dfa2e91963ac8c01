import json
import shutil

import duckdb
import pytest

from g3dlf_data.dataset.catalog import CATALOG, build_catalog, open_catalog
from g3dlf_data.dataset.manifest import MANIFEST
from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.dataset.usable_frames import USABLE_FRAMES_VERSION, usable_frames
from g3dlf_data.dataset.validate import dataset_info, validate_dataset
from g3dlf_data.errors import DatasetError


def test_catalog_indexes_tables_and_views(tiny_dataset):
    con = open_catalog(tiny_dataset)
    assert con.execute("SELECT count(*) FROM scenes").fetchone()[0] == 2
    assert con.execute("SELECT count(*) FROM frames WHERE scene_id = ?", ["scene0001_00"]).fetchone()[0] == 3
    row = con.execute(
        "SELECT category, point_count, xmin, xmax FROM instances WHERE scene_id = ? AND instance_id = ?",
        ["scene0000_00", 7],
    ).fetchone()
    assert row[0] == "table" and row[1] == 21 * 21 * 17 and row[2] == pytest.approx(-3.0)
    groups = con.execute(
        "SELECT file, row_group, frame_min, frame_max FROM frame_row_groups WHERE scene_id = ?", ["scene0000_00"]
    ).fetchall()
    assert groups == [
        ("frames/scene0000_00/part-000.parquet", i, frame, frame) for i, frame in enumerate((0, 10, 20))
    ]  # 1 a group
    con.close()


def test_catalog_keeps_each_scenes_usable_frames(tiny_dataset):
    """``usable_frames`` holds, for every scene, what `usable_frames` gives on its frames table, and ``meta``
    says which version of that rule made it."""
    con = open_catalog(tiny_dataset)
    stored = dict(con.execute("SELECT scene_id, frame_indices FROM usable_frames").fetchall())
    version = con.execute("SELECT value FROM meta WHERE key = 'usable_frames_version'").fetchall()[0][0]
    con.close()
    reader = DatasetReader(tiny_dataset)
    assert sorted(stored) == reader.scene_ids() and version == str(USABLE_FRAMES_VERSION)
    for scene_id, indices in stored.items():
        assert indices == usable_frames(reader.frames(scene_id).table).tolist() and len(indices) >= 2


def test_rebuild_from_shards_alone_and_moved_dataset(tiny_dataset, tmp_path):
    (tiny_dataset / CATALOG).unlink()
    (tiny_dataset / MANIFEST).unlink()
    build_catalog(tiny_dataset)
    moved = tmp_path / "moved"
    shutil.copytree(tiny_dataset, moved)
    shutil.rmtree(tiny_dataset)
    con = open_catalog(moved)  # views resolve relative to the dataset, wherever it lives
    assert con.execute("SELECT count(*) FROM points").fetchone()[0] > 0
    con.close()


def test_stale_catalog_is_detected(tiny_dataset):
    manifest = json.loads((tiny_dataset / MANIFEST).read_text())
    manifest["files"] = manifest["files"][:-1]
    (tiny_dataset / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="catalog rebuild"):
        open_catalog(tiny_dataset)


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="not a g3dlf-data dataset"):
        open_catalog(tmp_path)


def test_validate_passes_then_catches_corruption(tiny_dataset):
    result = validate_dataset(tiny_dataset)
    assert result.ok, result.problems
    assert result.checked["instances"] == 6 and result.checked["descriptions"] == 8
    victim = tiny_dataset / "points" / "scene0001_00" / "part-000.parquet"
    data = bytearray(victim.read_bytes())
    data[100] ^= 0xFF
    victim.write_bytes(bytes(data))
    result = validate_dataset(tiny_dataset)
    assert not result.ok and any("sha256" in p and "scene0001_00" in p for p in result.problems)


def test_validate_checks_referential_integrity(tiny_dataset):
    con = duckdb.connect(str(tiny_dataset / CATALOG))
    con.execute(
        "UPDATE descriptions SET instance_id = 99 WHERE description_id = 'scanrefer:a' AND scene_id = 'scene0000_00'"
    )
    con.execute("DELETE FROM instances WHERE scene_id = 'scene0001_00' AND instance_id = 5")
    con.close()
    problems = " | ".join(validate_dataset(tiny_dataset, checksums=False).problems)
    assert "1 descriptions naming an unknown instance (e.g. scene0000_00:scanrefer:a)" in problems
    assert "points naming an unknown instance (e.g. scene0001_00:5)" in problems
    assert "descriptions naming an unknown anchor" in problems


def test_info_counts(tiny_dataset):
    info = dataset_info(tiny_dataset)
    assert info["sources"]["scannet"] == {
        "scenes": 2,
        "frames": 6,
        "valid_frames": 4,
        "points": info["sources"]["scannet"]["points"],
        "instances": 6,
        "descriptions": 8,
    }
    assert {d["granularity"] for d in info["descriptions"]} == {"referral", "object_caption", "scene_caption"}
