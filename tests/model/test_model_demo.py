"""The two demos end to end on a smaller ScanNet part: the dataset has training scenes of every source (with Nr3D /
Sr3D descriptions), and `g3dlf demo` trains on all three, exports with the run's CLIP and queries the whole scene."""

from __future__ import annotations

import json
from collections import Counter

from g3dlf_data.dataset.reader import DatasetReader
from model.model_demo import DEMO_STEPS
from model.model_demo import run_demo as model_demo
from pipelines.data_demo import run_demo as data_demo


def test_the_demo_trains_on_all_three_sources(tmp_path):
    messages: list[str] = []
    dataset = data_demo(tmp_path / "demo_out", workers=1, frames=12, echo=messages.append)
    reader = DatasetReader(dataset)
    for source in ("scannet", "structured3d", "hm3d"):
        assert reader.scene_ids(source=source, split="train"), source
    assert any(m.startswith("OK: ") for m in messages)
    sources = {d["source"] for scene in reader.scene_ids(source="scannet") for d in reader.descriptions(scene)}
    assert {"scanrefer", "nr3d", "sr3d"} <= sources

    heat = model_demo(dataset, tmp_path / "model-demo", echo=messages.append)
    run_dir = tmp_path / "model-demo" / "run"
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == DEMO_STEPS
    assert set(Counter(r["source"] for r in rows)) == {"scannet", "structured3d", "hm3d"}
    assert not any("not trained on" in m for m in messages)
    assert (tmp_path / "model-demo" / "model" / "clip" / "model.safetensors").is_file()
    summary = json.loads(heat.with_suffix(".json").read_text())
    assert heat.is_file() and summary["window"] == "whole scene" and summary["top_cells"]
