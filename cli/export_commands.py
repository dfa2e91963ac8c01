"""`g3dlf-data export-reference`: write a dataset in the layout g3D-LF's reference trainer reads.

In: a dataset directory and an output folder; out: the reference's ``data/`` tree (see
`pipelines.reference_export`) plus a summary on stdout. `register(app)` adds the command to an app;
heavy modules are imported inside the command so ``--help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from cli.options import SelectionName, chosen_selection, existing_folder, parse_size


def export_reference_command(
    dataset: str = typer.Argument(
        ..., callback=existing_folder, help="An ingested g3dlf-data dataset (folder or s3://bucket/prefix)."
    ),
    out: Path = typer.Argument(
        ..., file_okay=False, help="Folder to write the reference layout into (its data/ folder)."
    ),
    scene: Optional[List[str]] = typer.Option(None, "--scene", help="Only these scene ids (repeatable); default all."),
    every: int = typer.Option(20, min=1, help="Keep raw frame indices 0, every, 2*every, ... (the reference uses 20)."),
    size: str = typer.Option("320x240", help="Exported frame size WIDTHxHEIGHT (the reference expects 320x240)."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace the reference-layout files already in OUT instead of refusing."
    ),
    progress: bool = typer.Option(True, help="Show a progress bar over frames."),
    selection: SelectionName = None,
) -> None:
    """Write a DATASET as the reference trainer's data/ folder (not a model: see `g3dlf export-reference`).

    The folder holds frames_square, SceneVerse-style point clouds and labels, the align matrices and
    3dff_*_annotations.json.

    Poses are written in the raw ScanNet frame, as the reference expects. More scenes exported into the same OUT with
    the same settings are merged in.

    See pipelines/reference_export.py for every file and the frame each one is in.
    """
    from pipelines.reference_export import export_reference

    result = export_reference(
        dataset,
        out,
        scenes=scene or None,
        every=every,
        size=parse_size(size),
        overwrite=overwrite,
        progress=progress,
        selection=chosen_selection(dataset, selection),
    )
    typer.echo(result.summary())


def register(app: typer.Typer) -> None:
    """Add ``export-reference`` to the ``g3dlf-data`` app."""
    app.command("export-reference")(export_reference_command)
