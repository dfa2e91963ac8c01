"""`g3dlf-data`: synthesise native-format scenes, ingest them, and query the result.

Thin on purpose: each command parses its arguments, calls one library function and prints.
Heavy libraries are imported inside the commands so that `g3dlf-data --help` starts fast.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import List, Optional, Tuple

import typer

from cli.options import parse_size, run_app

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split("\n")[0])
synth_app = typer.Typer(no_args_is_help=True, help="Write small synthetic scenes in each dataset's exact native format.")
ingest_app = typer.Typer(no_args_is_help=True, help="Convert raw release files into Parquet shards + a DuckDB catalog.")
catalog_app = typer.Typer(no_args_is_help=True, help="Manage the DuckDB catalog of a dataset.")
app.add_typer(synth_app, name="synth")
app.add_typer(ingest_app, name="ingest")
app.add_typer(catalog_app, name="catalog")


class Engine(str, Enum):
    local = "local"
    ray = "ray"


ENGINE_HELP = "Where scenes run: local worker processes, or Ray tasks (pip install 'g3dlf-data[ray]')."
RAY_ADDRESS_HELP = "Ray cluster to run on with --engine ray: 'auto' (a local `ray start` cluster) or HOST:PORT; default: a new local one of --workers CPUs."


class OutputFormat(str, Enum):
    table = "table"
    json = "json"
    csv = "csv"


# ---- synth ----------------------------------------------------------------------------------------
@synth_app.command("scannet")
def synth_scannet(
    out: Path = typer.Argument(..., help="Folder to write the release tree into (scans/, TSV, splits, ScanRefer/, SceneVerse/)."),
    scenes: int = typer.Option(2, min=1, help="Number of scenes."),
    frames: int = typer.Option(40, min=1, help="Frames per scene."),
    color_size: Optional[str] = typer.Option(None, help="Colour resolution (default 640x480; the real sensor, and --real-size: 1296x968)."),
    depth_size: Optional[str] = typer.Option(None, help="Depth resolution (default 320x240; the real sensor, and --real-size: 640x480)."),
    seed: int = typer.Option(0),
    real_size: bool = typer.Option(False, "--real-size", help="What real scans weigh: ~120k-vertex, 64-instance rooms and ~660 KB noisy frames."),
) -> None:
    """A ScanNet v2 release (.sens, meshes, segs, aggregation, TSV, splits) plus ScanRefer and SceneVerse files."""
    from g3dlf_data.synth.scannet import write_scannet_release

    release = write_scannet_release(out, scenes=scenes, frames=frames, color_size=color_size and parse_size(color_size),
                                    depth_size=depth_size and parse_size(depth_size), seed=seed, real_size=real_size)
    typer.echo(f"wrote {scenes} ScanNet scene(s) under {release.scans_dir}")
    typer.echo(f"  ScanRefer: {release.scanrefer_file}\n  SceneVerse: {release.sceneverse_root.parent}")


@synth_app.command("structured3d")
def synth_structured3d(
    out: Path = typer.Argument(..., help="Folder to write Structured3D/ (and metadata/) into."),
    scenes: int = typer.Option(1, min=1), rooms: int = typer.Option(2, min=1), views_per_room: int = typer.Option(3, min=1),
    size: str = typer.Option("160x90", help="Perspective view resolution (the release: 1280x720)."),
    seed: int = typer.Option(0),
) -> None:
    """Structured3D scenes: perspective + panorama renderings, bbox_3d.json, annotation_3d.json."""
    from g3dlf_data.synth.structured3d import write_structured3d

    release = write_structured3d(out, scenes=scenes, rooms=rooms, views_per_room=views_per_room, size=parse_size(size), seed=seed)
    typer.echo(f"wrote {scenes} Structured3D scene(s) under {release.root}")


@synth_app.command("hm3d")
def synth_hm3d(
    out: Path = typer.Argument(..., help="Folder to write the HM3D scene folders into."),
    scenes: int = typer.Option(1, min=1), seed: int = typer.Option(0),
) -> None:
    """HM3D-Semantics v0.2 scenes: <id>.glb, <id>.semantic.glb, <id>.semantic.txt."""
    from g3dlf_data.synth.hm3d import write_hm3d

    release = write_hm3d(out, scenes=scenes, seed=seed)
    typer.echo(f"wrote {scenes} HM3D scene(s) under {release.root}")


# ---- ingest ---------------------------------------------------------------------------------------
def _run_ingest(source: str, root: Path, out: Optional[Path], options, *, scanrefer: Optional[Path] = None,
                sceneverse: Optional[Path] = None, scenes: Optional[List[str]] = None, split: Optional[str] = None,
                workers: int = 1, dry_run: bool = False, progress: bool = True, engine: Engine = Engine.local,
                ray_address: Optional[str] = None) -> None:
    from g3dlf_data.ingest import LanguageInputs, dry_run as plan, ingest

    if dry_run:
        total = 0
        for item in plan(source, root, options, scenes=scenes, split=split):
            typer.echo(f"{item.scene_id}  (estimated output {item.estimated_output_bytes / 1e6:.1f} MB)")
            for path, size in item.files:
                typer.echo(f"  {'MISSING' if size < 0 else f'{size / 1e6:10.2f} MB'}  {path}")
            total += item.estimated_output_bytes
        typer.echo(f"estimated output: {total / 1e6:.1f} MB (nothing written)")
        return
    if out is None:
        raise typer.BadParameter("--out DATASET is required (unless --dry-run)")
    report = ingest(source, root, out, options, language=LanguageInputs(scanrefer, sceneverse), scenes=scenes,
                    split=split, workers=workers, progress=progress, engine=engine.value, ray_address=ray_address)
    typer.echo(report.summary())
    typer.echo(f"report: {out / 'reports' / f'ingest-{source}.json'}")
    if report.scenes_failed:
        raise typer.Exit(1)


@ingest_app.command("scannet")
def ingest_scannet(
    scans_dir: Path = typer.Argument(..., exists=True, file_okay=False, help="The ScanNet release root (holding scans/) or scans/ itself."),
    out: Optional[Path] = typer.Option(None, "--out", help="Dataset directory to create or extend."),
    scanrefer: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, help="ScanRefer_filtered*.json"),
    sceneverse: Optional[Path] = typer.Option(None, exists=True, file_okay=False, help="SceneVerse root (holding ScanNet/)."),
    frame_skip: int = typer.Option(1, min=1, help="Keep every k-th frame of each .sens."),
    workers: int = typer.Option(1, min=1, help="Scenes ingested in parallel."),
    split: Optional[str] = typer.Option(None, help="Only scenes of this split (train|val|test)."),
    scene: Optional[List[str]] = typer.Option(None, help="Only these scene ids (repeatable)."),
    labels_tsv: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, help="scannetv2-labels.combined.tsv (default: found beside scans/)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List the raw files each scene needs and the estimated output size; write nothing."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
    engine: Engine = typer.Option(Engine.local, help=ENGINE_HELP),
    ray_address: Optional[str] = typer.Option(None, help=RAY_ADDRESS_HELP),
) -> None:
    """Ingest ScanNet v2 scans (+ ScanRefer / SceneVerse language)."""
    from pipelines.scannet import Options

    options = Options(frame_skip=frame_skip, labels_tsv=str(labels_tsv) if labels_tsv else None)
    _run_ingest("scannet", scans_dir, out, options, scanrefer=scanrefer, sceneverse=sceneverse, scenes=scene,
                split=split, workers=workers, dry_run=dry_run, progress=progress, engine=engine, ray_address=ray_address)


@ingest_app.command("structured3d")
def ingest_structured3d(
    root: Path = typer.Argument(..., exists=True, file_okay=False, help="Folder holding scene_XXXXX/ (or its Structured3D/ parent)."),
    out: Optional[Path] = typer.Option(None, "--out"),
    sceneverse: Optional[Path] = typer.Option(None, exists=True, file_okay=False, help="SceneVerse root (holding Structured3D/)."),
    views: str = typer.Option("perspective,panorama", help="Which renderings to ingest."),
    voxel_size: float = typer.Option(0.05, help="Voxel size (m) of the fused point cloud."),
    errata: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, help="metadata/errata.txt (default: found beside the data)."),
    workers: int = typer.Option(1, min=1), split: Optional[str] = typer.Option(None), scene: Optional[List[str]] = typer.Option(None),
    dry_run: bool = typer.Option(False, "--dry-run"), progress: bool = typer.Option(True),
    engine: Engine = typer.Option(Engine.local, help=ENGINE_HELP), ray_address: Optional[str] = typer.Option(None, help=RAY_ADDRESS_HELP),
) -> None:
    """Ingest Structured3D scenes (+ SceneVerse language)."""
    from pipelines.structured3d import Options

    chosen = tuple(v.strip() for v in views.split(",") if v.strip())
    options = Options(views=chosen, voxel_size=voxel_size, errata=str(errata) if errata else None)
    _run_ingest("structured3d", root, out, options, sceneverse=sceneverse, scenes=scene, split=split,
                workers=workers, dry_run=dry_run, progress=progress, engine=engine, ray_address=ray_address)


@ingest_app.command("hm3d")
def ingest_hm3d(
    root: Path = typer.Argument(..., exists=True, file_okay=False, help="Folder holding NNNNN-<id>/ scene folders (or the release folders)."),
    out: Optional[Path] = typer.Option(None, "--out"),
    sceneverse: Optional[Path] = typer.Option(None, exists=True, file_okay=False, help="SceneVerse root (holding HM3D/)."),
    crosswalk: Optional[Path] = typer.Option(None, exists=True, file_okay=False, help="SceneVerse HM3D_tgtID2objID/ folder."),
    views_per_scene: int = typer.Option(4, min=1, help="12-view panoramas rendered per scene."),
    size: str = typer.Option("640x480", help="Rendered view resolution."),
    seed: int = typer.Option(0), workers: int = typer.Option(1, min=1), split: Optional[str] = typer.Option(None),
    scene: Optional[List[str]] = typer.Option(None), dry_run: bool = typer.Option(False, "--dry-run"), progress: bool = typer.Option(True),
    engine: Engine = typer.Option(Engine.local, help=ENGINE_HELP), ray_address: Optional[str] = typer.Option(None, help=RAY_ADDRESS_HELP),
) -> None:
    """Ingest HM3D-Semantics scenes: sampled instance points and ray-cast RGB-D panoramas (no habitat-sim needed)."""
    from pipelines.hm3d import Options

    width, height = parse_size(size)
    options = Options(views_per_scene=views_per_scene, width=width, height=height, seed=seed,
                      crosswalk_dir=str(crosswalk) if crosswalk else None)
    _run_ingest("hm3d", root, out, options, sceneverse=sceneverse, scenes=scene, split=split,
                workers=workers, dry_run=dry_run, progress=progress, engine=engine, ray_address=ray_address)


# ---- catalog / info / validate --------------------------------------------------------------------
@catalog_app.command("rebuild")
def catalog_rebuild(dataset: Path = typer.Argument(..., exists=True, file_okay=False)) -> None:
    """Recreate manifest.json and catalog.duckdb from the shards alone."""
    from g3dlf_data.catalog import build_catalog

    typer.echo(f"rebuilt {build_catalog(dataset)}")


@app.command()
def info(dataset: Path = typer.Argument(..., exists=True, file_okay=False), as_json: bool = typer.Option(False, "--json")) -> None:
    """Counts, sizes, sources and conventions of a dataset."""
    from g3dlf_data.validate import dataset_info

    data = dataset_info(dataset)
    if as_json:
        typer.echo(json.dumps(data, indent=1))
        return
    typer.echo(f"dataset {data['dataset']}  (schema v{data['schema_version']}, {data['bytes'] / 1e6:.1f} MB)")
    for source, c in data["sources"].items():
        typer.echo(f"  {source}: {c['scenes']} scenes, {c['frames']} frames ({c['valid_frames']} with valid pose), "
                   f"{c['points']} points, {c['instances']} instances, {c['descriptions']} descriptions")
    for d in data["descriptions"]:
        typer.echo(f"  {d['count']:>8}  {d['granularity']:<15} {d['source']}")
    typer.echo("conventions:")
    for key, value in data["conventions"].items():
        typer.echo(f"  {key}: {value}")
    typer.echo(f"scenes: {', '.join(data['scenes'][:20])}{' ...' if len(data['scenes']) > 20 else ''}")


@app.command()
def validate(dataset: Path = typer.Argument(..., exists=True, file_okay=False),
             checksums: bool = typer.Option(True, help="Verify every file's sha256 (reads all bytes)."),
             reprojection: bool = typer.Option(True, help="Re-project instance points into sampled frames and check agreement."),
             sample_frames: int = typer.Option(8, min=1, help="Frames per scene for the re-projection check.")) -> None:
    """Check checksums, schemas, referential integrity and frame/point agreement; exit 1 on any problem."""
    from g3dlf_data.validate import validate_dataset

    result = validate_dataset(dataset, checksums=checksums, reprojection=reprojection, sample_frames=sample_frames)
    for row in result.reprojection:
        if row["pixels_compared"]:
            typer.echo(f"re-projection {row['scene_id']}: {row['measure']} agreement {row['agreement']:.3f} over {row['frames_checked']} frame(s)")
    for w in result.warnings:
        typer.echo(f"warning: {w}")
    for p in result.problems:
        typer.echo(f"PROBLEM: {p}")
    typer.echo(("OK" if result.ok else "FAILED") + ": " + ", ".join(f"{n} {k}" for k, n in result.checked.items()))
    if not result.ok:
        raise typer.Exit(1)


# ---- query-region ---------------------------------------------------------------------------------
@app.command("query-region")
def query_region(
    dataset: Path = typer.Argument(..., exists=True, file_okay=False),
    scene: str = typer.Option(..., help="Scene id."),
    point: Optional[Tuple[float, float, float]] = typer.Option(None, help="Sphere centre X Y Z (world frame, metres)."),
    radius: float = typer.Option(1.0, help="Sphere radius in metres (with --point)."),
    box: Optional[Tuple[float, float, float, float, float, float]] = typer.Option(None, help="XMIN YMIN ZMIN XMAX YMAX ZMAX."),
    frame: Optional[int] = typer.Option(None, help="Frame index: instances visible in that camera view."),
    bev: Optional[Tuple[float, float]] = typer.Option(None, help="BEV window centre X Y."),
    size: float = typer.Option(16.8, help="BEV window side in metres."),
    yaw: float = typer.Option(0.0, help="BEV window rotation in radians."),
    granularity: Optional[List[str]] = typer.Option(None, help="object_caption | referral | scene_caption (repeatable)."),
    source: Optional[List[str]] = typer.Option(None, help="Description source, e.g. scanrefer (repeatable)."),
    min_points: int = typer.Option(1, min=1, help="Points an instance needs inside the region to count."),
    fmt: OutputFormat = typer.Option(OutputFormat.table, "--format"),
    max_texts: int = typer.Option(3, help="Descriptions shown per instance in table format."),
    png: Optional[Path] = typer.Option(None, "--png", dir_okay=False, help="Also draw the scene's BEV with the matched instances highlighted."),
) -> None:
    """Which instances are near a point / inside a box / seen in a view / inside a BEV window, and what is said about them."""
    chosen = [name for name, value in (("--point", point), ("--box", box), ("--frame", frame), ("--bev", bev)) if value is not None]
    if len(chosen) != 1:
        raise typer.BadParameter("give exactly one of --point, --box, --frame, --bev" + (f" (got {', '.join(chosen)})" if chosen else ""))
    from g3dlf_data.query import RegionQueries

    filters = dict(granularity=granularity or None, source=source or None, min_points=min_points)
    with RegionQueries(dataset) as q:
        if point is not None:
            result = q.near_point(scene, point, radius, **filters)
        elif box is not None:
            result = q.in_box(scene, box[:3], box[3:], **filters)
        elif frame is not None:
            result = q.in_view(scene, frame, **filters)
        else:
            result = q.in_bev(scene, bev[0], bev[1], size=size, yaw=yaw, **filters)
    typer.echo(format_result(result, fmt, max_texts))
    if png is not None:
        from g3dlf_data.pictures import draw_region_result

        typer.echo(f"picture: {draw_region_result(dataset, result, png)}", err=True)


def format_result(result, fmt: OutputFormat, max_texts: int = 3) -> str:
    if fmt is OutputFormat.json:
        return json.dumps(result.to_json(), indent=1)
    if fmt is OutputFormat.csv:
        import csv
        import io

        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(["scene_id", "instance_id", "category", "nyu40_id", "points_in_region", "point_count",
                         "description_id", "granularity", "source", "text"])
        for h in result.instances:
            base = [result.scene_id, h.instance_id, h.category, h.nyu40_id, h.points_in_region, h.point_count]
            for d in h.descriptions or [None]:
                writer.writerow(base + ([d["description_id"], d["granularity"], d["source"], d["text"]] if d else ["", "", "", ""]))
        for d in result.scene_descriptions:
            writer.writerow([result.scene_id, "", "", "", "", "", d["description_id"], d["granularity"], d["source"], d["text"]])
        return buf.getvalue().rstrip("\n")
    region = {k: [round(v, 3) for v in val] if isinstance(val, list) else (round(val, 3) if isinstance(val, float) else val)
              for k, val in result.region.items()}
    lines = [f"{result.scene_id}  {json.dumps(region)}  -> {len(result.instances)} instance(s)"]
    if result.instances:
        lines.append(f"  {'id':>5}  {'category':<20} {'nyu40':>5}  {'points in region':>16}  texts")
    for h in result.instances:
        lines.append(f"  {h.instance_id:>5}  {h.category[:20]:<20} {h.nyu40_id:>5}  {h.points_in_region:>7}/{h.point_count:<8}  {len(h.descriptions)}")
        for d in h.descriptions[:max_texts]:
            lines.append(f"         [{d['granularity']}, {d['source']}] {d['text']}")
    for d in result.scene_descriptions[:max_texts]:
        lines.append(f"  scene: [{d['source']}] {d['text']}")
    return "\n".join(lines)


# ---- demo -----------------------------------------------------------------------------------------
@app.command()
def demo(out: Path = typer.Option(Path("demo_out"), help="Working folder for the demo."),
         workers: int = typer.Option(2, min=1)) -> None:
    """Synthesise a small release, ingest it with its language, validate, and run one query of each kind."""
    from g3dlf_data.demo import run_demo

    run_demo(out, workers=workers, echo=typer.echo)


def _register_extensions() -> None:
    """Commands that live beside their library modules' CLI glue (export, episodes)."""
    from cli.episode_commands import register as register_episodes
    from cli.export_commands import register as register_export

    register_episodes(app)
    register_export(app)


_register_extensions()


def main() -> None:
    run_app(app)


if __name__ == "__main__":
    main()
