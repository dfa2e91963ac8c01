"""`g3dlf-data vocab` and `g3dlf-data render-episode`: the object vocabulary and a picture of one training episode.

`register(app)` adds both commands to the `g3dlf-data` Typer app. Heavy modules are imported inside
the commands so that `g3dlf-data --help` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.options import existing_folder


def vocab(
    dataset: str = typer.Argument(..., callback=existing_folder, help="Dataset directory or s3://bucket/prefix (ingested, with its catalog)."),
    min_count: int = typer.Option(1, "--min-count", min=1, help="Instances a category needs to be kept."),
) -> None:
    """Build the object vocabulary (normalised category names, counts, stable ids) into DATASET/vocab.json."""
    from g3dlf_data.vocab import build_vocab, save_vocab

    built = build_vocab(dataset, min_count=min_count)
    path = save_vocab(dataset, built)
    typer.echo(f"wrote {path}: {len(built)} categories (min count {min_count}; ids in sorted name order)")
    by_reason: dict[str, list[str]] = {}
    for e in built.excluded:
        by_reason.setdefault(e.reason, []).append(f"{e.name or repr('')} ({e.count})")
    for reason, names in sorted(by_reason.items()):
        shown = ", ".join(names[:20]) + (f", ... {len(names) - 20} more" if len(names) > 20 else "")
        typer.echo(f"  excluded {len(names)} {reason}: {shown}")


def render_episode(
    dataset: str = typer.Argument(..., callback=existing_folder, help="Dataset directory or s3://bucket/prefix with vocab.json."),
    scene: str = typer.Option(..., help="Scene id."),
    seed: int = typer.Option(0, min=0, help="Episode seed: the same seed draws the same frames and texts."),
    index: int = typer.Option(0, min=0, help="Episode number within the scene (another draw for the same seed)."),
    out: Path = typer.Option(Path("episode.png"), "--out", help="PNG to write."),
    context_frames: Optional[int] = typer.Option(None, min=1, help="Override K, the number of context views (all sources)."),
) -> None:
    """Draw one training episode: target view + its 12x12 ray labels, the BEV window with a legend, and the texts."""
    from dataclasses import replace

    from g3dlf_data.episodes import EpisodeConfig, EpisodeSampler
    from g3dlf_data.pictures import render_episode as draw

    config = EpisodeConfig()
    if context_frames is not None:
        config = replace(config, sources={s: replace(v, context_frames=context_frames) for s, v in config.sources.items()})
    config = replace(config, episodes_per_scene=index + 1)
    episode = EpisodeSampler(dataset, config, seed=seed, scene_ids=[scene]).episode(index)
    path = draw(episode, out)
    c = episode.counters
    typer.echo(f"wrote {path}: scene {scene}, target frame {episode.target.frame_index}, {c['context_used']} context view(s), "
               f"{c['rays_annotated']}/{c['rays']} rays and {c['bev_cells_annotated']} BEV cells annotated, "
               f"{len(episode.instances)} instance(s) seen; flags: {', '.join(episode.flags) or 'none'}")


def register(app: typer.Typer) -> None:
    """Add `vocab` and `render-episode` to the `g3dlf-data` app."""
    app.command("vocab")(vocab)
    app.command("render-episode")(render_episode)
