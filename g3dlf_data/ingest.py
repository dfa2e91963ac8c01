"""The ingest driver: raw release files of one source -> a dataset directory (shards, manifest, catalog, report).

Scenes are independent work units run in parallel worker processes (``spawn``, so it is safe
with any library state) or as Ray tasks on a cluster (`g3dlf_data.ray_engine`); one worker runs them in
this process, finishing each scene (its parts' last uploads or fsyncs, then its marker) on a thread
while it reads the next. Each scene is
written atomically with a completion marker; a rerun after a crash or Ctrl-C skips the scenes
already complete (same settings) and redoes the rest, so the final dataset is identical to an
uninterrupted run. Language annotations (ScanRefer, Nr3D / Sr3D, SceneVerse) are read once here,
joined to each scene's instances, and every record that names an unknown scene, object or anchor
is reported.

``root``, the annotation files and ``out`` may each be a local path or an ``s3://`` URI (see
`g3dlf_data.storage`). A local dataset is locked against a second concurrent ingest; object storage
has no lock primitive pyarrow can use (no conditional PUT), so one ingest at a time per dataset prefix
is the user's rule there (README, "Object storage").
"""

from __future__ import annotations

import difflib
import fcntl
import hashlib
import importlib
import json
import multiprocessing
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

from g3dlf_data.catalog import build_catalog
from g3dlf_data.errors import DatasetError, G3dlfError, MissingInput, SceneSkipped
from g3dlf_data.manifest import read_markers, write_manifest
from g3dlf_data.report import IngestReport, ReportEntry, SceneReport
from g3dlf_data.scene import Description, Scene
from g3dlf_data import shards
from g3dlf_data.shards import FRAMES_PER_ROW_GROUP, SceneWrite
from g3dlf_data.storage import MissingObjectError, S3Path, StorageError, StoragePath, as_path, list_files, translate_errors

SOURCES = ("scannet", "structured3d", "hm3d")
ENGINES = ("local", "ray")
T = TypeVar("T")


def pipeline_module(source: str):
    if source not in SOURCES:
        raise DatasetError(f"unknown source {source!r}; choose one of {', '.join(SOURCES)}")
    return importlib.import_module(f"pipelines.{source}")


@dataclass
class LanguageInputs:
    """Annotation files to join to the scans (any may be absent): a ScanRefer JSON, ReferIt3D CSVs
    (``nr3d.csv``, ``sr3d*.csv``, any number) and a SceneVerse root."""

    scanrefer: StoragePath | None = None
    sceneverse: StoragePath | None = None
    referit3d: tuple[StoragePath, ...] = ()

    def __post_init__(self) -> None:
        self.scanrefer = None if self.scanrefer is None else as_path(self.scanrefer)
        self.sceneverse = None if self.sceneverse is None else as_path(self.sceneverse)
        self.referit3d = tuple(as_path(p) for p in self.referit3d)

    def identity(self) -> dict:
        """Names and sizes of the inputs: enough to tell a rerun with other annotations from a resume."""
        out = {}
        for name in ("scanrefer", "sceneverse"):
            path = getattr(self, name)
            if path is not None:
                files = [path] if path.is_file() else list_files(path)
                out[name] = [[p.name, p.stat().st_size] for p in files if p.suffix in (".json", ".jsonl", ".pth", ".csv")]
        if self.referit3d:
            out["referit3d"] = [[p.name, p.stat().st_size] for p in self.referit3d]
        return out


def load_language(source: str, language: LanguageInputs, root: StoragePath, options: Any, report: SceneReport) -> dict[str, list[Description]]:
    """All descriptions of the given annotation files, keyed by our scene id."""
    by_scene: dict[str, list[Description]] = {}
    pipeline = pipeline_module(source)
    if language.scanrefer is not None:
        if source != "scannet":
            raise DatasetError("--scanrefer annotates ScanNet scenes only; drop it for this source")
        from pipelines.scanrefer import read_scanrefer

        for scene_id, items in read_scanrefer(language.scanrefer, report).items():
            by_scene.setdefault(scene_id, []).extend(items)
    if language.referit3d:
        if source != "scannet":
            raise DatasetError("--referit3d (Nr3D / Sr3D) annotates ScanNet scenes only; drop it for this source")
        from pipelines.scanrefer import read_referit3d_csv

        for path in language.referit3d:
            for scene_id, items in read_referit3d_csv(path, report).items():
                by_scene.setdefault(scene_id, []).extend(items)
    if language.sceneverse is not None:
        from pipelines.sceneverse import read_sceneverse_language

        dataset = {"scannet": "ScanNet", "structured3d": "Structured3D", "hm3d": "HM3D"}[source]
        by_scan = read_sceneverse_language(language.sceneverse, dataset, report)
        if hasattr(pipeline, "sceneverse_join"):  # sources whose SceneVerse scan/object ids differ from ours
            by_scan = pipeline.sceneverse_join(by_scan, root, options, report)
        for scene_id, items in by_scan.items():
            by_scene.setdefault(scene_id, []).extend(items)
    return by_scene


def join_descriptions(scene: Scene, descriptions: list[Description], report: SceneReport) -> list[Description]:
    """Keep descriptions whose target (and anchors) are instances of the scene; report the rest."""
    known = {i.instance_id for i in scene.instances}
    kept: list[Description] = []
    seen: set[str] = set()
    unknown: dict[str, int] = {}
    for d in descriptions:
        if d.description_id in seen:
            report.skip("annotation", "duplicate_description", d.source, detail=d.description_id)
            continue
        if d.instance_id is not None and d.instance_id not in known:
            unknown[d.source] = unknown.get(d.source, 0) + 1
            continue
        missing = [a for a in d.anchor_instance_ids if a not in known]
        if missing:
            report.flag("annotation", "unknown_anchor", d.source, detail=f"{d.description_id}: anchors {missing} dropped")
            d.anchor_instance_ids = [a for a in d.anchor_instance_ids if a in known]
        seen.add(d.description_id)
        kept.append(d)
    for source, count in sorted(unknown.items()):
        report.skip("annotation", "unknown_object", source, count=count,
                    detail=f"target instance not among the scene's {len(known)} annotated instances")
    return kept


LEGACY_FRAMES_PER_ROW_GROUP = 8  # the default before 1 (fingerprints of that time do not record it)


def options_fingerprint(source: str, options: Any, language: LanguageInputs,
                        frames_per_row_group: int = FRAMES_PER_ROW_GROUP) -> str:
    settings = {"source": source, "options": asdict(options) if is_dataclass(options) else {}, "language": language.identity()}
    if frames_per_row_group != LEGACY_FRAMES_PER_ROW_GROUP:  # absent for the old 8-frame layout, whose datasets keep
        settings["frames_per_row_group"] = frames_per_row_group  # resuming at 8; any other layout rewrites their scenes
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class SceneTask:
    source: str
    root: str
    scene_id: str
    options: Any
    descriptions: list[Description]
    out: str
    fingerprint: str
    sceneverse: str | None = None
    frames_per_row_group: int = FRAMES_PER_ROW_GROUP


@dataclass
class SceneOutcome:
    scene_id: str
    status: str  # "written" | "failed" | "skipped" (on purpose, e.g. errata)
    entries: list[ReportEntry] = field(default_factory=list)
    message: str = ""
    frames: int = 0


def ingest_scene(task: SceneTask) -> SceneOutcome:
    """Read, join and write one scene (runs in a worker process)."""
    return finish_scene(task, start_scene(task))


def start_scene(task: SceneTask) -> SceneWrite | SceneOutcome:
    """Read and join one scene and write its rows (`shards.start_scene`); a scene that failed or was skipped
    comes back as its outcome."""
    report = SceneReport(task.scene_id)

    def write_rows() -> SceneWrite:
        pipeline = pipeline_module(task.source)
        scene = pipeline.read_scene(as_path(task.root), task.scene_id, task.options, report)
        scene.descriptions = join_descriptions(scene, task.descriptions, report)
        if task.sceneverse and task.source == "scannet":
            check_sceneverse_points(as_path(task.sceneverse), scene, report)
        return shards.start_scene(as_path(task.out), scene, report.entries, fingerprint=task.fingerprint,
                                  frames_per_row_group=task.frames_per_row_group)

    return _scene_step(task, report.entries, write_rows)


def finish_scene(task: SceneTask, started: SceneWrite | SceneOutcome) -> SceneOutcome:
    """Close, commit and mark a scene `start_scene` wrote (`SceneWrite.finish`); its outcome."""
    if isinstance(started, SceneOutcome):
        return started
    marker = _scene_step(task, started.report_entries, started.finish)
    if isinstance(marker, SceneOutcome):
        return marker
    frames = sum(f["rows"] for f in marker["files"] if f["table"] == "frames")
    return SceneOutcome(task.scene_id, "written", started.report_entries, frames=frames)


def _scene_step(task: SceneTask, entries: list[ReportEntry], step: Callable[[], T]) -> T | SceneOutcome:
    """``step()``, with a scene's own errors as its outcome; errors of the store itself (unreachable, access
    denied, no bucket) stop the run."""
    try:
        with translate_errors(as_path(task.out)):  # pyarrow's S3 errors as one-line StorageErrors
            return step()
    except SceneSkipped as err:
        return SceneOutcome(task.scene_id, "skipped", entries, str(err))
    except MissingObjectError as err:  # a raw file missing on the store: this scene's problem
        return SceneOutcome(task.scene_id, "failed", entries, str(err))
    except StorageError:  # the store itself failed: stop the run
        raise
    except G3dlfError as err:
        return SceneOutcome(task.scene_id, "failed", entries, str(err))


def check_sceneverse_points(sceneverse: StoragePath, scene: Scene, report: SceneReport) -> None:
    """Cross-check SceneVerse's ScanNet point cloud ids and labels against ours (reported, never fatal)."""
    from pipelines.sceneverse import check_scannet_crosswalk, read_sceneverse_scan

    try:
        scan = read_sceneverse_scan(sceneverse, "ScanNet", scene.scene_id)
    except MissingInput:
        report.flag("scene", "no_sceneverse_scan", sceneverse, detail="no SceneVerse point cloud for this scene")
        return
    check_scannet_crosswalk(scan, scene.instances, report, str(sceneverse))


@contextmanager
def dataset_lock(out: StoragePath) -> Iterator[None]:
    """One ingest at a time per dataset directory (a second one would race on the same scenes).

    Object storage: nothing to lock with (see the module docstring); one writer per prefix.
    """
    if isinstance(out, S3Path):
        yield
        return
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".ingest.lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetError(f"{out}: another ingest is writing to this dataset; wait for it to finish") from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def select_scenes(source: str, root: StoragePath, options: Any, scenes: list[str] | None, split: str | None) -> list[str]:
    pipeline = pipeline_module(source)
    found = pipeline.discover_scenes(root, options)
    if not found:
        raise DatasetError(f"{root}: no {source} scenes found; point the command at the release root (see README, 'Raw files needed')")
    if scenes:
        unknown = [s for s in scenes if s not in found]
        if unknown:
            near = {s: difflib.get_close_matches(s, found, n=3) for s in unknown}
            raise DatasetError(f"{root}: scene(s) not found: " + "; ".join(f"{s} (near: {', '.join(m) or 'none'})" for s, m in near.items()))
        found = [s for s in found if s in scenes]
    if split:
        if not hasattr(pipeline, "scene_split"):
            raise DatasetError(f"--split is not supported for {source}")
        found = [s for s in found if pipeline.scene_split(root, s, options) == split]
        if not found:
            raise DatasetError(f"{root}: no {source} scenes in split {split!r}")
    return found


@dataclass
class DryRunScene:
    scene_id: str
    files: list[tuple[str, int]]  # (path relative to root, bytes)
    estimated_output_bytes: int


def dry_run(source: str, root: str | Path | S3Path, options: Any, *, scenes: list[str] | None = None, split: str | None = None) -> list[DryRunScene]:
    """Which raw files ingest would read per scene, and the estimated output size; writes nothing."""
    return [plan_scene(source, root, scene_id, options) for scene_id in select_scenes(source, root, options, scenes, split)]


def plan_scene(source: str, root: str | Path | S3Path, scene_id: str, options: Any) -> DryRunScene:
    """The raw files (with sizes) one scene's ingest reads, and its estimated output size."""
    pipeline = pipeline_module(source)
    root = as_path(root)
    paths = pipeline.required_files(root, scene_id, options)
    files = [(str(p.relative_to(root)) if p.is_relative_to(root) else str(p), p.stat().st_size if p.exists() else -1) for p in paths]
    estimate = getattr(pipeline, "estimate_output_bytes", None)
    total = estimate(root, scene_id, options) if estimate else sum(max(size, 0) for _, size in files)
    return DryRunScene(scene_id, files, int(total))


def ingest(source: str, root: str | Path | S3Path, out: str | Path | S3Path, options: Any = None, *,
           language: LanguageInputs | None = None, scenes: list[str] | None = None, split: str | None = None,
           workers: int = 1, progress: bool = True, engine: str = "local", ray_address: str | None = None,
           frames_per_row_group: int = FRAMES_PER_ROW_GROUP) -> IngestReport:
    """Ingest every selected scene of ``source`` under ``root`` into the dataset ``out``.

    Returns the run's report (also written to ``out/reports``). Scene-level failures do not stop
    the run; they are listed in ``report.scenes_failed`` and nothing of those scenes is left behind.
    ``engine`` runs the scenes in local worker processes ("local", ``workers`` of them) or as Ray
    tasks ("ray", on the cluster at ``ray_address``, or a local one of ``workers`` CPUs when None);
    either way this process alone writes the manifest, report and catalog. ``frames_per_row_group``
    is the frames table's read unit: every frame read fetches its whole row group, so 1 suits training
    from object storage (README, "Object storage") at some ingest cost.
    """
    if engine not in ENGINES:
        raise DatasetError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    if frames_per_row_group < 1:
        raise DatasetError(f"frames per row group must be at least 1, not {frames_per_row_group}")
    if engine == "ray":
        from g3dlf_data.ray_engine import preflight

        preflight(ray_address)  # Ray missing or the cluster unreachable: say so before the dataset is touched
    root, out = as_path(root), as_path(out)
    pipeline = pipeline_module(source)
    options = options if options is not None else pipeline.Options()
    language = language or LanguageInputs()
    selected = select_scenes(source, root, options, scenes, split)
    report = IngestReport(source)
    file_report = SceneReport("")
    by_scene = load_language(source, language, root, options, file_report)
    all_found = set(pipeline.discover_scenes(root, options))
    for scene_id, items in sorted(by_scene.items()):
        if scene_id not in all_found:
            near = difflib.get_close_matches(scene_id, sorted(all_found), n=1)
            sources = sorted({d.source for d in items})
            file_report.entries.append(ReportEntry(scene_id, "annotation", "skipped", "unknown_scene", ",".join(sources),
                                                   len(items), f"no such scan under the ingest root (near: {near[0] if near else 'none'})"))
    report.add(file_report)
    fingerprint = options_fingerprint(source, options, language, frames_per_row_group)

    with dataset_lock(out):
        done = read_markers(out)
        present = {p.relative_to(out).as_posix() for p in list_files(out)} if done else set()
        tasks = []
        for scene_id in selected:
            marker = done.get(scene_id)
            if marker is not None and marker.get("fingerprint") == fingerprint and all(f["path"] in present for f in marker["files"]):
                report.scenes_resumed.append(scene_id)
                report.entries.extend(ReportEntry(**e) for e in marker["report"])
                continue
            tasks.append(SceneTask(source, str(root), scene_id, options, by_scene.get(scene_id, []), str(out), fingerprint,
                                   str(language.sceneverse) if language.sceneverse else None, frames_per_row_group))
        try:
            for outcome in _run_tasks(tasks, workers, progress, engine, ray_address):
                report.entries.extend(outcome.entries)
                if outcome.status == "written":
                    report.scenes_written.append(outcome.scene_id)
                elif outcome.status == "skipped":
                    report.scenes_skipped[outcome.scene_id] = outcome.message
                else:
                    report.scenes_failed[outcome.scene_id] = outcome.message
        finally:
            write_manifest(out)
            build_catalog(out, refresh_manifest=False)
            report.entries.sort(key=lambda e: (e.scene_id, e.item, e.reason, e.file, e.detail))
            report.write(out)
    return report


def _run_tasks(tasks: list[SceneTask], workers: int, progress: bool, engine: str = "local",
               ray_address: str | None = None) -> Iterator[SceneOutcome]:
    """Outcomes of ``tasks`` as they finish, on the chosen engine, with one progress bar (scenes, failures, frames/s)."""
    from tqdm import tqdm

    if engine == "ray" and tasks:
        from g3dlf_data.ray_engine import run_on_ray

        outcomes = run_on_ray(tasks, address=ray_address, num_cpus=workers)
    else:
        outcomes = _run_local(tasks, workers)
    bar = tqdm(total=len(tasks), unit="scene", desc=f"ingest ({engine})", disable=not progress or not tasks)
    frames = failed = 0
    start = time.perf_counter()
    try:
        for outcome in outcomes:
            frames += outcome.frames
            failed += outcome.status == "failed"
            bar.set_postfix(failed=failed, frames=frames, frames_per_s=f"{frames / (time.perf_counter() - start):.0f}")
            bar.update()
            yield outcome
    finally:
        outcomes.close()
        bar.close()


def _run_local(tasks: list[SceneTask], workers: int) -> Iterator[SceneOutcome]:
    if workers <= 1:
        yield from _run_sequential(tasks)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        pending = {pool.submit(ingest_scene, t) for t in tasks}
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    yield fut.result()
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise


def _run_sequential(tasks: list[SceneTask]) -> Iterator[SceneOutcome]:
    """The scenes one after another in this process, each one's `finish_scene` (its parts' last uploads or
    fsyncs, then its marker) on a thread while the next one is read and written: at most two scenes in flight."""
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="finish-scene") as finisher:
        finishing: Future | None = None
        for task in tasks:
            started = start_scene(task)
            try:
                if finishing is not None:
                    yield finishing.result()
            except BaseException:  # the previous scene's store error, or the caller stopping: this scene goes too
                if isinstance(started, SceneWrite):
                    started.abort()
                raise
            finishing = finisher.submit(finish_scene, task, started)
        if finishing is not None:
            yield finishing.result()
