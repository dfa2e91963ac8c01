"""The ingest driver on synthetic ScanNet releases written in the native format."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest

from g3dlf_data.dataset.manifest import MANIFEST
from g3dlf_data.dataset.report import SceneReport
from g3dlf_data.dataset.validate import validate_dataset
from g3dlf_data.errors import DatasetError
from g3dlf_data.regions.queries import RegionQueries
from g3dlf_data.storage import PARQUET_OPENS
from g3dlf_data.synth.scannet import write_scannet_release
from pipelines.annotations.join import LanguageInputs, load_language
from pipelines.ingest_driver import dry_run, ingest, options_fingerprint
from pipelines.sources import scan_source
from pipelines.sources.scannet import Options

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return write_scannet_release(
        tmp_path_factory.mktemp("raw"), scenes=3, frames=12, color_size=(96, 72), depth_size=(64, 48), seed=3
    )


def language(release) -> LanguageInputs:
    return LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent)


def shard_bytes(dataset: Path) -> dict[str, bytes]:
    return {
        p.relative_to(dataset).as_posix(): p.read_bytes()
        for p in sorted(dataset.rglob("*.parquet")) + [dataset / MANIFEST]
    }


def test_ingest_joins_language_and_reports(release, tmp_path):
    out = tmp_path / "ds"
    report = ingest("scannet", release.root, out, language=language(release), workers=2, progress=False)
    assert sorted(report.scenes_written) == [s.scene_id for s in release.scenes]
    assert report.totals()["flagged frame invalid_pose"] == 3
    assert validate_dataset(out).ok
    saved = json.loads((out / "reports" / "ingest-scannet.json").read_text())
    assert saved["totals"] == report.totals()
    scene = release.scenes[0]
    with RegionQueries(out) as q:
        obj = scene.objects[-1]
        hit = q.in_box(scene.scene_id, obj.aabb[0], obj.aabb[1])
        found = {h.instance_id: h for h in hit.instances}
        assert obj.object_id in found and found[obj.object_id].raw_category == obj.label
        sources = {d["source"] for d in found[obj.object_id].descriptions}
        assert "scanrefer" in sources and any(s.startswith("sceneverse/") for s in sources)
        assert any(d["granularity"] == "scene_caption" for d in hit.scene_descriptions)


def test_frame_skip_and_split_selection(release, tmp_path):
    out = tmp_path / "ds"
    report = ingest("scannet", release.root, out, Options(frame_skip=4), split="val", progress=False)
    val = [s.scene_id for s in release.scenes if s.split == "val"]
    assert report.scenes_written == val
    with RegionQueries(out) as q:
        frames = q.con.execute("SELECT frame_index FROM frames ORDER BY frame_index").fetchall()
    assert [f[0] for f in frames] == [0, 4, 8]


def test_unknown_scenes_and_objects_in_annotations_are_reported(release, tmp_path):
    refs = json.loads(release.scanrefer_file.read_text())
    bad = dict(refs[0], scene_id="scene0999_00")
    wrong_object = dict(refs[0], object_id="77", ann_id="9")
    path = tmp_path / "ScanRefer_filtered.json"
    path.write_text(json.dumps(refs + [bad, wrong_object]))
    report = ingest("scannet", release.root, tmp_path / "ds", language=LanguageInputs(path), progress=False)
    entries = {(e.scene_id, e.reason): e for e in report.entries if e.item == "annotation"}
    assert entries[("scene0999_00", "unknown_scene")].count == 1
    assert entries[(refs[0]["scene_id"], "unknown_object")].count == 1
    assert validate_dataset(tmp_path / "ds").ok


def test_malformed_annotation_json_fails_before_writing(release, tmp_path):
    path = tmp_path / "ScanRefer_filtered.json"
    path.write_text('[{"scene_id": "scene0000_00",\n "object_id": }]')
    with pytest.raises(Exception, match=r"ScanRefer_filtered\.json.*line 2"):
        ingest("scannet", release.root, tmp_path / "ds", language=LanguageInputs(path), progress=False)
    assert not (tmp_path / "ds" / MANIFEST).exists()


def test_broken_scene_fails_alone_and_keeps_others(release, tmp_path):
    import shutil

    root = tmp_path / "raw"
    shutil.copytree(release.root, root)
    victim = release.scenes[1].scene_id
    sens = root / "scans" / victim / f"{victim}.sens"
    sens.write_bytes(sens.read_bytes()[: sens.stat().st_size // 2])
    report = ingest("scannet", root, tmp_path / "ds", progress=False)
    assert list(report.scenes_failed) == [victim]
    assert f"{victim}.sens" in report.scenes_failed[victim] and "re-download" in report.scenes_failed[victim]
    assert len(report.scenes_written) == 2
    assert validate_dataset(tmp_path / "ds").ok
    assert not (tmp_path / "ds" / "frames" / victim).exists()


def test_scene_without_sceneverse_scan_is_ingested_and_flagged(release, tmp_path):
    import shutil

    sceneverse = tmp_path / "SceneVerse"
    shutil.copytree(release.sceneverse_root.parent, sceneverse)
    victim = release.scenes[0].scene_id
    missing = sceneverse / "ScanNet" / "scan_data" / "pcd_with_global_alignment" / f"{victim}.pth"
    missing.unlink()
    report = ingest(
        "scannet",
        release.root,
        tmp_path / "ds",
        language=LanguageInputs(release.scanrefer_file, sceneverse),
        progress=False,
    )
    assert sorted(report.scenes_written) == [s.scene_id for s in release.scenes] and not report.scenes_failed
    flagged = [e for e in report.entries if e.reason == "no_sceneverse_scan"]
    assert [e.scene_id for e in flagged] == [victim]
    assert validate_dataset(tmp_path / "ds").ok


def test_rerun_resumes_and_settings_change_rewrites(release, tmp_path):
    out = tmp_path / "ds"
    ingest("scannet", release.root, out, progress=False)
    first = shard_bytes(out)
    again = ingest("scannet", release.root, out, progress=False)
    assert again.scenes_written == [] and len(again.scenes_resumed) == 3
    assert again.totals()["flagged frame invalid_pose"] == 3  # resumed scenes keep their report entries
    assert shard_bytes(out) == first
    changed = ingest("scannet", release.root, out, Options(frame_skip=2), progress=False)
    assert len(changed.scenes_written) == 3


def test_killed_ingest_then_rerun_equals_uninterrupted(release, tmp_path):
    reference = tmp_path / "reference"
    ingest("scannet", release.root, reference, language=language(release), progress=False)
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "cli.data",
        "ingest",
        "scannet",
        str(release.root),
        "--out",
        str(out),
        "--scanrefer",
        str(release.scanrefer_file),
        "--sceneverse",
        str(release.sceneverse_root.parent),
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if len(list((out / "_complete").glob("*.json"))) >= 1:
            break
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(list((out / "_complete").glob("*.json"))) < 3, "the kill should land before the last scene completes"
    assert not (out / MANIFEST).exists()  # the manifest is only written at the end of a run
    rerun = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert "already complete (resumed)" in rerun.stdout
    assert shard_bytes(out) == shard_bytes(reference)
    assert not list(out.rglob("*.partial"))
    assert validate_dataset(out).ok


def test_dry_run_lists_raw_files_and_writes_nothing(release, tmp_path):
    plans = dry_run("scannet", release.root, Options(frame_skip=10))
    assert [p.scene_id for p in plans] == [s.scene_id for s in release.scenes]
    names = {Path(f).name for f, _ in plans[0].files}
    sid = plans[0].scene_id
    assert {
        f"{sid}.sens",
        f"{sid}.txt",
        f"{sid}_vh_clean_2.ply",
        f"{sid}.aggregation.json",
        f"{sid}_vh_clean_2.0.010000.segs.json",
        "scannetv2-labels.combined.tsv",
    } <= names
    every_frame = dry_run("scannet", release.root, Options(frame_skip=1))[0].estimated_output_bytes
    sens_size = (release.scans_dir / sid / f"{sid}.sens").stat().st_size
    assert every_frame - plans[0].estimated_output_bytes == pytest.approx(sens_size * 0.9, rel=0.02)
    assert not any(p.name == MANIFEST for p in release.root.rglob("*"))
    with pytest.raises(DatasetError, match="near: scene0000_00"):
        dry_run("scannet", release.root, Options(), scenes=["scene0000_0"])


def test_referit3d_files_are_part_of_the_language_fingerprint(release):
    plain = language(release)
    with_nr3d = LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent, (release.referit3d_files[0],))
    assert "referit3d" not in plain.identity()  # datasets ingested without ReferIt3D keep their fingerprint
    assert with_nr3d.identity()["referit3d"] == [["nr3d.csv", release.referit3d_files[0].stat().st_size]]
    assert options_fingerprint("scannet", Options(), plain) != options_fingerprint("scannet", Options(), with_nr3d)


def test_referit3d_annotates_scannet_only(release, tmp_path):
    with pytest.raises(DatasetError, match="--referit3d .* annotates ScanNet scenes only"):
        load_language(
            scan_source("hm3d"), LanguageInputs(referit3d=release.referit3d_files), tmp_path, None, SceneReport("")
        )


def test_a_dataset_of_the_old_8_frame_layout_is_rewritten_not_mixed(release):
    plain = language(release)
    legacy = hashlib.sha256(
        json.dumps(
            {"source": "scannet", "options": asdict(Options()), "language": plain.identity()},
            sort_keys=True,
            default=str,
        ).encode()
    ).hexdigest()[:16]
    assert (
        options_fingerprint("scannet", Options(), plain, frames_per_row_group=8) == legacy
    )  # old datasets still resume at 8
    assert options_fingerprint("scannet", Options(), plain) != legacy  # the 1-frame default rewrites their scenes


_OPENED: list[str] | None = None  # files Python opened while a test records them (audit hook below)


def _record_opens(event: str, args: tuple) -> None:
    if event == "open" and _OPENED is not None and isinstance(args[0], (str, os.PathLike)):
        _OPENED.append(os.fspath(args[0]))


sys.addaudithook(_record_opens)


def test_noop_rerun_reads_no_annotation_and_no_shard_and_rewrites_nothing(release, tmp_path, monkeypatch):
    """A rerun with nothing left to do opens no annotation file (the file-level report entries come from the
    local cache of the last parse), no Parquet shard (the catalog is not rebuilt) and rewrites neither the
    manifest nor the catalog; its report has the first run's entries."""
    global _OPENED
    monkeypatch.setenv("G3DLF_DATA_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "ds"
    ingest("scannet", release.root, out, language=language(release), progress=False)
    report = json.loads((out / "reports" / "ingest-scannet.json").read_text())
    written = {name: (out / name).stat().st_mtime_ns for name in (MANIFEST, "catalog.duckdb")}
    PARQUET_OPENS.clear()
    _OPENED = []
    try:
        again = ingest("scannet", release.root, out, language=language(release), progress=False)
        opened = _OPENED
    finally:
        _OPENED = None
    assert again.scenes_written == [] and len(again.scenes_resumed) == 3
    annotations = [str(p) for p in Path(release.root).rglob("*") if "ScanRefer" in str(p) or "SceneVerse" in str(p)]
    assert not set(opened) & set(annotations) and not PARQUET_OPENS
    assert {name: (out / name).stat().st_mtime_ns for name in written} == written
    rerun = json.loads((out / "reports" / "ingest-scannet.json").read_text())
    assert rerun["entries"] == report["entries"] and rerun["scenes_resumed"] == report["scenes_written"]
