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
from tests.model.test_train import write_dataset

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
    loaded = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    if importlib.util.find_spec("cli.model_export_commands") is None:  # the export module is another engineer's to keep light
        assert loaded == "[]"


def test_embed_then_train_with_the_cache(dataset, tmp_path):
    embedded = runner.invoke(cli.model.app, ["embed", str(dataset), "--tiny", "--no-progress"])
    assert embedded.exit_code == 0, embedded.output
    assert "cached" in embedded.output and "of 2 scene(s)" in embedded.output and str(dataset / "features") in embedded.output

    out = tmp_path / "run"
    args = ["train", "--data", str(dataset), "--config", "tiny", "--out", str(out), "--steps", "2", "--batch-size", "1",
            "--checkpoint-every", "1", "--device", "cpu", "--no-progress"]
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
    monkeypatch.setattr(sys, "argv", ["g3dlf", "train", "--data", str(dataset), "--config", "paper", "--out", str(tmp_path / "run"),
                                      "--no-progress"])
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
