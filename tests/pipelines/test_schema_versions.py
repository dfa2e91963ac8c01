"""Datasets written with an older schema version: refused with one line by readers, rewritten by a re-ingest."""

from __future__ import annotations

import json

import pytest

import schemas
from g3dlf_data.dataset.manifest import MANIFEST, load_manifest
from g3dlf_data.errors import DatasetError
from g3dlf_data.synth.scannet import write_scannet_release
from pipelines.ingest_driver import ingest


@pytest.fixture()
def dataset(tmp_path):
    release = write_scannet_release(
        tmp_path / "raw", scenes=2, frames=4, color_size=(48, 36), depth_size=(32, 24), val_scenes=0
    )
    ingest("scannet", release.root, tmp_path / "ds", progress=False)
    return release, tmp_path / "ds"


def _make_v1(marker_path):
    marker = json.loads(marker_path.read_text())
    marker["schema_version"] = 1
    marker_path.write_text(json.dumps(marker))


def test_an_older_manifest_is_refused_with_what_changed(dataset):
    _, out = dataset
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["schema_version"] = 1
    (out / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DatasetError) as err:
        load_manifest(out)
    message = str(err.value)
    assert "\n" not in message and "schema version 1, older than" in message
    assert "relation, relation_type and distractor_instance_ids" in message and "re-ingest" in message
    assert schemas.SCHEMA_VERSION == 2


def test_reingest_rewrites_older_scenes_and_refuses_to_leave_one_behind(dataset):
    release, out = dataset
    first, second = (s.scene_id for s in release.scenes)
    _make_v1(out / "_complete" / f"{first}.json")

    with pytest.raises(DatasetError, match=f"1 scene\\(s\\) such as {first}: schema version 1"):
        ingest("scannet", release.root, out, scenes=[second], progress=False)

    report = ingest("scannet", release.root, out, progress=False)
    assert report.scenes_written == [first] and report.scenes_resumed == [second]
    assert load_manifest(out)["schema_version"] == 2
