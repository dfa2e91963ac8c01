"""The DuckDB catalog over a dataset's shards (``catalog.duckdb``), rebuildable from the shards alone.

Tables: ``scenes``, ``instances`` (label ids, point count, AABB, centroid), ``descriptions``,
``files`` (the manifest), ``frame_row_groups`` (scene -> file and row group, so a reader fetches only
its own bytes), ``usable_frames`` (scene -> the frame indices an episode may use, so a sampler over
thousands of scenes starts from one table) and ``meta``. Views ``frames`` and ``points`` read the
Parquet shards in place; their paths are relative to the dataset, resolved through DuckDB's
``file_search_path``, so a dataset directory can be moved or copied whole. Open it with `open_catalog`
(or, in the duckdb CLI, from inside the dataset directory).

On object storage DuckDB can neither write the catalog in place nor read the parts (its ``httpfs``
extension is not installable offline for our DuckDB version): the catalog is built in a local temporary
file and uploaded as one object; `open_catalog` downloads it once into the local cache (keyed by the
manifest's sha256) and serves ``frames`` and ``points`` as pyarrow datasets over exactly the parts the
manifest lists, so SQL on them is the same as on a local dataset, with column and filter push-down.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterator

import duckdb
import pyarrow as pa

import schemas
from g3dlf_data.dataset import arrow_columns
from g3dlf_data.dataset.manifest import MANIFEST, load_manifest_and_digest, write_manifest
from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.dataset.usable_frames import USABILITY_COLUMNS, USABLE_FRAMES_VERSION, usable_frames
from g3dlf_data.errors import DatasetError
from g3dlf_data.storage import (
    S3Path,
    StoragePath,
    as_path,
    atomic_path,
    local_copy,
    parquet_dataset,
    parquet_file,
    read_parquet,
)

CATALOG = "catalog.duckdb"
# Written in the oldest storage format with everything the catalog uses, so DuckDB 1.1 and newer (the PyPI
# `duckdb-cli` among them), not only the DuckDB that wrote it, can open the file.
CATALOG_STORAGE_VERSION = "v1.1.0"
_MATERIALISED = ("scenes", "instances", "descriptions")
_VIEWS = ("frames", "points")
READ_THREADS = 8
BATCH_FILES = 256  # parts read and inserted into a catalog table at a time
_FILES = pa.schema(
    [
        ("path", pa.string()),
        ("table", pa.string()),
        ("scene_id", pa.string()),
        ("rows", pa.int64()),
        ("bytes", pa.int64()),
        ("sha256", pa.string()),
    ]
)  # the manifest's file entries, as the catalog's `files` table holds them


def _table_batches(dataset_dir: StoragePath, files: list[dict], table: str) -> Iterator[pa.Table]:
    """The rows of every part of ``table``, in manifest order, `BATCH_FILES` parts at a time (the catalog is
    filled batch by batch: holding every scene's descriptions at once grew the build's memory with the corpus)."""
    paths = [dataset_dir / f["path"] for f in files if f["table"] == table]
    if not paths:
        yield schemas.table_schema(table).empty_table()
        return
    with ThreadPoolExecutor(max_workers=READ_THREADS) as pool:  # per-file latency overlaps (object storage)
        for start in range(0, len(paths), BATCH_FILES):
            batch = paths[start : start + BATCH_FILES]
            yield pa.concat_tables(pool.map(lambda p: read_parquet(p, schema=schemas.table_schema(table)), batch))


def _frame_row_groups(dataset_dir: StoragePath, files: list[dict]) -> pa.Table:
    rows: dict[str, list] = {k: [] for k in ("scene_id", "file", "row_group", "num_rows", "frame_min", "frame_max")}
    frame_col = schemas.table_schema("frames").get_field_index("frame_index")
    frames = [f for f in files if f["table"] == "frames"]

    def row_groups(f: dict) -> list[tuple]:
        """(rows, frame min, frame max) of each row group of one part: its footer is dropped right after (a
        parsed footer of a one-frame-per-row-group part weighs ~1 MB: all of them at once grew with the corpus)."""
        meta = parquet_file(dataset_dir / f["path"]).metadata
        out = []
        for rg in range(meta.num_row_groups):
            group = meta.row_group(rg)
            stats = group.column(frame_col).statistics
            known = stats is not None and stats.has_min_max
            out.append((group.num_rows, stats.min if known else None, stats.max if known else None))
        return out

    with ThreadPoolExecutor(max_workers=READ_THREADS) as pool:
        per_part = list(pool.map(row_groups, frames))
    for f, groups in zip(frames, per_part):
        for rg, (num_rows, frame_min, frame_max) in enumerate(groups):
            rows["scene_id"].append(f["scene_id"])
            rows["file"].append(f["path"])
            rows["row_group"].append(rg)
            rows["num_rows"].append(num_rows)
            rows["frame_min"].append(frame_min)
            rows["frame_max"].append(frame_max)
    return arrow_columns.table(
        rows,
        pa.schema(
            [
                ("scene_id", pa.string()),
                ("file", pa.string()),
                ("row_group", pa.int32()),
                ("num_rows", pa.int64()),
                ("frame_min", pa.int32()),
                ("frame_max", pa.int32()),
            ]
        ),
    )


_USABLE_FRAMES = pa.schema([("scene_id", pa.string()), ("frame_indices", pa.list_(pa.int32()))])


def _usable_frame_batches(dataset_dir: StoragePath, manifest: dict) -> Iterator[pa.Table]:
    """Each scene's `usable_frames`, `BATCH_FILES` scenes at a time, from their frames metadata columns (never
    image bytes; on object storage through the reader's local cache of frame metadata)."""
    reader = DatasetReader(dataset_dir, manifest=manifest)
    scene_ids = reader.scene_ids()
    if not scene_ids:
        yield _USABLE_FRAMES.empty_table()
    for start in range(0, len(scene_ids), BATCH_FILES):
        batch = scene_ids[start : start + BATCH_FILES]
        columns = reader.frame_columns(batch, USABILITY_COLUMNS)
        usable = {"scene_id": batch, "frame_indices": [usable_frames(columns[s]).tolist() for s in batch]}
        yield arrow_columns.table(usable, _USABLE_FRAMES)


def _search_path_sql(dataset_dir: Path) -> str:
    return "SET file_search_path = '" + str(dataset_dir.resolve()).replace("'", "''") + "'"


def build_catalog(dataset_dir: str | os.PathLike | S3Path, *, refresh_manifest: bool = True) -> StoragePath:
    """(Re)create ``catalog.duckdb`` from the shards; the old catalog stays until the new one is complete."""
    dataset_dir = as_path(dataset_dir)
    remote = isinstance(dataset_dir, S3Path)
    if refresh_manifest:
        write_manifest(dataset_dir)
    manifest, digest = load_manifest_and_digest(dataset_dir)
    files = manifest["files"]
    target = dataset_dir / CATALOG
    with atomic_path(target) as tmp:
        con = duckdb.connect(str(tmp), config={"storage_compatibility_version": CATALOG_STORAGE_VERSION})
        try:
            if not remote:
                con.execute(_search_path_sql(dataset_dir))
            for table in _MATERIALISED:
                for n, data in enumerate(_table_batches(dataset_dir, files, table)):
                    con.register("_incoming", data)
                    con.execute(
                        f"CREATE TABLE {table} AS SELECT * FROM _incoming"
                        if n == 0
                        else f"INSERT INTO {table} SELECT * FROM _incoming"
                    )
                    con.unregister("_incoming")
            con.register("_incoming", _frame_row_groups(dataset_dir, files))
            con.execute("CREATE TABLE frame_row_groups AS SELECT * FROM _incoming")
            con.unregister("_incoming")
            for n, data in enumerate(_usable_frame_batches(dataset_dir, manifest)):
                con.register("_incoming", data)
                con.execute(
                    "CREATE TABLE usable_frames AS SELECT * FROM _incoming"
                    if n == 0
                    else "INSERT INTO usable_frames SELECT * FROM _incoming"
                )
                con.unregister("_incoming")
            con.register("_incoming", arrow_columns.table({k: [f[k] for f in files] for k in _FILES.names}, _FILES))
            con.execute('CREATE TABLE files AS SELECT path, "table", scene_id, "rows", bytes, sha256 FROM _incoming')
            con.unregister("_incoming")
            for view in _VIEWS:
                paths = [f["path"] for f in files if f["table"] == view]
                if paths and not remote:
                    con.execute(f"CREATE VIEW {view} AS SELECT * FROM read_parquet('{view}/*/*.parquet')")
                elif paths:  # remote parts: `open_catalog` serves the view from pyarrow
                    continue
                else:  # an empty dataset still answers queries on the view, with the right columns
                    con.register("_incoming", schemas.table_schema(view).empty_table())
                    con.execute(f"CREATE TABLE {view} AS SELECT * FROM _incoming")
                    con.unregister("_incoming")
            con.execute("CREATE INDEX instances_scene ON instances (scene_id, instance_id)")
            con.execute("CREATE TABLE meta (key VARCHAR, value VARCHAR)")
            con.executemany(
                "INSERT INTO meta VALUES (?, ?)",
                [
                    ("schema_version", str(schemas.SCHEMA_VERSION)),
                    ("manifest_sha256", digest),
                    ("usable_frames_version", str(USABLE_FRAMES_VERSION)),
                ],
            )
        finally:
            con.close()
    return target


def open_catalog(dataset_dir: str | os.PathLike | S3Path) -> duckdb.DuckDBPyConnection:
    """A read-only connection with the shard views resolvable; errors say how to fix a stale catalog."""
    dataset_dir = as_path(dataset_dir)
    manifest, digest = load_manifest_and_digest(dataset_dir)
    path = dataset_dir / CATALOG
    try:
        local = local_copy(path, key=f"catalog:{digest}")  # the file itself when the dataset is local
    except FileNotFoundError:
        local = None
    if local is None or not local.exists():
        raise DatasetError(f"{path}: no catalog; run `g3dlf-data catalog rebuild {dataset_dir}`")
    con = duckdb.connect(str(local), read_only=True)
    if isinstance(dataset_dir, S3Path):
        _register_remote_views(con, dataset_dir, manifest["files"])
    else:
        con.execute(_search_path_sql(dataset_dir))
    stored = con.execute("SELECT value FROM meta WHERE key = 'manifest_sha256'").fetchall()  # all: no open result
    if stored != [(digest,)]:
        con.close()
        if local != path:  # a cached copy of a stale catalog: fetch again after the rebuild
            local.unlink(missing_ok=True)
        raise DatasetError(
            f"{path}: catalog does not match {MANIFEST} (shards changed since it was built); "
            f"run `g3dlf-data catalog rebuild {dataset_dir}`"
        )
    return con


def catalog_is_current(dataset_dir: str | os.PathLike | S3Path) -> bool:
    """Whether the dataset has a catalog built from its current manifest (then a rebuild would change nothing)."""
    try:
        open_catalog(dataset_dir).close()
    except DatasetError:
        return False
    return True


def _register_remote_views(con: duckdb.DuckDBPyConnection, dataset_dir: S3Path, files: list[dict]) -> None:
    """``frames`` and ``points`` over the manifest's remote parts (complete scenes only), read by pyarrow."""
    for view in _VIEWS:
        paths = [dataset_dir / f["path"] for f in files if f["table"] == view]
        if paths:
            con.register(view, parquet_dataset(paths, schemas.table_schema(view)))
