"""`curate --engine ray` on the local two-node cluster (`ray_address`): one task per scene, the same bytes as the
local engine, through the CLI as documented."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from cli.data import app
from g3dlf_data.curation.selection import DROPPED, KEPT, SELECTION_JSON, selection_dir
from tests.synthetic import ingested_scannet

pytest.importorskip("ray")


def test_ray_engine_writes_the_local_engines_bytes(ray_address, tmp_path):
    dataset = ingested_scannet(tmp_path, scenes=3)[1]
    runner = CliRunner()
    for name, engine in (("local", []), ("ray", ["--engine", "ray", "--ray-address", ray_address])):
        result = runner.invoke(app, ["curate", str(dataset), "--recipe", "paper", "--name", name, *engine])
        assert result.exit_code == 0, result.output
    local, ray = selection_dir(dataset, "local"), selection_dir(dataset, "ray")
    for file in (KEPT, DROPPED):
        assert (local / file).read_bytes() == (ray / file).read_bytes()
    assert (local / SELECTION_JSON).read_text().replace('"local"', '"ray"') == (ray / SELECTION_JSON).read_text()
