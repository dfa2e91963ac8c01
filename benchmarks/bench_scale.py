"""Cost per scene of every command from 100 to 5,000 scenes: does anything grow faster than the corpus?

In: ``--scenes`` (the corpus sizes, e.g. ``100,1000,5000``). Out: a table per size (seconds, peak RSS, cost
per scene for whole-corpus commands or per call for one-scene commands), the growth exponent between the two
largest sizes (log(t2/t1) / log(n2/n1): 1 = linear; one-scene commands: their cost ratio to the smallest size),
and the verdict on each target of issue 21.

The corpus is built cheaply: ``--templates`` (4) synthetic ScanNet scenes are generated once at the
``--frames`` / image size below, and each corpus scene is a hard link of one template's raw files under a new
scene id (``scene{n:04d}_00``: the raw bytes are the template's, so the ingested shards are real-size, but
nothing is rendered again). Its language replicates the template's records to ``--descriptions`` (200) a
scene, the paper's density: half ScanRefer records, half SceneVerse referrals (``ssg_ref_rel2_template.json``,
with each scene's SceneVerse point cloud and label map linked too, as ``--sceneverse`` reads them), plus
``--vla3d-statements`` (1,000) VLA-3D statements a scene, VLA-3D's ScanNet density (~3,300 a scene on average
in the release), in the release's own per-scene files (the template's object table linked, its statements file
rewritten under the scene's name), ingested with ``--vla3d``. One extra
5,500-frame scene (ScanNet's longest sequence, at a small image size) measures the frame-count dimension: its
frames footer, sampler start-up and ``query-region --frame``.

At ``--bucket-scenes`` (1,000) the dataset is also uploaded to a local S3-API server (moto's, as the tests run
it) and the one-scene commands and the whole-corpus sampler start-up run on its ``s3://`` URI: the requests
each makes are counted (all, those naming another scene's object, LISTs), not only its seconds.

Every command runs as its own process (the CLI exactly as documented, or ``python -c`` for the library calls),
timed wall-clock, with the peak RSS of the process it runs in (``getrusage`` at exit; the ingest driver, not
its workers); ``--repeat`` runs of a one-scene command keep the best.
The baseline is the smallest size of the same run: ratios, not absolute seconds, are the result. On a shared
machine timings are noisy; work counts (files opened, in the tests) are the exact measure.

    python benchmarks/bench_scale.py --scenes 100,1000,5000 [--vla3d-statements 1000] [--bucket-scenes 1000]
        [--work /tmp/bench-scale] [--keep] [--skip-model]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LONG_FRAMES = 5500  # ScanNet's longest sequence (scene0000_00 has 5,578)
ONE_SCENE = "one scene"
WHOLE = "whole corpus"


@dataclass
class Run:
    name: str
    kind: str  # WHOLE | ONE_SCENE
    seconds: float
    rss_mb: float


# ---- corpus ---------------------------------------------------------------------------------------
def make_templates(work: Path, templates: int, frames: int, vla3d_statements: int) -> Path:
    """``templates`` generated ScanNet scenes (once per ``work``), the source every corpus scene links to, with
    their VLA-3D files (``vla3d_statements`` statements a scene)."""
    from g3dlf_data.synth.scannet import write_scannet_release

    raw, done = work / "templates", work / "templates.done"
    wanted = f"{templates} {frames} {vla3d_statements}"
    if not (done.exists() and done.read_text() == wanted):
        shutil.rmtree(raw, ignore_errors=True)
        write_scannet_release(
            raw,
            scenes=templates,
            frames=frames,
            color_size=(160, 120),
            depth_size=(80, 60),
            val_scenes=0,
            vla3d_statements=vla3d_statements or None,
        )
        done.write_text(wanted)
    return raw


def make_long_template(work: Path) -> Path:
    """One `LONG_FRAMES`-frame scene (tiny images: the frame count is what it measures)."""
    from g3dlf_data.synth.scannet import write_scannet_release

    raw, done = work / "long-template", work / "long-template.done"
    if not done.exists():
        shutil.rmtree(raw, ignore_errors=True)
        write_scannet_release(raw, scenes=1, frames=LONG_FRAMES, color_size=(32, 24), depth_size=(16, 12), val_scenes=0)
        done.write_text("ok")
    return raw


SCENEVERSE_SCAN_DATA = ("pcd_with_global_alignment", "instance_id_to_label")
SCENEVERSE_REFERRALS = "ssg_ref_rel2_template.json"


def _records_by_scene(path: Path, key: str) -> dict[str, list[dict]]:
    by_scene: dict[str, list[dict]] = {}
    for record in json.loads(path.read_text()):
        by_scene.setdefault(record[key], []).append(record)
    return by_scene


def link_vla3d_scene(template_dir: Path, out: Path, scene_id: str) -> int:
    """One corpus scene's VLA-3D folder under ``out`` (``VLA-3D/Scannet``): the template's object table linked, its
    statements file written again under the scene's ``scene_name`` (VLA-3D's indented JSON, full size); returns
    the scene's statement count."""
    folder = out / scene_id
    folder.mkdir(parents=True)
    template = template_dir.name
    os.link(template_dir / f"{template}_object_result.csv", folder / f"{scene_id}_object_result.csv")
    text = (template_dir / f"{template}_referential_statements.json").read_text()
    named = text.replace(f'"scene_name": "{template}"', f'"scene_name": "{scene_id}"', 1)
    (folder / f"{scene_id}_referential_statements.json").write_text(named)
    return sum(len(region) - 1 for region in json.loads(text)["regions"].values())


def link_corpus(templates: Path, long_template: Path, out: Path, scenes: int, descriptions: int) -> int:
    """``scenes`` scenes hard-linked from the templates (plus the long one as ``scene9999_00``), with
    ``descriptions`` records a scene (half ScanRefer, half SceneVerse referrals), each scene's SceneVerse scan
    files and VLA-3D folder (when the templates have one) and the split list naming them all. Returns the VLA-3D
    statements of the corpus."""
    shutil.rmtree(out, ignore_errors=True)
    sources = sorted(p for p in (templates / "scans").iterdir() if p.is_dir())
    scanrefer = _records_by_scene(templates / "ScanRefer" / "ScanRefer_filtered.json", "scene_id")
    sceneverse_in = templates / "SceneVerse" / "ScanNet"
    referrals = _records_by_scene(sceneverse_in / "annotations" / "refer" / SCENEVERSE_REFERRALS, "scan_id")
    sceneverse = out / "SceneVerse" / "ScanNet"
    for folder in SCENEVERSE_SCAN_DATA:
        (sceneverse / "scan_data" / folder).mkdir(parents=True)
    ids = [f"scene{n:04d}_00" for n in range(scenes)] + ["scene9999_00"]
    scans = out / "scans"
    annotations, sceneverse_records = [], []
    vla3d_in, vla3d_statements = templates / "VLA-3D" / "Scannet", 0
    for n, scene_id in enumerate(ids):
        source = (long_template / "scans" / "scene0000_00") if n == scenes else sources[n % len(sources)]
        folder = scans / scene_id
        folder.mkdir(parents=True)
        for file in source.iterdir():
            os.link(file, folder / file.name.replace(source.name, scene_id))
        if n == scenes:
            continue
        for data in SCENEVERSE_SCAN_DATA:
            os.link(
                sceneverse_in / "scan_data" / data / f"{source.name}.pth",
                sceneverse / "scan_data" / data / f"{scene_id}.pth",
            )
        if vla3d_in.is_dir():
            vla3d_statements += link_vla3d_scene(vla3d_in / source.name, out / "VLA-3D" / "Scannet", scene_id)
        template, template_referrals = scanrefer[source.name], referrals[source.name]
        for i in range(descriptions // 2):
            annotations.append({**template[i % len(template)], "scene_id": scene_id, "ann_id": str(i)})
        for i in range(descriptions - descriptions // 2):
            r = template_referrals[i % len(template_referrals)]
            sceneverse_records.append({**r, "scan_id": scene_id, "item_id": f"ssg_ref_rel2_template_{scene_id}_{i}"})
    (sceneverse / "annotations" / "refer").mkdir(parents=True)
    (sceneverse / "annotations" / "refer" / SCENEVERSE_REFERRALS).write_text(json.dumps(sceneverse_records))
    for name in ("scannetv2-labels.combined.tsv",):
        os.link(templates / name, out / name)
    split_dir = out / "Tasks" / "Benchmark"
    split_dir.mkdir(parents=True)
    (split_dir / "scannetv2_train.txt").write_text("\n".join(ids) + "\n")
    for split in ("val", "test"):
        (split_dir / f"scannetv2_{split}.txt").write_text("")
    (out / "ScanRefer").mkdir()
    (out / "ScanRefer" / "ScanRefer_filtered.json").write_text(json.dumps(annotations))
    return vla3d_statements


# ---- running --------------------------------------------------------------------------------------
TIME = "/usr/bin/time"  # GNU time: the small parent each command is started from
RSS_PRELUDE = (  # first lines of every command's code: its own peak RSS (children not counted) into a file
    "import atexit, os, resource\n"
    "atexit.register(lambda: open(os.environ['BENCH_RSS_FILE'], 'w')"
    ".write(str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)))\n"
)


def run(name: str, kind: str, argv: list[str], cwd: Path, repeat: int = 1, extra_env: dict | None = None) -> Run:
    """``argv`` (``python -c CODE ...``) as a child process, best of ``repeat``: wall seconds and the peak RSS
    of the process the command runs in (the ingest driver, not its workers). The command is started by GNU
    time, not forked from this process: Linux carries a process's peak RSS over ``exec``, so a child of this
    (large) process would report at least this process's peak."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "G3DLF_DATA_CACHE": str(cwd / "cache"), **(extra_env or {})}
    argv = [*argv[:2], RSS_PRELUDE + argv[2], *argv[3:]]
    best: Run | None = None
    for _ in range(repeat):
        with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
            rss_file, err_file = Path(tmp) / "rss", Path(tmp) / "stderr"
            start = time.perf_counter()
            with open(err_file, "wb") as err:
                done = subprocess.run(
                    [TIME, "-f", "%M", "-o", str(Path(tmp) / "tree"), *argv],
                    cwd=cwd,
                    env={**env, "BENCH_RSS_FILE": str(rss_file)},
                    stdout=subprocess.DEVNULL,
                    stderr=err,
                )
            seconds = time.perf_counter() - start
            if done.returncode != 0:
                raise SystemExit(f"{name} failed ({' '.join(argv)}):\n{err_file.read_text(errors='replace')[-3000:]}")
            result = Run(name, kind, seconds, int(rss_file.read_text()) / 1024)
        best = result if best is None or result.seconds < best.seconds else best
    assert best is not None
    return best


def python(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def cli(tool: str, *args: str) -> list[str]:
    module = {"g3dlf-data": "cli.data", "g3dlf": "cli.model"}[tool]
    return [
        sys.executable,
        "-c",
        f"import sys; from {module} import main; sys.argv = ['{tool}', *sys.argv[1:]]; main()",
        *args,
    ]


SAMPLER_START = """
import time
from g3dlf_data.training.episodes import EpisodeConfig, EpisodeSampler
s = EpisodeSampler({dataset!r}, EpisodeConfig(episodes_per_scene=1){scenes})
s.episode(0)
"""
LOADER_START = """
from g3dlf_data.training.episodes import EpisodeConfig
from g3dlf_data.training.loader import make_loader
loader = make_loader({dataset!r}, EpisodeConfig(episodes_per_scene=1), num_workers=2)
next(iter(loader))
"""
REGION_FIRST = """
from g3dlf_data.regions.queries import RegionQueries
with RegionQueries({dataset!r}) as q:
    q.near_point({scene!r}, (0.0, 0.0, 0.5), 1.0)
"""
FOOTER = """
from g3dlf_data.dataset.reader import DatasetReader
DatasetReader({dataset!r}).frame_parts({scene!r})
"""


SCENE, LONG_SCENE = "scene0001_00", "scene9999_00"  # a template-linked scene; the 5,500-frame one


def one_scene_commands(d: str, work: Path) -> list[tuple[str, list[str]]]:
    """(name, argv) of every command that touches one scene, on the dataset at ``d`` (a folder or s3:// URI)."""
    scene, long_scene = SCENE, LONG_SCENE
    commands = [
        ("query-region --point", cli("g3dlf-data", "query-region", d, "--scene", scene, "--point", "0", "0", "0.5")),
        (
            "query-region --box",
            cli("g3dlf-data", "query-region", d, "--scene", scene, "--box", "-1", "-1", "0", "1", "1", "2"),
        ),
        ("query-region --frame", cli("g3dlf-data", "query-region", d, "--scene", scene, "--frame", "3")),
        ("query-region --bev", cli("g3dlf-data", "query-region", d, "--scene", scene, "--bev", "0", "0")),
        ("RegionQueries open + 1st query", python(REGION_FIRST.format(dataset=d, scene=scene))),
        (
            "sampler start + 1st episode (1 scene)",
            python(SAMPLER_START.format(dataset=d, scenes=f", scene_ids=[{scene!r}]")),
        ),
        (
            "render-episode",
            cli("g3dlf-data", "render-episode", d, "--scene", scene, "--out", str(work / "episode.png")),
        ),
        ("view", cli("g3dlf-data", "view", d, "--scene", scene, "--out", str(work / "scene.rrd"), "--no-progress")),
        (f"{LONG_FRAMES}-frame scene: footer", python(FOOTER.format(dataset=d, scene=long_scene))),
        (
            f"{LONG_FRAMES}-frame scene: sampler start",
            python(SAMPLER_START.format(dataset=d, scenes=f", scene_ids=[{long_scene!r}]")),
        ),
        (
            f"{LONG_FRAMES}-frame scene: query-region --frame",
            cli("g3dlf-data", "query-region", d, "--scene", long_scene, "--frame", "5000"),
        ),
    ]
    model = work / "model"
    if model.exists():  # exported by `measure` from its `g3dlf train` run
        query = ("query", d, "--scene", scene, "--model", str(model), "--text", "chair", "--frame", "3")
        commands.append(("g3dlf query --frame", cli("g3dlf", *query, "--out", str(work / "heat.png"))))
    return commands


def measure(work: Path, raw: Path, scenes: int, repeat: int, skip_model: bool) -> list[Run]:
    """Every command on the corpus of ``scenes`` scenes at ``raw``; the dataset goes to ``work/dataset``."""
    ds = work / "dataset"
    for folder in (ds, work / "cache", work / "model"):
        shutil.rmtree(folder, ignore_errors=True)
    d = str(ds)
    sr = str(raw / "ScanRefer" / "ScanRefer_filtered.json")
    language = ("--scanrefer", sr, "--sceneverse", str(raw / "SceneVerse"))
    if (raw / "VLA-3D").is_dir():
        language += ("--vla3d", str(raw / "VLA-3D"))
    runs = [
        run(
            "ingest (2 workers)",
            WHOLE,
            cli(
                "g3dlf-data",
                "ingest",
                "scannet",
                str(raw),
                "--out",
                d,
                *language,
                "--workers",
                "2",
                "--no-progress",
            ),
            work,
        ),
        run(
            "ingest no-op rerun",
            WHOLE,
            cli(
                "g3dlf-data",
                "ingest",
                "scannet",
                str(raw),
                "--out",
                d,
                *language,
                "--workers",
                "2",
                "--no-progress",
            ),
            work,
        ),
        run("info", WHOLE, cli("g3dlf-data", "info", d), work),
        run("catalog rebuild", WHOLE, cli("g3dlf-data", "catalog", "rebuild", d), work),
        run("validate", WHOLE, cli("g3dlf-data", "validate", d), work),
        run("vocab", WHOLE, cli("g3dlf-data", "vocab", d), work),
        run(
            "training-frames (2 workers)",
            WHOLE,
            cli("g3dlf-data", "training-frames", d, "--workers", "2", "--no-progress"),
            work,
        ),
        *(
            run(
                f"sampler start + 1st episode, {c} cache",
                WHOLE,
                python(SAMPLER_START.format(dataset=d, scenes="")),
                work,
            )
            for c in ("cold", "warm")
        ),
        run("make_loader start + 1st batch, 2 workers", WHOLE, python(LOADER_START.format(dataset=d)), work),
    ]
    if not skip_model:
        train_dir, model = work / "train", work / "model"
        shutil.rmtree(train_dir, ignore_errors=True)
        train = ("train", "--data", d, "--config", "tiny", "--out", str(train_dir), "--steps", "2", "--no-progress")
        runs.append(run("g3dlf train --steps 2 (tiny)", WHOLE, cli("g3dlf", *train), work))
        run("g3dlf export", WHOLE, cli("g3dlf", "export", str(train_dir), "--out", str(model)), work)  # for `query`
    runs += [run(name, ONE_SCENE, argv, work, repeat) for name, argv in one_scene_commands(d, work)]
    return runs


@dataclass
class BucketRun:
    name: str
    seconds: float
    requests: int  # every request the S3-API server answered during the command
    other_scenes: int  # of those, requests naming another scene's object
    listings: int  # LIST requests


SCENE_IN_KEY = re.compile(r"/(scene\d{4}_\d{2})/")


def measure_bucket(work: Path) -> list[BucketRun]:
    """The one-scene commands and the whole-corpus sampler start-up on ``work/dataset`` uploaded to a local
    S3-API server (moto's, the tests' own, on 127.0.0.1), each from an empty local cache except the last:
    seconds and the requests the server answered (those naming another scene's object, LISTs)."""
    from tests.s3_fixtures import RestartableServer, upload_tree

    server = RestartableServer()
    s3 = server.start()
    try:
        s3.client().create_bucket(Bucket="bench")
        uri = upload_tree(s3, work / "dataset", "s3://bench/dataset")
        env = {**s3.env(), "AWS_CONFIG_FILE": str(work / "no-aws-config")}
        commands = [
            *one_scene_commands(uri, work),
            *(
                (
                    f"sampler start + 1st episode, all scenes, {c} cache",
                    python(SAMPLER_START.format(dataset=uri, scenes="")),
                )
                for c in ("cold", "warm")
            ),
        ]
        results = []
        for name, argv in commands:
            if "warm cache" not in name:
                shutil.rmtree(work / "cache", ignore_errors=True)
            start = len(s3.requests)
            seconds = run(name, ONE_SCENE, argv, work, extra_env=env).seconds
            asked = s3.requests[start:]
            scene = LONG_SCENE if name.startswith(f"{LONG_FRAMES}-frame") else SCENE
            named = [m.group(1) for r in asked if (m := SCENE_IN_KEY.search(r.path))]
            others = 0 if "all scenes" in name else sum(s != scene for s in named)
            listings = sum("list-type" in r.query or r.query.startswith("prefix") for r in asked)
            results.append(BucketRun(name, seconds, len(asked), others, listings))
        return results
    finally:
        server.stop()


# ---- report ---------------------------------------------------------------------------------------
def cpu_name() -> str:
    info = Path("/proc/cpuinfo")
    for line in info.read_text().splitlines() if info.exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def per_unit(r: Run, scenes: int) -> float:
    """ms per scene (whole-corpus commands) or ms per call (one-scene commands)."""
    return 1000 * r.seconds / (scenes if r.kind == WHOLE else 1)


def report(results: dict[int, list[Run]]) -> list[str]:
    sizes = sorted(results)
    small, big = sizes[0], sizes[-1]
    prev = sizes[-2] if len(sizes) > 1 else sizes[0]
    lines = [
        f"cpu: {cpu_name()} ({os.cpu_count()} cores, shared); python {platform.python_version()}",
        "per unit: ms a scene (whole corpus) or ms a call (one scene); growth: exponent between the two largest sizes "
        "(whole corpus), cost ratio largest/smallest (one scene)",
        "",
        f"{'command':<44}" + "".join(f"{f'{n} s':>10}{'per unit':>10}{'RSS MB':>8}" for n in sizes) + f"{'growth':>9}",
    ]
    verdicts = []
    for i, first in enumerate(results[small]):
        row = [results[n][i] for n in sizes]
        cells = "".join(f"{r.seconds:>10.2f}{per_unit(r, n):>10.1f}{r.rss_mb:>8.0f}" for r, n in zip(row, sizes))
        a, b = results[prev][i], results[big][i]
        if first.kind == WHOLE and big != prev:
            growth = math.log(b.seconds / a.seconds) / math.log(big / prev)
            text = f"{growth:>8.2f}x"[:-1] + " "
            ok = growth <= 1.1
            verdicts.append(f"  {'ok ' if ok else 'NO '} {first.name}: exponent {growth:.2f} (target <= 1.1)")
        elif first.kind == ONE_SCENE and big != small:
            growth = b.seconds / results[small][i].seconds
            text = f"{growth:>8.2f}x"
            ok = growth <= 1.3
            verdicts.append(
                f"  {'ok ' if ok else 'NO '} {first.name}: {growth:.2f}x the {small}-scene cost (target <= 1.3x)"
            )
        else:
            text = f"{'-':>9}"
        lines.append(f"{first.name:<44}{cells}{text}")
    by_name = {r.name: r for r in results[big]}
    small_names = {r.name: r for r in results[small]}
    if big != small:
        ing_big, ing_small = by_name["ingest (2 workers)"].rss_mb, small_names["ingest (2 workers)"].rss_mb
        verdicts.append(
            f"  {'ok ' if ing_big <= 1.5 * ing_small else 'NO '} ingest peak RSS: {ing_big:.0f} MB at {big} vs "
            f"{ing_small:.0f} MB at {small} = {ing_big / ing_small:.2f}x (target <= 1.5x)"
        )
    noop = per_unit(by_name["ingest no-op rerun"], big)
    verdicts.append(f"  {'ok ' if noop <= 2 else 'NO '} no-op rerun: {noop:.2f} ms a scene at {big} (target <= 2)")
    for cache in ("cold", "warm"):
        start = by_name[f"sampler start + 1st episode, {cache} cache"].seconds
        verdicts.append(
            f"  {'ok ' if start <= 5 else 'NO '} sampler start + 1st episode at {big} scenes, {cache} cache: "
            f"{start:.2f} s (target <= 5 s)"
        )
    tf_big, tf_small = (
        per_unit(r["training-frames (2 workers)"], n) for r, n in ((by_name, big), (small_names, small))
    )
    verdicts.append(
        f"  {'ok ' if tf_big <= 1.1 * tf_small else 'NO '} training-frames per scene: {tf_small:.1f} ms at {small}, "
        f"{tf_big:.1f} ms at {big} ({tf_big / tf_small:.2f}x; target: the same, <= 1.1x)"
    )
    return lines + ["", "targets:"] + verdicts


def bucket_report(runs: list[BucketRun], scenes: int) -> list[str]:
    lines = [
        "",
        f"on a local S3-API server (moto), {scenes} scenes, each command from an empty local cache but the last:",
        f"{'command':<56}{'s':>8}{'requests':>10}{'other scenes':>14}{'LISTs':>7}",
    ]
    lines += [f"{r.name:<56}{r.seconds:>8.2f}{r.requests:>10}{r.other_scenes:>14}{r.listings:>7}" for r in runs]
    one = [r for r in runs if "all scenes" not in r.name]
    ok = all(r.other_scenes == 0 and r.listings == 0 for r in one)
    lines.append(
        f"  {'ok ' if ok else 'NO '} one-scene commands: no request for another scene's object, no LIST "
        f"(most requests: {max(r.requests for r in one)})"
    )
    starts = [r for r in runs if "all scenes" in r.name]
    most = max(r.requests for r in starts)
    lines.append(
        f"  {'ok ' if most < scenes else 'NO '} sampler start-up over all {scenes} scenes: {most} requests "
        f"(target: fewer than one a scene)"
    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", default="100,1000,5000", help="Corpus sizes, comma-separated.")
    parser.add_argument("--templates", type=int, default=4, help="Generated scenes the corpus scenes link to.")
    parser.add_argument("--frames", type=int, default=30, help="Frames of each template scene.")
    parser.add_argument(
        "--descriptions", type=int, default=200, help="Descriptions a scene (half ScanRefer, half SceneVerse)."
    )
    parser.add_argument(
        "--vla3d-statements",
        type=int,
        default=1000,
        help="VLA-3D statements a scene (ingested with --vla3d; 0: none), VLA-3D's ScanNet density.",
    )
    parser.add_argument("--repeat", type=int, default=2, help="Runs of each one-scene command (the best counts).")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench-scale"), help="Working folder (deleted after).")
    parser.add_argument("--keep", action="store_true", help="Keep the working folder.")
    parser.add_argument("--skip-model", action="store_true", help="Leave out `g3dlf train` (issue 20's model side).")
    parser.add_argument(
        "--bucket-scenes",
        type=int,
        default=1000,
        help="At this corpus size also run the one-scene commands and the sampler on a local S3-API server (0: not).",
    )
    args = parser.parse_args()
    sizes = sorted(int(n) for n in args.scenes.split(","))
    args.work.mkdir(parents=True, exist_ok=True)
    try:
        templates = make_templates(args.work, args.templates, args.frames, args.vla3d_statements)
        long_template = make_long_template(args.work)
        results, bucket = {}, []
        for n in sizes:
            start = time.perf_counter()
            raw = args.work / "raw"
            statements = link_corpus(templates, long_template, raw, n, args.descriptions)
            print(
                f"[{n} scenes] corpus linked in {time.perf_counter() - start:.1f} s: {n * args.descriptions:,} "
                f"ScanRefer + SceneVerse descriptions, {statements:,} VLA-3D statements",
                flush=True,
            )
            results[n] = measure(args.work, raw, n, args.repeat, args.skip_model)
            print(f"[{n} scenes] measured in {time.perf_counter() - start:.0f} s", flush=True)
            for r in results[n]:
                print(f"    {r.name:<44}{r.seconds:>9.2f} s {r.rss_mb:>7.0f} MB", flush=True)
            if n == args.bucket_scenes:
                bucket = measure_bucket(args.work)
                print(f"[{n} scenes] measured on the S3-API server in {time.perf_counter() - start:.0f} s", flush=True)
        print("\n".join(report(results)))
        if bucket:
            print("\n".join(bucket_report(bucket, args.bucket_scenes)))
    finally:
        if not args.keep:
            shutil.rmtree(args.work, ignore_errors=True)


if __name__ == "__main__":
    main()
