"""The DuckDB catalog over a dataset's shards (``catalog.duckdb``), rebuildable from the shards alone.

Tables: ``scenes``, ``instances`` (label ids, point count, AABB, centroid), ``descriptions``,
``files`` (the manifest), ``frame_row_groups`` (scene -> file and row group, so a reader fetches only
its own bytes) and ``meta``. Views ``frames`` and ``points`` read the Parquet shards in place; their
paths are relative to the dataset, resolved through DuckDB's ``file_search_path``, so a dataset
directory can be moved or copied whole. Open it with `open_catalog` (or, in the duckdb CLI, from
inside the dataset directory).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

import schemas
from g3dlf_data.atomic import atomic_path
from g3dlf_data.errors import DatasetError
from g3dlf_data.manifest import MANIFEST, load_manifest, write_manifest

CATALOG = "catalog.duckdb"
_MATERIALISED = ("scenes", "instances", "descriptions")
_VIEWS = ("frames", "points")


def _manifest_digest(dataset_dir: Path) -> str:
    return hashlib.sha256((dataset_dir / MANIFEST).read_bytes()).hexdigest()


def _read_table(dataset_dir: Path, files: list[dict], table: str) -> pa.Table:
    paths = [dataset_dir / f["path"] for f in files if f["table"] == table]
    if not paths:
        return schemas.table_schema(table).empty_table()
    return pa.concat_tables(pq.read_table(p, schema=schemas.table_schema(table)) for p in paths)


def _frame_row_groups(dataset_dir: Path, files: list[dict]) -> pa.Table:
    rows: dict[str, list] = {k: [] for k in ("scene_id", "file", "row_group", "num_rows", "frame_min", "frame_max")}
    frame_col = schemas.table_schema("frames").get_field_index("frame_index")
    for f in files:
        if f["table"] != "frames":
            continue
        meta = pq.ParquetFile(dataset_dir / f["path"]).metadata
        for rg in range(meta.num_row_groups):
            group = meta.row_group(rg)
            stats = group.column(frame_col).statistics
            rows["scene_id"].append(f["scene_id"])
            rows["file"].append(f["path"])
            rows["row_group"].append(rg)
            rows["num_rows"].append(group.num_rows)
            rows["frame_min"].append(stats.min if stats is not None and stats.has_min_max else None)
            rows["frame_max"].append(stats.max if stats is not None and stats.has_min_max else None)
    return pa.table(rows, schema=pa.schema([
        ("scene_id", pa.string()), ("file", pa.string()), ("row_group", pa.int32()), ("num_rows", pa.int64()),
        ("frame_min", pa.int32()), ("frame_max", pa.int32()),
    ]))


def _search_path_sql(dataset_dir: Path) -> str:
    return "SET file_search_path = '" + str(dataset_dir.resolve()).replace("'", "''") + "'"


def build_catalog(dataset_dir: str | Path, *, refresh_manifest: bool = True) -> Path:
    """(Re)create ``catalog.duckdb`` from the shards; the old catalog stays until the new one is complete."""
    dataset_dir = Path(dataset_dir)
    if refresh_manifest:
        write_manifest(dataset_dir)
    manifest = load_manifest(dataset_dir)
    files = manifest["files"]
    target = dataset_dir / CATALOG
    with atomic_path(target) as tmp:
        con = duckdb.connect(str(tmp))
        try:
            con.execute(_search_path_sql(dataset_dir))
            for table in _MATERIALISED:
                data = _read_table(dataset_dir, files, table)
                con.register("_incoming", data)
                con.execute(f"CREATE TABLE {table} AS SELECT * FROM _incoming")
                con.unregister("_incoming")
            con.register("_incoming", _frame_row_groups(dataset_dir, files))
            con.execute("CREATE TABLE frame_row_groups AS SELECT * FROM _incoming")
            con.unregister("_incoming")
            con.register("_incoming", pa.Table.from_pylist(files) if files else pa.table(
                {k: pa.array([], t) for k, t in (("path", pa.string()), ("table", pa.string()), ("scene_id", pa.string()),
                                                  ("rows", pa.int64()), ("bytes", pa.int64()), ("sha256", pa.string()))}))
            con.execute('CREATE TABLE files AS SELECT path, "table", scene_id, "rows", bytes, sha256 FROM _incoming')
            con.unregister("_incoming")
            for view in _VIEWS:
                paths = [f["path"] for f in files if f["table"] == view]
                if paths:
                    con.execute(f"CREATE VIEW {view} AS SELECT * FROM read_parquet('{view}/*/*.parquet')")
                else:  # an empty dataset still answers queries on the view, with the right columns
                    con.register("_incoming", schemas.table_schema(view).empty_table())
                    con.execute(f"CREATE TABLE {view} AS SELECT * FROM _incoming")
                    con.unregister("_incoming")
            con.execute("CREATE INDEX instances_scene ON instances (scene_id, instance_id)")
            con.execute("CREATE TABLE meta (key VARCHAR, value VARCHAR)")
            con.executemany("INSERT INTO meta VALUES (?, ?)", [
                ("schema_version", str(schemas.SCHEMA_VERSION)), ("manifest_sha256", _manifest_digest(dataset_dir)),
            ])
        finally:
            con.close()
    return target


def open_catalog(dataset_dir: str | Path) -> duckdb.DuckDBPyConnection:
    """A read-only connection with the shard views resolvable; errors say how to fix a stale catalog."""
    dataset_dir = Path(dataset_dir)
    load_manifest(dataset_dir)
    path = dataset_dir / CATALOG
    if not path.exists():
        raise DatasetError(f"{path}: no catalog; run `g3dlf-data catalog rebuild {dataset_dir}`")
    con = duckdb.connect(str(path), read_only=True)
    con.execute(_search_path_sql(dataset_dir))
    stored = con.execute("SELECT value FROM meta WHERE key = 'manifest_sha256'").fetchone()
    if stored is None or stored[0] != _manifest_digest(dataset_dir):
        con.close()
        raise DatasetError(
            f"{path}: catalog does not match {MANIFEST} (shards changed since it was built); "
            f"run `g3dlf-data catalog rebuild {dataset_dir}`"
        )
    return con
