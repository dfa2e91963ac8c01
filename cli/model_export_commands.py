"""`g3dlf export`, `export-reference`, `import-reference` and `query`: trained models as files, and language queries.

`register(app)` adds the four commands to the `g3dlf` Typer app (`cli.model` calls it). Heavy modules
(torch, transformers) are imported inside the commands so `g3dlf --help` stays fast. Bad files, configs
and datasets raise our `G3dlfError`s, which the `g3dlf` entry point prints as one ``error: ...`` line.
"""

from __future__ import annotations

import math
from enum import Enum
from pathlib import Path
from typing import Optional, Tuple

import typer

from cli.options import existing_folder
from model.network.config import CONFIGS

ConfigName = Enum("ConfigName", {name: name for name in CONFIGS}, type=str)


class TcnnDtype(str, Enum):
    float32 = "float32"
    float16 = "float16"


def _config(name: Optional[Enum]):
    from model.network.config import get_config

    return None if name is None else get_config(name.value)


def export_command(
    source: Path = typer.Argument(
        ..., exists=True, help="A training checkpoint directory (RUN/ckpt) or a model directory."
    ),
    out: Path = typer.Option(
        ..., "--out", file_okay=False, help="Model directory to write (model.safetensors + config.json)."
    ),
    clip: Optional[Path] = typer.Option(
        None,
        "--clip",
        exists=True,
        file_okay=False,
        help="CLIP directory the model was trained with: recorded (path and weights hash) as the query "
        "default (default: the run's own, a tiny run's CLIP copied into OUT/clip).",
    ),
    config: Optional[ConfigName] = typer.Option(
        None, "--config", help="Refuse the source unless it was trained with this config."
    ),
) -> None:
    """Write a trained model as safetensors weights + a JSON config (no optimizer state, no frozen CLIP)."""
    from model.files.export import read_export_source, write_export

    exported = read_export_source(source, expected=_config(config))
    path = write_export(exported, out, clip_dir=clip)
    typer.echo(
        f"wrote {path}: config {exported.config.name!r}, {len(exported.state_dict)} tensors, "
        f"{sum(t.numel() for t in exported.state_dict.values()):,} parameters"
    )


def export_reference_command(
    model_dir: Path = typer.Argument(..., exists=True, file_okay=False, help="A model directory (g3dlf export)."),
    out: Path = typer.Option(..., "--out", dir_okay=False, help="The 3dff.pth to write."),
    tcnn_dtype: TcnnDtype = typer.Option(
        TcnnDtype.float32,
        "--tcnn-dtype",
        help="dtype of the flat tiny-cuda-nn vectors (float16 halves their size; float32 round-trips exactly).",
    ),
) -> None:
    """Write a trained MODEL as the reference 3dff.pth checkpoint (not data: see `g3dlf-data export-reference`).

    The checkpoint has the reference's Feature_Fields keys and flat tiny-cuda-nn vectors, for the downstream VLN /
    ObjectNav code."""
    import torch

    from model.files.reference import export_reference

    path = export_reference(model_dir, out, getattr(torch, tcnn_dtype.value))
    typer.echo(f"wrote {path}: load it with Feature_Fields(...).load_state_dict(torch.load(path), strict=True)")


def import_reference_command(
    checkpoint: Path = typer.Argument(
        ..., exists=True, dir_okay=False, help="A reference 3dff.pth (loaded with weights_only=True)."
    ),
    config: ConfigName = typer.Option(
        ..., "--config", help="The config the file was trained with (the authors' release: paper)."
    ),
    out: Path = typer.Option(..., "--out", file_okay=False, help="Model directory to write."),
    clip: Optional[Path] = typer.Option(
        None, "--clip", exists=True, file_okay=False, help="CLIP directory to record as the query default."
    ),
) -> None:
    """Convert a reference 3dff.pth into a model directory (checks every key and size against the config)."""
    from model.files.reference import import_reference
    from model.network.config import get_config

    path = import_reference(checkpoint, get_config(config.value), out, clip_dir=clip)
    typer.echo(f"wrote {path}: config {config.value!r} from {checkpoint.name}")


def query_command(
    dataset: str = typer.Argument(
        ..., callback=existing_folder, help="An ingested dataset (folder or s3://bucket/prefix)."
    ),
    scene: str = typer.Option(..., "--scene", help="Scene id."),
    model_dir: Path = typer.Option(..., "--model", exists=True, file_okay=False, help="A model directory."),
    text: str = typer.Option(..., "--text", help='What to look for, e.g. "table lamp" or a whole description.'),
    bev: Optional[Tuple[float, float]] = typer.Option(
        None,
        "--bev",
        help="BEV map centred on world X Y (metres). "
        "Neither --bev nor --frame: the whole scene (BEV maps tiling its extent).",
    ),
    frame: Optional[int] = typer.Option(
        None, "--frame", min=0, help="Novel view from frame N's camera (N is left out of the field)."
    ),
    out: Path = typer.Option(
        Path("heat.png"), "--out", dir_okay=False, help="Heat-map PNG; the top cells go to the same name with .json."
    ),
    clip: Optional[Path] = typer.Option(
        None,
        "--clip",
        help="CLIP directory (Hugging Face layout); default: the one the model records (its own clip/ for tiny runs).",
    ),
    yaw_deg: float = typer.Option(
        90.0,
        "--yaw-deg",
        help="BEV heading (also of the whole-scene map): row 0 faces it (90 = world +y up, +x right).",
    ),
    ray_top: Optional[float] = typer.Option(
        None, "--ray-top", help="BEV: world z where the vertical rays start (default: median camera height)."
    ),
    frames: int = typer.Option(
        30, "--frames", min=0, help="Context frames building the field, evenly spread (0 = all usable)."
    ),
    cells: int = typer.Option(10, "--cells", min=1, help="How many top cells to list."),
    config: Optional[ConfigName] = typer.Option(
        None, "--config", help="Refuse the model unless it was trained with this config."
    ),
    device: str = typer.Option("cpu", "--device", help="torch device, e.g. cpu or cuda."),
) -> None:
    """Score every ray of a BEV map (--bev X Y), a novel view (--frame N) or the whole scene (neither) against a text:
    heat-map PNG over the scene's top view (or the frame) + top cells and the instances under them as JSON."""
    if bev is not None and frame is not None:
        raise typer.BadParameter("give at most one of --bev X Y or --frame N (neither: the whole scene)")
    from model.evaluation.text_query import BEVWindow, run_query
    from model.files.export import load_model, load_model_clip

    model = load_model(model_dir, expected=_config(config), clip=load_model_clip(model_dir, clip), device=device)
    window = (
        None
        if frame is not None
        else BEVWindow(tuple(bev) if bev is not None else None, math.radians(yaw_deg), ray_top)
    )
    result = run_query(dataset, scene, model, text, out, bev=window, frame=frame, context_limit=frames, top_count=cells)
    summary = result.summary
    what = "whole-scene bev" if summary.get("window") == "whole scene" else summary["mode"]
    typer.echo(
        f"wrote {result.png} and {result.json}: {what} of {scene}, {len(result.context_frames)} context frame(s), "
        f"{summary['rays_with_features']}/{result.heat.scores.size} rays met feature points"
    )
    if result.top_cells:
        best = result.top_cells[0]
        under = (
            f", on {best['instance']['category']} (instance {best['instance']['instance_id']})"
            if best["instance"]
            else ""
        )
        typer.echo(
            f"best cell row {best['row']} col {best['col']}: score {best['score']:.4f} at world {best['world']}{under}"
        )
    else:
        typer.echo("no ray met a feature point: is the window inside the scene (or the frame looking at it)?")


def register(app: typer.Typer) -> None:
    """Add `export`, `export-reference`, `import-reference` and `query` to the `g3dlf` app."""
    app.command("export")(export_command)
    app.command("export-reference")(export_reference_command)
    app.command("import-reference")(import_reference_command)
    app.command("query")(query_command)
