"""`g3dlf-data vocab`, `training-frames` and `render-episode` on an ingested synthetic ScanNet release."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer
from PIL import Image
from typer.testing import CliRunner

from cli.episode_commands import register
from g3dlf_data.errors import DatasetError
from tests.synthetic import ingested_scannet

REPO = Path(__file__).resolve().parents[2]
runner = CliRunner()


def app() -> typer.Typer:
    application = typer.Typer()
    register(application)
    return application


@pytest.fixture(scope="module")
def scannet(tmp_path_factory) -> Path:
    return ingested_scannet(tmp_path_factory.mktemp("episode_cli"))[1]


def test_register_adds_the_commands():
    names = {c.name for c in app().registered_commands}
    assert names == {"vocab", "training-frames", "render-episode"}


def test_training_frames_builds_then_keeps(scannet, tmp_path):
    dataset = tmp_path / "ds"
    shutil.copytree(scannet, dataset)
    result = runner.invoke(app(), ["training-frames", str(dataset), "--min-side", "24", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert f"{dataset}/training_frames: 1 scene(s) built, 0 already up to date; 12 frames" in result.output
    marker = json.loads((dataset / "training_frames" / "scene0000_00.json").read_text())
    assert marker["color_min_side"] == 24 and marker["frames"] == 12
    result = runner.invoke(app(), ["training-frames", str(dataset), "--min-side", "24", "--no-progress"])
    assert "0 scene(s) built, 1 already up to date" in result.output
    result = runner.invoke(app(), ["training-frames", str(dataset), "--scene", "scene0000_07", "--no-progress"])
    assert isinstance(result.exception, DatasetError) and "unknown scene 'scene0000_07'" in str(result.exception)


def test_vocab_writes_the_file_and_reports_exclusions(scannet):
    result = runner.invoke(app(), ["vocab", str(scannet), "--min-count", "2"])
    assert result.exit_code == 0, result.output
    data = json.loads((scannet / "vocab.json").read_text())
    kept = [c["name"] for c in data["categories"]]
    assert data["min_count"] == 2 and kept == sorted(kept) and all(c["count"] >= 2 for c in data["categories"])
    assert f"wrote {scannet / 'vocab.json'}: {len(kept)} categories (min count 2" in result.output
    below = [e for e in data["excluded"] if e["reason"] == "below_min_count"]
    assert below and all(e["count"] == 1 for e in below)  # one room: most categories occur once
    assert f"excluded {len(below)} below_min_count: {below[0]['name']} (1)" in result.output
    result = runner.invoke(app(), ["vocab", str(scannet)])
    assert result.exit_code == 0 and json.loads((scannet / "vocab.json").read_text())["min_count"] == 1


def test_render_episode_writes_a_picture(scannet, tmp_path):
    assert runner.invoke(app(), ["vocab", str(scannet)]).exit_code == 0
    out = tmp_path / "ep.png"
    result = runner.invoke(
        app(),
        [
            "render-episode",
            str(scannet),
            "--scene",
            "scene0000_00",
            "--seed",
            "3",
            "--out",
            str(out),
            "--context-frames",
            "4",
        ],
    )
    assert result.exit_code == 0, result.output
    assert f"wrote {out}: scene scene0000_00, target frame" in result.output and "4 context view(s)" in result.output
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape[0] > 500 and image.shape[1] > 1000 and image.std() > 10
    again = tmp_path / "again.png"
    runner.invoke(
        app(),
        [
            "render-episode",
            str(scannet),
            "--scene",
            "scene0000_00",
            "--seed",
            "3",
            "--out",
            str(again),
            "--context-frames",
            "4",
        ],
    )
    assert again.read_bytes() == out.read_bytes()  # same seed, same episode, same picture


def test_render_episode_errors_name_the_problem(scannet, tmp_path):
    result = runner.invoke(
        app(), ["render-episode", str(scannet), "--scene", "scene0000_01", "--out", str(tmp_path / "x.png")]
    )
    assert isinstance(result.exception, DatasetError) and "unknown scene 'scene0000_01'" in str(result.exception)
    (scannet / "vocab.json").unlink()
    result = runner.invoke(
        app(), ["render-episode", str(scannet), "--scene", "scene0000_00", "--out", str(tmp_path / "x.png")]
    )
    assert isinstance(result.exception, DatasetError)
    assert "vocab.json: no vocabulary; run `g3dlf-data vocab" in str(result.exception)
    assert not (tmp_path / "x.png").exists()


def test_importing_the_commands_stays_light():
    code = (
        "import sys, cli.episode_commands; "
        "print(sorted(m for m in ('numpy', 'torch', 'cv2', 'pyarrow') if m in sys.modules))"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "[]"
