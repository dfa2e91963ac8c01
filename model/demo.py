"""`g3dlf demo`: from the bundled demo dataset to a trained, exported model and a text-query heat map.

Runs on the CPU in a couple of minutes with the ``tiny`` config and a seeded random tiny CLIP saved in
the Hugging Face layout (the same path a real ViT-L/14@336 directory takes). Learning quality is not
the point here (the learning test is); the point is that every stage runs from the shards alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

TINY_CLIP_SEED = 0


def run_demo(dataset: Path, out: Path, *, steps: int = 4, text: str = "bed", echo: Callable[[str], None] = print) -> Path:
    """vocab -> tiny CLIP dir -> `g3dlf train` -> `g3dlf export` -> `g3dlf query`; returns the heat-map PNG."""
    import shutil

    from g3dlf_data.reader import DatasetReader
    from g3dlf_data.vocab import build_vocab, save_vocab
    from model.clip import load_clip, write_tiny_clip
    from model.config import get_config
    from model.export import load_model, read_export_source, write_export
    from model.query import BEVWindow, run_query
    from model.train import train, train_config

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    vocab = build_vocab(dataset)
    save_vocab(dataset, vocab)
    echo(f"1/4 vocabulary: {len(vocab.names)} categories -> {dataset / 'vocab.json'}")
    config = get_config("tiny")
    clip_dir = write_tiny_clip(out / "tiny-clip", config.clip, [f"The {name}" for name in vocab.names], seed=TINY_CLIP_SEED)
    echo(f"2/4 training the tiny config for {steps} steps (CLIP: {clip_dir})")
    train(dataset, out / "run", train_config("tiny"), steps=steps, clip_dir=clip_dir, checkpoint_every=steps, echo=echo)
    model_dir = write_export(read_export_source(out / "run"), out / "model", clip_dir=clip_dir)
    echo(f"3/4 exported {model_dir}")
    reader = DatasetReader(dataset)
    scene_id = reader.scene_ids(source="scannet")[0]
    frames = reader.frames(scene_id)
    centre = tuple(float(v) for v in frames.camera_to_world[frames.pose_valid][0][:2, 3])
    model = load_model(model_dir, clip=load_clip(clip_dir, expected=config.clip))
    result = run_query(dataset, scene_id, model, text, out / "heat.png", bev=BEVWindow(centre))
    echo(f"4/4 query {text!r} on {scene_id}: {result.png} (+ {result.json}); top cell {result.top_cells[0] if result.top_cells else 'none'}")
    return Path(result.png)
