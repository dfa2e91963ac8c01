"""The "Using the shards from other tools" snippets of docs/other-tools.md, run as written on an ingested dataset.

Each Python block runs in its own interpreter (Hugging Face `datasets` offline, its cache in a temporary
folder), from a folder holding the dataset at ``demo_out/dataset`` as the page assumes; the values it
leaves behind must equal what `DatasetReader` reads. The bash block runs the DuckDB CLI.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from g3dlf_data.dataset.reader import DatasetReader

REPO = Path(__file__).resolve().parents[2]
PAGE = REPO / "docs" / "other-tools.md"
SECTION = "## Using the shards from other tools"
BIN = Path(sys.executable).parent
# what each Python block leaves behind, in page order: pyarrow, duckdb, pandas, datasets
BLOCK_RESULTS = [
    ("instances", "points"),
    ("descriptions", "frames_per_scene"),
    ("instances", "chairs"),
    ("instances", "descriptions"),
]

# Appended to each block: its results as JSON rows, whichever library made them.
DUMP = """
import json as _json, os as _os
def _rows(value):
    library = type(value).__module__.split(".")[0]
    if library == "pyarrow":
        return value.to_pylist()
    if library == "pandas":
        return value.to_dict("records")
    if library == "datasets":
        return value.to_list()
    return [list(row) for row in value]
with open(_os.environ["SNIPPET_OUT"], "w") as _f:
    _json.dump({_n: _rows(globals()[_n]) for _n in _os.environ["SNIPPET_NAMES"].split(",")}, _f,
               default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
"""


def page_blocks() -> list[tuple[str, str]]:
    text = PAGE.read_text()
    section = text[text.index(SECTION) :]
    section = section[: section.index("\n## ", len(SECTION))]
    return re.findall(r"```(\w+)\n(.*?)```", section, flags=re.S)


@pytest.fixture()
def workdir(tiny_dataset, tmp_path) -> Path:
    """A folder with the shared two-scene test dataset at demo_out/dataset, where the page expects it."""
    work = tmp_path / "work"
    (work / "demo_out").mkdir(parents=True)
    (work / "demo_out" / "dataset").symlink_to(tiny_dataset, target_is_directory=True)
    return work


@pytest.fixture()
def reader(tiny_dataset) -> DatasetReader:
    return DatasetReader(tiny_dataset)


def plain(value):
    """Compare values across libraries: NaN as None, numpy/array-likes as lists."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return plain(value.item())
    return value


def rows_by(rows: list[dict], *keys: str) -> list[dict]:
    return sorted((plain(r) for r in rows), key=lambda r: tuple(r[k] for k in keys))


def run_block(code: str, names: tuple[str, ...], workdir: Path, tmp_path: Path) -> dict:
    out = tmp_path / "result.json"
    env = {
        **os.environ,
        "SNIPPET_OUT": str(out),
        "SNIPPET_NAMES": ",".join(names),
        "HF_DATASETS_OFFLINE": "1",
        "HF_HUB_OFFLINE": "1",
        "HF_HOME": str(tmp_path / "hf"),
    }
    done = subprocess.run(
        [sys.executable, "-c", code + DUMP], cwd=workdir, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(out.read_text())


def test_the_section_has_the_blocks_this_test_runs():
    assert [lang for lang, _ in page_blocks()] == ["python"] * len(BLOCK_RESULTS) + ["bash"]


def expected_instances(reader: DatasetReader) -> list[dict]:
    return rows_by([r for s in reader.scene_ids() for r in reader.instances(s)], "scene_id", "instance_id")


@pytest.mark.parametrize("block", range(len(BLOCK_RESULTS)), ids=["pyarrow", "duckdb", "pandas", "datasets"])
def test_readme_snippet_reads_what_our_reader_reads(block, workdir, reader, tmp_path):
    names = BLOCK_RESULTS[block]
    _, code = page_blocks()[block]
    got = run_block(code, names, workdir, tmp_path)
    scenes = reader.scene_ids()
    assert len(scenes) == 2
    instances = expected_instances(reader)
    descriptions = [d for s in scenes for d in sorted(reader.descriptions(s), key=lambda d: d["description_id"])]
    assert {d["granularity"] for d in descriptions} == {
        "object_caption",
        "referral",
        "scene_caption",
    }  # incl. null instance ids
    if "instances" in got:
        assert rows_by(got["instances"], "scene_id", "instance_id") == instances and len(instances) == 6
    if "points" in got:  # one scene, four columns, in the stored order
        ours = reader.points("scene0000_00")
        assert {c: [r[c] for r in got["points"]] for c in ("x", "y", "z", "instance_id")} == {
            c: v.tolist() for c, v in ours.items()
        }
    if "chairs" in got:
        chairs = [r for r in instances if r["category"] == "chair"]
        assert rows_by(got["chairs"], "scene_id", "instance_id") == chairs and chairs
    if "frames_per_scene" in got:
        assert got["frames_per_scene"] == [[s, len(reader.frames(s))] for s in scenes]
    if "descriptions" in got and block == 1:  # duckdb: rows joined with their instance's category
        category = {(r["scene_id"], r["instance_id"]): r["category"] for r in instances}
        assert got["descriptions"] == [
            [
                d["scene_id"],
                d["instance_id"],
                category.get((d["scene_id"], d["instance_id"])),
                d["granularity"],
                d["source"],
                d["text"],
            ]
            for d in descriptions
        ]
    elif "descriptions" in got:
        assert rows_by(got["descriptions"], "scene_id", "description_id") == rows_by(
            descriptions, "scene_id", "description_id"
        )


def test_readme_duckdb_cli_line(workdir, reader):
    if not (BIN / "duckdb").exists():
        pytest.skip(f"the DuckDB CLI is not installed in {BIN} (pip install duckdb-cli, part of the dev extra)")
    lang, code = page_blocks()[-1]
    lines = [line for line in code.splitlines() if line.strip() and not line.startswith("#")]
    assert len(lines) == 2 and all(
        line.startswith(".venv/bin/duckdb ") for line in lines
    )  # the shards, then the catalog
    counts: dict[str, int] = {}
    for r in expected_instances(reader):
        counts[r["category"]] = counts.get(r["category"], 0) + 1
    top = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:5]
    for line in lines:
        done = subprocess.run(
            ["bash", "-c", line.replace(".venv/bin/", f"{BIN}/", 1)],
            cwd=workdir,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        table = [
            [cell.strip() for cell in row.split("│")[1:-1]] for row in done.stdout.splitlines() if row.startswith("│")
        ]
        assert table[:2] == [["category", "n"], ["varchar", "int64"]]  # DuckDB's box: names, types, then the rows
        assert table[2:] == [[name, str(n)] for name, n in top]
