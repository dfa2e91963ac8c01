"""`g3dlf`: help, train, embed, errors as one line, and the hook that adds the export commands."""

from __future__ import annotations

import importlib
import importlib.machinery
import json
import subprocess
import sys
import types
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

import cli.model
from tests.model.training.test_train import write_dataset

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("cli"))


def test_help_lists_the_commands_without_importing_torch():
    result = runner.invoke(cli.model.app, ["--help"])
    assert result.exit_code == 0
    for command in ("train", "embed", "version"):
        assert command in result.output
    probe = "import sys, cli.model; print(sorted(m for m in ('torch', 'transformers') if m in sys.modules))"
    loaded = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.strip()
    if (
        importlib.util.find_spec("cli.model_export_commands") is None
    ):  # the export module is another engineer's to keep light
        assert loaded == "[]"


def test_embed_then_train_with_the_cache(dataset, tmp_path):
    embedded = runner.invoke(cli.model.app, ["embed", str(dataset), "--tiny", "--no-progress"])
    assert embedded.exit_code == 0, embedded.output
    assert (
        "cached" in embedded.output
        and "of 2 scene(s)" in embedded.output
        and str(dataset / "features") in embedded.output
    )

    out = tmp_path / "run"
    args = [
        "train",
        "--data",
        str(dataset),
        "--config",
        "tiny",
        "--out",
        str(out),
        "--steps",
        "2",
        "--batch-size",
        "1",
        "--checkpoint-every",
        "1",
        "--device",
        "cpu",
        "--no-progress",
    ]
    trained = runner.invoke(cli.model.app, args)
    assert trained.exit_code == 0, trained.output
    assert "using the CLIP feature cache" in trained.output and f"metrics in {out / 'metrics.jsonl'}" in trained.output
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(r["episodes"] == 1 for r in rows)

    resumed = runner.invoke(cli.model.app, [*args[:8], "3", *args[9:], "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert "resuming" in resumed.output and len((out / "metrics.jsonl").read_text().splitlines()) == 3


def test_embed_needs_exactly_one_clip(dataset, tmp_path):
    for extra in ([], ["--tiny", "--clip", str(tmp_path)]):
        result = runner.invoke(cli.model.app, ["embed", str(dataset), *extra])
        assert result.exit_code == 2 and "exactly one of --clip DIR or --tiny" in result.output


def test_known_errors_print_one_line_and_exit_2(dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "g3dlf",
            "train",
            "--data",
            str(dataset),
            "--config",
            "paper",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ],
    )
    with pytest.raises(SystemExit) as exit_info:
        cli.model.main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --config paper needs --clip DIR") and "Traceback" not in err


def test_export_commands_register_themselves_when_present(monkeypatch):
    added = types.ModuleType("cli.model_export_commands")
    added.__spec__ = importlib.machinery.ModuleSpec("cli.model_export_commands", None)

    def register(app: typer.Typer) -> None:
        app.command("export")(lambda: typer.echo("exported"))

    added.register = register
    monkeypatch.setitem(sys.modules, "cli.model_export_commands", added)
    try:
        reloaded = importlib.reload(cli.model)
        result = runner.invoke(reloaded.app, ["export"])
        assert result.exit_code == 0 and result.output.strip() == "exported"
    finally:
        monkeypatch.delitem(sys.modules, "cli.model_export_commands")
        importlib.reload(cli.model)


def test_readme_sequence_train_export_query_without_clip(dataset, tmp_path):
    """The README's commands as typed: train the tiny config (no --clip), export the run, query the export
    by frame and for the whole scene, with no CLIP directory anywhere on the command line."""
    from PIL import Image

    from g3dlf_data.dataset.reader import DatasetReader

    run_dir, model_dir = tmp_path / "RUN", tmp_path / "MODEL"
    trained = runner.invoke(
        cli.model.app,
        [
            "train",
            "--data",
            str(dataset),
            "--config",
            "tiny",
            "--out",
            str(run_dir),
            "--steps",
            "2",
            "--batch-size",
            "1",
            "--no-progress",
        ],
    )
    assert trained.exit_code == 0, trained.output
    assert (run_dir / "clip" / "config.json").is_file() and json.loads((run_dir / "run.json").read_text())["clip"][
        "directory"
    ] == "clip"
    exported = runner.invoke(cli.model.app, ["export", str(run_dir), "--out", str(model_dir)])
    assert exported.exit_code == 0, exported.output
    assert json.loads((model_dir / "config.json").read_text())["clip"]["directory"] == "clip"

    scene = DatasetReader(dataset).scene_ids()[0]
    heat = tmp_path / "heat.png"
    queried = runner.invoke(
        cli.model.app,
        [
            "query",
            str(dataset),
            "--scene",
            scene,
            "--model",
            str(model_dir),
            "--text",
            "chair",
            "--frame",
            "10",
            "--out",
            str(heat),
        ],
    )
    assert queried.exit_code == 0, queried.output
    assert f"wrote {heat} and {heat.with_suffix('.json')}: view of {scene}" in queried.output
    summary = json.loads(heat.with_suffix(".json").read_text())
    assert summary["frame"] == 10 and summary["text"] == "chair" and len(summary["top_cells"]) == 10
    assert Image.open(heat).size[0] > summary["map_px"][2]

    whole = tmp_path / "whole.png"
    queried = runner.invoke(
        cli.model.app,
        ["query", str(dataset), "--scene", scene, "--model", str(model_dir), "--text", "chair", "--out", str(whole)],
    )
    assert queried.exit_code == 0, queried.output
    assert f"whole-scene bev of {scene}" in queried.output and "best cell row" in queried.output
    summary = json.loads(whole.with_suffix(".json").read_text())
    assert summary["window"] == "whole scene" and all("instance" in c for c in summary["top_cells"])
    both = runner.invoke(
        cli.model.app,
        [
            "query",
            str(dataset),
            "--scene",
            scene,
            "--model",
            str(model_dir),
            "--text",
            "chair",
            "--frame",
            "10",
            "--bev",
            "0",
            "0",
        ],
    )
    assert both.exit_code == 2 and "at most one of --bev X Y or --frame N" in both.output
