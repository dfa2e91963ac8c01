"""The bundled demo: synthesise native-format scans, ingest them with their language, validate, query.

Out: ``out/raw`` (ScanNet v2 with ScanRefer, Nr3D, Sr3D, SceneVerse and VLA-3D; Structured3D; HM3D-Semantics) and
``out/dataset``, where ScanNet, Structured3D and HM3D each have a scene in the train split (what `g3dlf demo`
trains on) and ScanNet one in val.

Everything runs offline on generated scenes (real datasets are licence-gated), so a new user sees
the whole data path on a fresh machine in about a minute.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.dataset.validate import dataset_info, validate_dataset
from g3dlf_data.regions.queries import RegionQueries
from g3dlf_data.regions.result_format import format_result
from pipelines.ingest_driver import LanguageInputs, ingest

DEMO_VLA3D_STATEMENTS = 40  # VLA-3D statements a ScanNet scene (the release has thousands; a few show the join)
DEMO_HM3D_NUMBER = 1  # HM3D scenes 0-799 are the train split: every source of the demo has a scene to train on


def run_demo(out: Path, *, workers: int = 2, frames: int = 40, echo: Callable[[str], None] = print) -> Path:
    """Write raw scenes under ``out/raw`` (``frames`` per ScanNet scene), ingest them into ``out/dataset`` and print
    queries; returns the dataset path."""
    from g3dlf_data.synth.hm3d import write_hm3d
    from g3dlf_data.synth.scannet import write_scannet_release
    from g3dlf_data.synth.structured3d import write_structured3d
    from pipelines.sources import hm3d

    raw, dataset = out / "raw", out / "dataset"
    shutil.rmtree(out, ignore_errors=True)
    echo(
        f"1/4 synthesising native-format scans under {raw}: ScanNet v2 (+ ScanRefer, Nr3D, Sr3D, SceneVerse, VLA-3D), "
        "Structured3D, "
        "HM3D-Semantics"
    )
    release = write_scannet_release(raw / "scannet", scenes=2, frames=frames, vla3d_statements=DEMO_VLA3D_STATEMENTS)
    structured3d = write_structured3d(raw / "structured3d", scenes=1)
    habitat = write_hm3d(raw / "hm3d", scenes=1, first_number=DEMO_HM3D_NUMBER)
    echo("2/4 ingesting all three sources into one dataset")
    language = LanguageInputs(
        release.scanrefer_file, release.sceneverse_root.parent, release.referit3d_files, release.vla3d_root
    )
    report = ingest("scannet", release.root, dataset, language=language, workers=workers)
    echo(report.summary())
    echo(ingest("structured3d", structured3d.root, dataset, workers=workers).summary())
    echo(
        ingest(
            "hm3d", habitat.root, dataset, hm3d.Options(views_per_scene=2, width=320, height=240), workers=workers
        ).summary()
    )
    echo("3/4 validating")
    result = validate_dataset(dataset)
    echo(("OK" if result.ok else "FAILED") + ": " + ", ".join(f"{n} {k}" for k, n in result.checked.items()))
    for problem in result.problems:
        echo(f"  PROBLEM: {problem}")
    for row in result.reprojection:
        echo(
            f"   re-projection {row['scene_id']}: {row['measure']} agreement {row['agreement']:.3f} over "
            f"{row['frames_checked']} frames"
        )
    info = dataset_info(dataset)
    echo(f"   {info['bytes'] / 1e6:.1f} MB in {sum(t['files'] for t in info['tables'].values())} shard files")
    echo("4/4 querying one scene of each source")
    reader = DatasetReader(dataset)
    with RegionQueries(dataset) as q:
        for source in ("scannet", "structured3d", "hm3d"):
            scene_id = reader.scene_ids(source=source)[0]
            for label, result in _demo_queries(q, reader, scene_id):
                echo(f"\n$ g3dlf-data query-region {dataset} --scene {scene_id} {label}")
                echo(format_result(result, "table", max_texts=2))
    echo(f"\ndataset ready: {dataset}  (try `g3dlf-data info {dataset}`)")
    return dataset


__all__ = ["run_demo"]


def _demo_queries(q: RegionQueries, reader: DatasetReader, scene_id: str):
    """A point, box, view and BEV query around the scene's largest furniture-like instance."""
    instances = [
        i for i in reader.instances(scene_id) if i["category"] not in ("wall", "floor", "ceiling") and i["point_count"]
    ]
    target = max(instances, key=lambda i: i["point_count"])
    centre = [round(target[c], 2) for c in ("cx", "cy", "cz")]
    lo = [round(target[c] - 0.05, 2) for c in ("xmin", "ymin", "zmin")]
    hi = [round(target[c] + 0.05, 2) for c in ("xmax", "ymax", "zmax")]
    yield f"--point {' '.join(map(str, centre))} --radius 0.5", q.near_point(scene_id, centre, 0.5)
    yield f"--box {' '.join(map(str, lo + hi))}", q.in_box(scene_id, lo, hi)
    frames = reader.frames(scene_id)
    pinhole = [
        r for r in range(len(frames)) if frames.pose_valid[r] and frames.table["camera_model"][r].as_py() == "pinhole"
    ]
    if pinhole:
        row = pinhole[0]
        x, y = (round(float(v), 2) for v in frames.camera_to_world[row][:2, 3])
        yield f"--frame {frames.frame_index[row]}", q.in_view(scene_id, int(frames.frame_index[row]))
        yield f"--bev {x} {y} --size 4 --yaw 0.5", q.in_bev(scene_id, x, y, size=4.0, yaw=0.5)
