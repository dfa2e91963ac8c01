"""Datasets on SeaweedFS, a production object store (Go, every request's SigV4 signature checked), against the
same input on local disk: what the moto tests show (test_remote_datasets.py) holds on a real store too."""

from __future__ import annotations

import json

import pytest

from g3dlf_data.dataset.manifest import MANIFEST
from g3dlf_data.dataset.validate import validate_dataset
from g3dlf_data.regions.queries import RegionQueries
from g3dlf_data.storage import StorageError, as_path
from g3dlf_data.training.episodes import EpisodeSampler
from g3dlf_data.training.loader import episode_to_dict
from pipelines.ingest_driver import ingest
from tests.g3dlf_data.test_remote_datasets import local_dataset, same_values  # noqa: F401
from tests.pipelines.test_ingest_driver import language, release, shard_bytes  # noqa: F401  (release: the same synthetic input)
from tests.s3_fixtures import SeaweedFS


@pytest.fixture()
def weed(seaweedfs: SeaweedFS, monkeypatch, tmp_path) -> SeaweedFS:
    """The AWS variables point at the module's SeaweedFS (and nothing of this machine's AWS config is read)."""
    for name, value in seaweedfs.env().items():
        monkeypatch.setenv(name, value)
    for name in ("AWS_ENDPOINT_URL_S3", "AWS_PROFILE", "AWS_REQUEST_CHECKSUM_CALCULATION"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "no-aws-config"))
    monkeypatch.setenv("G3DLF_DATA_CACHE", str(tmp_path / "g3dlf-cache"))
    return seaweedfs


def stored_parts(weed: SeaweedFS, prefix: str) -> dict[str, bytes]:
    client = weed.client()
    pages = client.get_paginator("list_objects_v2").paginate(Bucket=weed.bucket, Prefix=prefix + "/")
    keys = sorted(o["Key"] for page in pages for o in page.get("Contents", []))
    return {
        k.removeprefix(prefix + "/"): client.get_object(Bucket=weed.bucket, Key=k)["Body"].read()
        for k in keys
        if k.endswith(".parquet") or k.endswith("/" + MANIFEST)
    }


def test_dataset_on_seaweedfs_is_byte_identical_and_reads_the_same(release, local_dataset, weed):
    out = f"s3://{weed.bucket}/ds"
    report = ingest("scannet", release.root, out, language=language(release), progress=False)
    assert sorted(report.scenes_written) == [s.scene_id for s in release.scenes] and not report.scenes_failed
    assert stored_parts(weed, "ds") == shard_bytes(local_dataset)  # same bytes part for part, same manifest

    checked = validate_dataset(out)
    assert checked.ok, checked.problems
    assert checked.checked == validate_dataset(local_dataset).checked

    scene = release.scenes[0]
    obj = scene.objects[0]
    with RegionQueries(out) as remote, RegionQueries(local_dataset) as local:
        assert (
            remote.in_box(scene.scene_id, obj.aabb[0], obj.aabb[1]).to_json()
            == local.in_box(scene.scene_id, obj.aabb[0], obj.aabb[1]).to_json()
        )
    as_path(f"{out}/vocab.json").write_bytes((local_dataset / "vocab.json").read_bytes())
    remote_episodes, local_episodes = EpisodeSampler(out), EpisodeSampler(local_dataset)
    for index in (0, 2):
        assert same_values(
            episode_to_dict(remote_episodes.episode(index)), episode_to_dict(local_episodes.episode(index))
        )

    rerun = ingest("scannet", release.root, out, language=language(release), progress=False)
    assert sorted(rerun.scenes_resumed) == sorted(report.scenes_written) and not rerun.scenes_written
    assert json.loads(as_path(f"{out}/{MANIFEST}").read_bytes()) == json.loads((local_dataset / MANIFEST).read_bytes())


def test_a_wrong_secret_key_is_refused_by_the_store_with_a_clear_error(weed, monkeypatch):
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "not-the-secret")
    uri = f"s3://{weed.bucket}/ds/{MANIFEST}"
    with pytest.raises(StorageError, match=rf"^{uri}: access denied \(wrong or missing credentials") as err:
        as_path(uri).read_bytes()
    assert "\n" not in str(err.value)
