"""`g3dlf demo`: from the bundled demo dataset to a trained, exported model and a text-query heat map.

In: the dataset `g3dlf-data demo` wrote (ScanNet, Structured3D and HM3D scenes in the train split).
Out, under the working folder: ``run/`` (the training run, with its tiny CLIP in ``run/clip/``), ``model/``
(the export, with that CLIP copied into ``model/clip/``) and ``heat.png`` + ``heat.json`` (a whole-scene
text query of the first ScanNet scene).

The same steps as the README's commands, `g3dlf train --config tiny` (no ``--clip``: the seeded random
tiny CLIP) -> `g3dlf export` -> `g3dlf query` with neither ``--bev`` nor ``--frame``, on the CPU in a couple
of minutes. Learning quality is not the point here (the learning test is); the point is that every stage
runs from the shards alone and trains on every source.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Callable

DEMO_STEPS = 4
DEMO_SEED = (
    10  # the first schedule seed whose first three steps draw ScanNet, HM3D and Structured3D (seed 0 needs 10 steps)
)


def run_demo(
    dataset: Path,
    out: Path,
    *,
    steps: int = DEMO_STEPS,
    seed: int = DEMO_SEED,
    text: str = "bed",
    echo: Callable[[str], None] = print,
) -> Path:
    """vocab and training frames -> `g3dlf train` -> `g3dlf export` -> `g3dlf query` (whole scene); returns the heat-map
    PNG."""
    import shutil

    from g3dlf_data.dataset.reader import DatasetReader
    from g3dlf_data.training.episodes import color_min_side_for
    from g3dlf_data.training.training_frames import DIRECTORY, build_training_frames
    from g3dlf_data.training.vocab import build_vocab, save_vocab
    from model.evaluation.text_query import run_query
    from model.files.export import load_model, load_model_clip, read_export_source, write_export
    from model.network.config import get_config
    from model.training.run_log import METRICS_JSONL
    from model.training.settings import preset
    from model.training.train import train

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    vocab = build_vocab(dataset)
    save_vocab(dataset, vocab)
    prepared = build_training_frames(
        dataset, color_min_side=color_min_side_for(get_config("tiny").clip.image_size), progress=False
    )
    echo(
        f"1/4 vocabulary: {len(vocab.names)} categories -> {dataset / 'vocab.json'}; training frames of "
        f"{len(prepared)} scenes -> {dataset / DIRECTORY}"
    )
    echo(
        f"2/4 training the tiny config for {steps} steps, seed {seed} (its seeded random tiny CLIP is saved in "
        f"{out / 'run' / 'clip'})"
    )
    result = train(dataset, out / "run", preset("tiny"), steps=steps, seed=seed, checkpoint_every=steps, echo=echo)
    rows = [json.loads(line) for line in (result.run_dir / METRICS_JSONL).read_text(encoding="utf-8").splitlines()]
    echo(
        "   steps per source: "
        + ", ".join(f"{source} {count}" for source, count in sorted(Counter(r["source"] for r in rows).items()))
    )
    model_dir = write_export(read_export_source(out / "run"), out / "model")
    echo(f"3/4 exported {model_dir} (CLIP recorded and copied into {model_dir / 'clip'})")
    scene_id = DatasetReader(dataset).scene_ids(source="scannet")[0]
    model = load_model(model_dir, clip=load_model_clip(model_dir))
    query = run_query(dataset, scene_id, model, text, out / "heat.png")
    best = query.top_cells[0] if query.top_cells else None
    named = (
        f" on {best['instance']['category']} (instance {best['instance']['instance_id']})"
        if best and best["instance"]
        else ""
    )
    echo(
        f"4/4 whole-scene query {text!r} on {scene_id}: {query.png} (+ {query.json}); "
        + (f"best cell score {best['score']:.3f} at {best['world']}{named}" if best else "no ray met a feature point")
    )
    return Path(query.png)
