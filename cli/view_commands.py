"""`g3dlf-data view`: a Rerun recording of one scene (points, boxes, cameras, depth, a query, an episode's BEV).

`register(app)` adds the command to the `g3dlf-data` Typer app. The library side is
`g3dlf_data.inspection.viewer`; Rerun itself is imported only when the command runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.options import (
    RegionBev,
    RegionBox,
    RegionFrame,
    RegionPoint,
    RegionRadius,
    RegionSize,
    RegionYaw,
    existing_folder,
    region_options_given,
    region_query,
)


def view(
    dataset: str = typer.Argument(
        ..., callback=existing_folder, help="Dataset directory or s3://bucket/prefix (ingested, with its catalog)."
    ),
    scene: str = typer.Option(..., help="Scene id."),
    out: Path = typer.Option(Path("scene.rrd"), "--out", dir_okay=False, help="Rerun recording to write (.rrd)."),
    frames: int = typer.Option(
        20, "--frames", min=1, help="Show every K-th usable frame (pinhole, valid pose): frustum, image, depth."
    ),
    depth_step: int = typer.Option(4, min=1, help="Back-project every N-th depth pixel along each axis."),
    episode_seed: Optional[int] = typer.Option(
        None, min=0, help="Also show the BEV window of this training episode (needs vocab.json)."
    ),
    point: RegionPoint = None,
    radius: RegionRadius = 1.0,
    box: RegionBox = None,
    frame: RegionFrame = None,
    bev: RegionBev = None,
    size: RegionSize = 16.8,
    yaw: RegionYaw = 0.0,
    spawn: bool = typer.Option(False, "--spawn", help="Open the recording in the Rerun viewer (needs a display)."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """Write a Rerun recording of a scene: instance-coloured points and labelled boxes, camera frustums with their
    images,
    depth in the world frame, and optionally a region query's matches and an episode's BEV window."""
    chosen = region_options_given(point, box, frame, bev)
    if len(chosen) > 1:
        raise typer.BadParameter(f"give at most one of --point, --box, --frame, --bev (got {', '.join(chosen)})")
    from g3dlf_data.inspection.viewer import open_viewer, write_recording

    result = None
    if chosen:
        result = region_query(
            dataset, scene, point=point, radius=radius, box=box, frame=frame, bev=bev, size=size, yaw=yaw
        )
    summary = write_recording(
        dataset,
        scene,
        out,
        every=frames,
        depth_step=depth_step,
        region=result,
        episode_seed=episode_seed,
        progress=progress,
    )
    typer.echo(summary.text())
    if spawn:
        open_viewer(out)
        typer.echo(f"opened {out} in the Rerun viewer")
    else:
        typer.echo(f"open it with: rerun {out}")


def register(app: typer.Typer) -> None:
    """Add `view` to the `g3dlf-data` app."""
    app.command("view")(view)
