"""`g3dlf-data export-reference`: arguments, output, and clear refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from cli.export_commands import register
from g3dlf_data.errors import DatasetError
from g3dlf_data.synth.scannet import write_scannet_release
from pipelines.ingest_driver import LanguageInputs, ingest

runner = CliRunner()


@pytest.fixture(scope="module")
def app():
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        """Stand-in for the g3dlf-data app."""

    register(app)
    return app


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli_export")
    release = write_scannet_release(
        tmp / "raw", scenes=1, frames=6, color_size=(96, 72), depth_size=(64, 48), invalid_pose_frames=[5]
    )
    ingest("scannet", release.root, tmp / "ds", language=LanguageInputs(release.scanrefer_file), progress=False)
    return tmp / "ds", release


def test_export_writes_the_layout_and_a_summary(app, dataset, tmp_path):
    ds, release = dataset
    out = tmp_path / "out"
    result = runner.invoke(
        app, ["export-reference", str(ds), str(out), "--every", "2", "--size", "32x24", "--no-progress"]
    )
    assert result.exit_code == 0, result.output
    assert "1 scene(s) exported (3 frames)" in result.output and "scene0000_00 (scannet): 3 frames" in result.output
    frames = out / "ScanNet" / "scannet_train_images" / "frames_square" / "scene0000_00"
    assert sorted(p.name for p in (frames / "pose").iterdir()) == ["0.txt", "2.txt", "4.txt"]
    intrinsic = np.loadtxt(frames / "intrinsic_depth.txt")
    assert intrinsic[0, 0] == pytest.approx(
        release.scenes[0].depth_intrinsics.fx, abs=1e-5
    )  # twice the 32-px frames' fx
    assert list(json.loads((out / "ScanNet" / "scannet_align_matrix.json").read_text())) == ["scene0000_00"]


def test_scene_option_and_overwrite(app, dataset, tmp_path):
    ds, _ = dataset
    out = tmp_path / "out"
    args = ["export-reference", str(ds), str(out), "--scene", "scene0000_00", "--size", "32x24", "--no-progress"]
    assert runner.invoke(app, args + ["--every", "2"]).exit_code == 0
    refused = runner.invoke(app, args + ["--every", "4"])
    assert isinstance(refused.exception, DatasetError) and "--overwrite" in str(refused.exception)
    replaced = runner.invoke(app, args + ["--every", "4", "--overwrite"])
    assert replaced.exit_code == 0, replaced.output
    poses = out / "ScanNet" / "scannet_train_images" / "frames_square" / "scene0000_00" / "pose"
    assert sorted(p.name for p in poses.iterdir()) == ["0.txt", "4.txt"]


def test_unknown_scene_is_refused_with_near_matches(app, dataset, tmp_path):
    ds, _ = dataset
    result = runner.invoke(
        app, ["export-reference", str(ds), str(tmp_path / "out"), "--scene", "scene0000_01", "--no-progress"]
    )
    assert isinstance(result.exception, DatasetError)
    assert "unknown scene 'scene0000_01'" in str(result.exception) and "near matches: scene0000_00" in str(
        result.exception
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("size", ["320", "axb", "0x240"])
def test_bad_size_is_a_usage_error(app, dataset, tmp_path, size):
    ds, _ = dataset
    result = runner.invoke(app, ["export-reference", str(ds), str(tmp_path / "out"), "--size", size])
    assert result.exit_code == 2 and ("WIDTHxHEIGHT" in result.output or "must be positive" in result.output)
    assert not (tmp_path / "out").exists()


def test_missing_dataset_folder_is_a_usage_error(app, tmp_path):
    result = runner.invoke(app, ["export-reference", str(tmp_path / "nope"), str(tmp_path / "out")])
    assert result.exit_code == 2 and "Invalid value for 'dataset'" in result.output
