"""`g3dlf`: the model side: pretrain g3D-LF from g3dlf-data shards (`train`), cache CLIP features (`embed`).

Thin on purpose: each command parses its arguments and calls one library function (`model.train`,
`model.feature_cache`). Heavy libraries (torch, transformers) are imported inside the commands so
that `g3dlf --help` starts fast. The export / reference-checkpoint commands live in
`cli.model_export_commands` and are added through its ``register(app)`` when that module exists.
"""

from __future__ import annotations

import importlib
import importlib.util
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from cli.options import CACHE_HELP, existing_folder, run_app, use_cache_dir
from model.model_demo import DEMO_SEED, DEMO_STEPS

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split("\n")[0])


@app.callback()
def _options(data_cache: Optional[str] = typer.Option(None, "--data-cache", metavar="DIR", help=CACHE_HELP)) -> None:
    use_cache_dir(data_cache)


class ModelSize(str, Enum):
    tiny = "tiny"
    paper = "paper"


class Device(str, Enum):
    cpu = "cpu"
    cuda = "cuda"


@app.command()
def version() -> None:
    """Print the installed g3dlf-data version."""
    from importlib.metadata import version as installed

    typer.echo(installed("g3dlf-data"))


@app.command()
def train(
    data: str = typer.Option(
        ...,
        "--data",
        callback=existing_folder,
        help="Ingested dataset (shards + vocab.json): a folder or s3://bucket/prefix.",
    ),
    config: ModelSize = typer.Option(..., "--config", help="Model size: tiny (random tiny CLIP allowed) or paper."),
    out: Path = typer.Option(..., "--out", help="Run directory: run.json, checkpoints/, metrics.jsonl, metrics.csv."),
    steps: int = typer.Option(
        1000, "--steps", min=1, help="Train until this many optimizer steps (counting a resumed run's)."
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue the run in --out from its latest checkpoint (a new run if it has none)."
    ),
    clip: Optional[Path] = typer.Option(
        None, "--clip", help="Local Hugging Face CLIP directory (never downloaded). Required for paper."
    ),
    seed: int = typer.Option(0, "--seed", min=0, help="Initial weights, episode draws and dropout."),
    batch_size: Optional[int] = typer.Option(
        None,
        "--batch-size",
        min=1,
        help="Episodes per step and process, every source "
        "(default: the reference's 8 ScanNet / 4 Structured3D / 2 HM3D; tiny: 2).",
    ),
    workers: int = typer.Option(
        0, "--workers", min=0, help="DataLoader processes building episodes (0 = in the training process)."
    ),
    checkpoint_every: int = typer.Option(
        1000, "--checkpoint-every", min=1, help="Steps between checkpoints (and one at the end)."
    ),
    device: Optional[Device] = typer.Option(None, "--device", help="Default: cuda when available, else cpu."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="CLIP feature cache root (default DATASET/features)."),
    no_cache: bool = typer.Option(False, "--no-cache", help="Always run the frozen CLIP encoder."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar with losses and episodes/s."),
) -> None:
    """Pretrain g3D-LF on the dataset's training episodes.

    Multi-GPU / multi-node: launch with torchrun, e.g. `torchrun --nproc_per_node 2 -m cli.model train ...`
    (every process trains on its own episodes; rank 0 writes the run directory).
    """
    from model.train import train as run_training
    from model.train import train_config

    run_training(
        data,
        out,
        train_config(config.value, batch_size),
        steps=steps,
        seed=seed,
        resume=resume,
        clip_dir=clip,
        workers=workers,
        checkpoint_every=checkpoint_every,
        device=device.value if device else None,
        cache_root=cache,
        use_cache=not no_cache,
        progress=progress,
        echo=typer.echo,
    )


@app.command()
def embed(
    dataset: str = typer.Argument(
        ..., callback=existing_folder, help="Ingested dataset: a folder or s3://bucket/prefix."
    ),
    clip: Optional[Path] = typer.Option(None, "--clip", help="Local Hugging Face CLIP directory."),
    tiny: bool = typer.Option(False, "--tiny", help="Use the tiny random CLIP of `g3dlf train --config tiny`."),
    out: Optional[Path] = typer.Option(
        None,
        "--out",
        help="Cache root (default DATASET/features; for s3:// datasets under the "
        "storage cache); features go to OUT/<clip hash>/.",
    ),
    split: Optional[str] = typer.Option(None, "--split", help="Only this split's scenes (default: all)."),
    device: Optional[Device] = typer.Option(None, "--device", help="Default: cuda when available, else cpu."),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Cache CLIP patch and image features of every usable frame (float16), keyed by the CLIP weights' hash."""
    if (clip is None) == (not tiny):
        raise typer.BadParameter("give exactly one of --clip DIR or --tiny")
    import torch

    from model.clip import load_clip, tiny_clip
    from model.config import tiny as tiny_config
    from model.feature_cache import embed_dataset
    from model.train import TINY_CLIP_SEED

    encoder = tiny_clip(tiny_config().clip, seed=TINY_CLIP_SEED) if tiny else load_clip(clip)
    kind = device.value if device else ("cuda" if torch.cuda.is_available() else "cpu")
    summary = embed_dataset(dataset, encoder.to(kind), root=out, split=split, progress=progress)
    typer.echo(
        f"cached {summary.frames_written} frame(s) of {summary.scenes_written} scene(s) in {summary.directory}"
        f" ({summary.scenes_kept} scene(s) already cached)"
    )


if importlib.util.find_spec("cli.model_export_commands") is not None:
    importlib.import_module("cli.model_export_commands").register(app)


@app.command()
def demo(
    dataset: Path = typer.Option(Path("demo_out/dataset"), help="The dataset `g3dlf-data demo` wrote."),
    out: Path = typer.Option(Path("demo_out/model-demo"), help="Working folder (run, model, heat map)."),
    steps: int = typer.Option(DEMO_STEPS, min=1, help="Training steps."),
    seed: int = typer.Option(DEMO_SEED, min=0, help="Training seed (the default's first steps draw every source)."),
    text: str = typer.Option("bed", help="Text to query."),
) -> None:
    """Train the tiny config on the demo dataset (no --clip), export it, and write a whole-scene text-query heat map."""
    from model.model_demo import run_demo

    run_demo(dataset, out, steps=steps, seed=seed, text=text, echo=typer.echo)


def main() -> None:
    run_app(app)


if __name__ == "__main__":
    main()
