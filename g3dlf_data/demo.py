"""The bundled demo: synthesise native-format scans, ingest them with their language, validate, query.

Everything runs offline on generated scenes (real datasets are licence-gated), so a new user sees
the whole data path on a fresh machine in about a minute.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable


from g3dlf_data.ingest import LanguageInputs, ingest
from g3dlf_data.query import RegionQueries
from g3dlf_data.validate import dataset_info, validate_dataset


def run_demo(out: Path, *, workers: int = 2, echo: Callable[[str], None] = print) -> Path:
    """Write raw scenes under ``out/raw``, ingest them into ``out/dataset`` and print queries; returns the dataset path."""
    from cli.data import OutputFormat, format_result
    from g3dlf_data.synth.scannet import write_scannet_release

    raw, dataset = out / "raw", out / "dataset"
    shutil.rmtree(out, ignore_errors=True)
    echo(f"1/4 synthesising a ScanNet v2 release (+ ScanRefer, SceneVerse) under {raw}")
    release = write_scannet_release(raw / "scannet", scenes=2, frames=40)
    echo("2/4 ingesting")
    report = ingest("scannet", release.root, dataset, language=LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent),
                    workers=workers)
    echo(report.summary())
    echo("3/4 validating")
    result = validate_dataset(dataset)
    echo(("OK" if result.ok else "FAILED") + ": " + ", ".join(f"{n} {k}" for k, n in result.checked.items()))
    for problem in result.problems:
        echo(f"  PROBLEM: {problem}")
    info = dataset_info(dataset)
    echo(f"   {info['bytes'] / 1e6:.1f} MB in {sum(t['files'] for t in info['tables'].values())} shard files")
    echo("4/4 querying")
    scene = release.scenes[0]
    with RegionQueries(dataset) as q:
        target = scene.objects[len(scene.objects) // 2]
        centre = target.aabb.mean(0)
        valid = [i for i in range(len(scene.aligned_poses)) if i not in scene.invalid_pose_frames]
        cam = scene.aligned_poses[valid[0]][:3, 3]
        queries = [
            (f"--point {centre[0]:.2f} {centre[1]:.2f} {centre[2]:.2f} --radius 0.5", q.near_point(scene.scene_id, centre, 0.5)),
            (f"--box (around the {target.label})", q.in_box(scene.scene_id, target.aabb[0] - 0.05, target.aabb[1] + 0.05)),
            (f"--frame {valid[0]}", q.in_view(scene.scene_id, valid[0])),
            (f"--bev {cam[0]:.2f} {cam[1]:.2f} --size 4 --yaw 0.5",
             q.in_bev(scene.scene_id, float(cam[0]), float(cam[1]), size=4.0, yaw=0.5)),
        ]
        for label, res in queries:
            echo(f"\n$ g3dlf-data query-region {dataset} --scene {scene.scene_id} {label}")
            echo(format_result(res, OutputFormat.table, max_texts=2))
    echo(f"\ndataset ready: {dataset}  (try `g3dlf-data info {dataset}`)")
    return dataset


__all__ = ["run_demo"]
