"""`g3dlf-data view` on an ingested synthetic ScanNet release: the recording read back with Rerun's own reader."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from cli.view_commands import register
from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.errors import DatasetError, G3dlfError
from g3dlf_data.synth.scannet import write_scannet_release
from pipelines.ingest_driver import LanguageInputs, ingest

rr = pytest.importorskip("rerun")
REPO = Path(__file__).resolve().parents[2]
runner = CliRunner()


def app() -> typer.Typer:
    application = typer.Typer()
    register(application)
    application.command("unused")(lambda: None)  # two commands, so Typer keeps the command name
    return application


@pytest.fixture(scope="module")
def scannet(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("view_cli")
    release = write_scannet_release(tmp / "raw", scenes=1, frames=10, color_size=(96, 72), depth_size=(64, 48))
    ingest("scannet", release.root, tmp / "ds", language=LanguageInputs(release.scanrefer_file), progress=False)
    return tmp / "ds"


def entity_rows(path: Path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_view_writes_a_recording_with_a_view_query(scannet, tmp_path):
    frames = DatasetReader(scannet).frames("scene0000_00")
    usable = frames.frame_index[frames.pose_valid]
    out = tmp_path / "scene.rrd"
    result = runner.invoke(
        app(),
        [
            "view",
            str(scannet),
            "--scene",
            "scene0000_00",
            "--frames",
            "4",
            "--frame",
            str(usable[1]),
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    shown = -(-len(usable) // 4)
    assert (
        f"wrote {out}: scene scene0000_00" in result.output and f"{shown} camera frame(s) with images" in result.output
    )
    assert "query:" in result.output and f"open it with: rerun {out}" in result.output
    rows = entity_rows(out)
    assert rows["/world/camera"] == shown and rows["/world/depth"] == shown
    assert rows["/world/query/camera"] == 1 and rows["/world/query/instances"] == 1 and rows["/query"] == 1
    assert "/world/episode/bev" not in rows  # no --episode-seed
    for chunk in rr.chunk.RrdReader(out).stream():
        if chunk.entity_path == "/world/query/camera":
            [[translation]] = chunk.to_record_batch().column("Transform3D:translation").to_pylist()
            np.testing.assert_allclose(
                translation, frames.camera_to_world[frames.row(int(usable[1]))][:3, 3], atol=1e-6
            )


def test_view_errors(scannet, tmp_path, monkeypatch):
    out = tmp_path / "x.rrd"
    result = runner.invoke(
        app(),
        [
            "view",
            str(scannet),
            "--scene",
            "scene0000_00",
            "--point",
            "0",
            "0",
            "0",
            "--bev",
            "1",
            "1",
            "--out",
            str(out),
        ],
    )
    plain = " ".join(result.output.replace("│", " ").split())  # Typer draws the message in a box, wrapped
    assert result.exit_code == 2 and "give at most one of --point, --box, --frame, --bev (got --point, --bev)" in plain
    result = runner.invoke(app(), ["view", str(scannet), "--scene", "scene0000_0", "--out", str(out)])
    assert isinstance(result.exception, DatasetError) and "near matches: scene0000_00" in str(result.exception)
    result = runner.invoke(
        app(), ["view", str(scannet), "--scene", "scene0000_00", "--episode-seed", "0", "--out", str(out)]
    )
    assert isinstance(result.exception, DatasetError) and "run `g3dlf-data vocab" in str(result.exception)
    assert not out.exists()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = runner.invoke(
        app(), ["view", str(scannet), "--scene", "scene0000_00", "--out", str(out), "--spawn", "--no-progress"]
    )
    if sys.platform.startswith("linux"):
        assert isinstance(result.exception, G3dlfError) and "no display to open the viewer on" in str(result.exception)
    assert out.exists()  # the recording is written before the viewer is asked for


def test_view_is_a_g3dlf_data_command(scannet, tmp_path):
    out = tmp_path / "cli.rrd"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.data",
            "view",
            str(scannet),
            "--scene",
            "scene0000_00",
            "--box",
            "-1",
            "-1",
            "-1",
            "3",
            "3",
            "3",
            "--out",
            str(out),
            "--no-progress",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert done.returncode == 0, done.stderr
    assert "/world/query/region" in entity_rows(out)
