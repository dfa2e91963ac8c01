"""Write one `Scene` into a dataset directory as schema-checked Parquet shards, atomically.

Layout of a dataset directory (self-describing; see docs/dataset-layout.md):

    manifest.json                       schema version, conventions, sources, every file with rows/bytes/sha256
    <table>/<scene_id>/part-000.parquet one folder per table and scene, so a scene is read without touching others
    _complete/<scene_id>.json           written last for each scene: its files, checksums and report entries
    catalog.duckdb                      DuckDB index (rebuildable from the shards: `g3dlf-data catalog rebuild`)
    reports/ingest-<source>.{json,txt}  what was skipped or flagged, with reasons and counts

Locally every file is written under a temporary name and renamed when complete; on object storage
(no rename) each part goes straight to its final key and appears only when its upload completes. Either
way a scene counts as ingested only once its `_complete` marker exists, written last, so a crash never
leaves a scene that looks done; readers see only the parts the markers list, and a rerun clears a
scene's prefixes before rewriting it.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import schemas
from g3dlf_data.dataset import arrow_columns
from g3dlf_data.dataset.report import ReportEntry
from g3dlf_data.scan.scene import UNANNOTATED, Frame, Scene
from g3dlf_data.storage import (
    StorageError,
    StoragePath,
    as_path,
    atomic_write_text,
    fsync_file,
    open_output,
    remove_tree,
    temp_path_for,
)

COMPLETE_DIR = "_complete"
# A frame read fetches whole row groups, and an episode's frames are drawn at random from the scene: with one
# frame per row group it fetches only its own frames (benchmarks/bench_remote.py's row-group table).
FRAMES_PER_ROW_GROUP = 1
FRAMES_PER_TABLE = 32  # about: frames converted to Arrow together, a whole number of row groups
POINTS_PER_ROW_GROUP = 1 << 18
MAX_FILE_BYTES = 256 * 1024 * 1024
# Upper bounds on what Parquet adds to the bytes of uncompressed values in a part: per value (a length prefix,
# definition and repetition levels) and per column chunk (its page header, 24-60 bytes in the frames table; column
# metadata goes to the footer, which the cap does not count), with a wide margin.
_VALUE_FRAMING_BYTES = 8
_COLUMN_CHUNK_FRAMING_BYTES = 256
_BLOB_COLUMNS = ("color", "depth", "instance")


@dataclass
class ShardFile:
    path: str  # relative to the dataset directory, POSIX separators
    table: str
    scene_id: str
    rows: int
    bytes: int
    sha256: str


class _HashedPart:
    """What both kinds of part file share: the sha256 of every byte written (``_hash``, fed by the subclass) and
    a close that a thrown-away part may fail."""

    _hash: hashlib._Hash

    def close(self) -> None:
        raise NotImplementedError

    def close_quietly(self) -> None:
        """Close, ignoring write and close errors (the part is being thrown away)."""
        try:
            self.close()
        except Exception:
            pass

    def hexdigest(self) -> str:
        return self._hash.hexdigest()


class _LocalPartFile(_HashedPart):
    """A local part's temporary file, written by Arrow straight to the disk, hashed (sha256) as it grows.

    The Parquet writer writes through `stream`, native all the way (a small buffer gathers page headers and
    small columns; image pages go to the file as they are), so no byte of the part passes through Python. After
    each write call `wrote` hands the new file size to a hashing thread, which reads the bytes back from the page
    cache in chunks that stay in the CPU's cache and hashes them, alongside Arrow encoding the next rows (both
    release the GIL). Every `SYNC_EVERY_BYTES` a third thread has the disk write what the file holds
    (fdatasync), so the disk works alongside both and the fsync at commit finds little left to do.
    """

    BUFFER_BYTES = 256 << 10  # writes this large or larger bypass the buffer
    HASH_CHUNK_BYTES = 1 << 20
    SYNC_EVERY_BYTES = 64 << 20

    def __init__(self, final: Path) -> None:
        self.path = temp_path_for(final)
        self._file = open_output(final, local_temp=True)
        self.stream = pa.BufferedOutputStream(self._file, buffer_size=self.BUFFER_BYTES)
        self._fd = os.open(self.path, os.O_RDONLY)  # read back by the hasher, synced by the syncer
        self._hash = hashlib.sha256()
        self._written: queue.SimpleQueue[int | None] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._closing = False
        self._synced_to = 0
        self.size = 0
        self._sync_wanted = threading.Event()
        self._threads = [
            threading.Thread(target=self._hash_behind, name="shard-hash", daemon=True),
            threading.Thread(target=self._sync_when_asked, name="shard-sync", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def _hash_behind(self) -> None:
        """Hash the file's bytes up to each size `wrote` or `close` hands over, until handed None."""
        view = memoryview(bytearray(self.HASH_CHUNK_BYTES))
        done = 0
        while (size := self._written.get()) is not None:
            try:
                while done < size:
                    read = os.preadv(self._fd, [view[: min(len(view), size - done)]], done)
                    if not read:
                        raise OSError(f"{self.path} is shorter than the {size} bytes written to it")
                    self._hash.update(view[:read])
                    done += read
            except BaseException as err:  # reported by close(); the writer never waits on this thread
                self._error = self._error or err

    def _sync_when_asked(self) -> None:
        """fdatasync the file each time `wrote` asks, until `close` asks with the file complete."""
        while True:
            self._sync_wanted.wait()
            self._sync_wanted.clear()
            if self._closing:
                return  # commit_parts fsyncs the whole file
            try:
                os.fdatasync(self._fd)
            except OSError as err:
                self._error = self._error or err

    def tell(self) -> int:
        """Bytes written so far, those still in the buffer included."""
        return self.stream.tell()

    def wrote(self) -> None:
        """After a write call: hash what reached the file; ask for a sync every `SYNC_EVERY_BYTES`."""
        in_file = self._file.tell()
        self._written.put(in_file)
        if in_file - self._synced_to >= self.SYNC_EVERY_BYTES:
            self._synced_to = in_file
            self._sync_wanted.set()

    def close(self) -> None:
        """Write what is left, close the file and finish its digest, once; raises the first write, read or sync
        error, if any."""
        if not self._closing:
            self._closing = True
            try:
                self.size = self.stream.tell()
                self.stream.close()  # flushes the buffer and closes the file
            except BaseException as err:
                self._error = err
            self._written.put(self.size)
            self._written.put(None)
            self._sync_wanted.set()
            for thread in self._threads:
                thread.join()
            os.close(self._fd)
        if self._error is not None:
            raise self._error


class _HashingSink(_HashedPart):
    """A write-only file object for an upload to object storage, whose bytes are hashed (sha256) and sent on a
    background thread.

    Arrow reaches it through a native buffer (`stream`) that gathers its many small writes (page headers, small
    columns) into chunks of `CHUNK_BYTES`, so Python calls and thread hand-offs are few; hashing and the upload's
    writes release the GIL, so they overlap with Arrow encoding the next row group. The digest costs no second
    read of the object.
    """

    CHUNK_BYTES = 4 << 20

    def __init__(self, final: StoragePath) -> None:
        self.path = final  # no rename: the object appears under its key when the upload completes
        self._file = open_output(final)
        self._hash = hashlib.sha256()
        self._chunks: queue.Queue[bytes | None] = queue.Queue(maxsize=8)
        self._error: BaseException | None = None
        self._closing = self._stream_closing = False
        self.size = 0
        self._thread = threading.Thread(target=self._drain, name="shard-upload", daemon=True)
        self._thread.start()
        self.stream = pa.BufferedOutputStream(pa.PythonFile(self, mode="w"), buffer_size=self.CHUNK_BYTES)

    def _drain(self) -> None:
        while (chunk := self._chunks.get()) is not None:
            if self._error is not None:
                continue  # keep taking chunks so the writer never blocks; the error is raised on its side
            try:
                self._hash.update(chunk)
                self._file.write(chunk)
            except BaseException as err:  # e.g. the store went away: reported by the next write() or close()
                self._error = err

    def _raise_error(self) -> None:
        if self._error is not None:
            raise self._error

    def write(self, data) -> int:
        self._raise_error()
        self._chunks.put(bytes(data))  # Arrow passes bytes: no copy
        self.size += len(data)
        return len(data)

    def flush(self) -> None:
        self._raise_error()

    def tell(self) -> int:
        return self.stream.tell()

    def wrote(self) -> None:
        """Nothing to do after a write call: the bytes are hashed as they pass."""

    @property
    def closed(self) -> bool:
        return self._closing

    def close(self) -> None:
        """Write what is left and close the upload, once (a second call, e.g. from an abort after a failed close,
        only re-raises: closing a failed S3 upload stream again waits forever in Arrow); raises the first
        write or close error, if any."""
        if self._stream_closing:
            return  # the stream's close, below, closing the file object it writes to: this sink
        if not self._closing:
            self._stream_closing = True
            try:
                self.stream.close()  # its last chunk comes through write()
            except BaseException as err:
                self._error = self._error or err
            self._stream_closing = False
            self._closing = True
            self._chunks.put(None)
            self._thread.join()
            try:
                self._file.close()
            except BaseException as err:
                self._error = self._error or err
        self._raise_error()


@dataclass
class _Part:
    temp: StoragePath  # the final name itself on object storage
    final: StoragePath
    info: ShardFile


class TableShardWriter:
    """Streams row batches of one table of one scene into size-capped Parquet parts.

    Parts are written under temporary names; `commit_parts` makes a whole scene visible at once.
    """

    def __init__(
        self,
        dataset_dir: StoragePath,
        table: str,
        scene_id: str,
        row_group_rows: int,
        max_file_bytes: int = MAX_FILE_BYTES,
    ):
        self.dataset_dir = dataset_dir
        self.table = table
        self.scene_id = scene_id
        self.schema = schemas.table_schema(table)
        self.row_group_rows = row_group_rows
        self.max_file_bytes = max_file_bytes
        self.parts: list[_Part] = []
        self._abandoned: list[StoragePath] = []  # the part open when the writer was aborted
        self._pending: list[pa.Table] = []
        self._pending_rows = 0
        self._writer: pq.ParquetWriter | None = None
        self._sink: _LocalPartFile | _HashingSink | None = None
        self._rows_in_part = 0
        plain = [c.name for c in self.schema if c.name not in _BLOB_COLUMNS]
        # Image rows are stored as they come (no compression, no dictionary), so a row group's bytes in the part
        # have a bound (`_groups_within_cap`) and many row groups go to the writer in one call.
        self._bounded = any(c in self.schema.names for c in _BLOB_COLUMNS)
        if self._bounded:
            # Image rows (the frames table): a row group holds FRAMES_PER_ROW_GROUP frames, so each small
            # column chunk holds a few values, which neither compress nor gain from a dictionary, and
            # only scene_id and frame_index statistics are read (row-group pruning, frame_row_groups):
            # skipping the rest halves the write cost per row group and shrinks the footer by 40%.
            # Blob columns (image bytes) get no compression, statistics or page index either, and the
            # access unit is the row group, so no page index.
            self._writer_options = dict(
                compression="none",
                use_dictionary=False,
                write_statistics=[c for c in ("scene_id", "frame_index") if c in plain],
                write_page_index=False,
            )
        else:
            self._writer_options = dict(
                compression="zstd", use_dictionary=plain, write_statistics=plain, write_page_index=True
            )

    def _part_path(self) -> StoragePath:
        return self.dataset_dir / self.table / self.scene_id / f"part-{len(self.parts):03d}.parquet"

    def _open_part(self) -> None:
        final = self._part_path()
        self._sink = _LocalPartFile(final) if isinstance(final, Path) else _HashingSink(final)
        self._writer = pq.ParquetWriter(self._sink.stream, self.schema, **self._writer_options)
        self._rows_in_part = 0

    def _close_part(self) -> None:
        assert self._writer is not None and self._sink is not None
        self._writer.close()
        self._sink.close()
        final = self._part_path()
        info = ShardFile(
            final.relative_to(self.dataset_dir).as_posix(),
            self.table,
            self.scene_id,
            self._rows_in_part,
            self._sink.size,
            self._sink.hexdigest(),
        )
        self.parts.append(_Part(self._sink.path, final, info))
        self._writer = self._sink = None

    def write(self, batch: pa.Table) -> None:
        """Queue rows; whole row groups are written as soon as they are complete."""
        schemas.check_table(self.table, batch, where=f"scene {self.scene_id}")
        self._pending.append(batch)
        self._pending_rows += batch.num_rows
        whole = self._pending_rows - self._pending_rows % self.row_group_rows
        if not whole:
            return
        queued = pa.concat_tables(self._pending) if len(self._pending) > 1 else batch
        self._write_groups(queued.slice(0, whole))
        rest = queued.slice(whole)
        self._pending = [rest] if rest.num_rows else []
        self._pending_rows = rest.num_rows

    def _write_groups(self, rows: pa.Table) -> None:
        """Write ``rows`` in row groups of `row_group_rows` (the last one may be short), in as few write calls as
        the part size cap allows: a part closes after the row group that takes it to the cap, as it would with
        one call per row group."""
        while rows.num_rows:
            if self._writer is None:
                self._open_part()
            take = min(rows.num_rows, self._groups_within_cap(rows) * self.row_group_rows)
            self._writer.write_table(rows.slice(0, take), row_group_size=self.row_group_rows)
            self._sink.wrote()
            self._rows_in_part += take
            if self._sink.tell() >= self.max_file_bytes:
                self._close_part()
            rows = rows.slice(take)

    def _groups_within_cap(self, rows: pa.Table) -> int:
        """How many of ``rows``' row groups one write call takes: every one that surely leaves the open part under
        the cap (by an upper bound of the bytes each adds), and the next. Compressed tables: one."""
        groups = -(-rows.num_rows // self.row_group_rows)
        if not self._bounded or groups == 1:
            return 1
        row_bytes = np.zeros(rows.num_rows, np.int64)
        for column in rows.columns:
            # a string can be stored 4 more times as a row group's min and max statistics (page header, footer)
            weight = 5 if column.type == pa.string() else 1
            row_bytes += weight * arrow_columns.value_bytes(column) + _VALUE_FRAMING_BYTES
        starts = np.arange(0, rows.num_rows, self.row_group_rows)
        group_bytes = np.add.reduceat(row_bytes, starts) + rows.num_columns * _COLUMN_CHUNK_FRAMING_BYTES
        room = self.max_file_bytes - self._sink.tell()
        return min(groups, int(np.searchsorted(np.cumsum(group_bytes), room)) + 1)

    def close(self) -> list[_Part]:
        """Write what is left; a table with no rows still gets one (empty) part so readers find it."""
        if self._pending_rows:
            self._write_groups(pa.concat_tables(self._pending))
        if self._writer is None and not self.parts:
            self._open_part()
        if self._writer is not None:
            self._close_part()
        return self.parts

    def close_streams(self) -> None:
        """Close the open part's streams, ignoring errors; never raises. Every stream is closed explicitly:
        one left to the garbage collector would close an S3 upload from a destructor at exit, which can
        wait forever in Arrow when the store has gone away."""
        if self._sink is not None:
            try:
                self._writer.close()
            except Exception:
                pass
            self._sink.close_quietly()
            self._abandoned.append(self._sink.path)  # deleted with the finished parts
            self._writer = self._sink = None

    def delete_parts(self) -> None:
        """Delete every part this writer wrote (nothing was committed: no marker names them); raises the
        first failed delete."""
        for path in [part.temp for part in self.parts] + self._abandoned:
            path.unlink(missing_ok=True)


def commit_parts(parts: list[_Part]) -> None:
    """Make written local parts durable (fsync, in parallel), then give them their final names.

    Parts on object storage are already complete objects under their final keys.
    """
    local = [p for p in parts if p.temp != p.final]
    with ThreadPoolExecutor(max_workers=4) as pool:
        list(pool.map(fsync_file, [p.temp for p in local]))
    for part in local:
        part.temp.replace(part.final)


def _matrix_list(matrix: np.ndarray) -> list[float]:
    return np.asarray(matrix, dtype=np.float64).reshape(16).tolist()


def frames_to_table(scene_id: str, frames: list[Frame]) -> pa.Table:
    """One Arrow table for a batch of frames (column by column; image bytes are copied once)."""
    ci = [f.color_intrinsics for f in frames]
    di = [f.depth_intrinsics for f in frames]
    poses = np.stack([np.asarray(f.camera_to_world, dtype=np.float64).reshape(16) for f in frames])
    cols = {
        "scene_id": [scene_id] * len(frames),
        "frame_index": [f.frame_index for f in frames],
        "view_name": [f.view_name for f in frames],
        "timestamp_us": [f.timestamp_us for f in frames],
        "pose_valid": [f.pose_valid for f in frames],
        "camera_to_world": poses,
        "camera_model": [k.model for k in ci],
        **{f"color_{a}": [getattr(k, a) for k in ci] for a in ("width", "height", "fx", "fy", "cx", "cy")},
        **{f"depth_{a}": [getattr(k, a) for k in di] for a in ("width", "height", "fx", "fy", "cx", "cy")},
        "color_encoding": [f.color_encoding for f in frames],
        "depth_encoding": [f.depth_encoding for f in frames],
        "depth_scale": [f.depth_scale for f in frames],
        "depth_kind": [f.depth_kind for f in frames],
        "color": [f.color for f in frames],
        "depth": [f.depth for f in frames],
        "instance": [f.instance for f in frames],
    }
    return arrow_columns.table(cols, schemas.table_schema("frames"))


def points_to_table(scene: Scene) -> pa.Table:
    p = scene.points
    n = len(p)
    minus_one = np.full(n, -1, dtype=np.int32)
    return arrow_columns.table(
        {
            "scene_id": [scene.scene_id] * n,
            "point_index": np.arange(n, dtype=np.int32),
            "x": p.xyz[:, 0].astype(np.float32),
            "y": p.xyz[:, 1].astype(np.float32),
            "z": p.xyz[:, 2].astype(np.float32),
            "red": p.rgb[:, 0].astype(np.uint8),
            "green": p.rgb[:, 1].astype(np.uint8),
            "blue": p.rgb[:, 2].astype(np.uint8),
            "instance_id": p.instance_id.astype(np.int32),
            "nyu40_id": p.nyu40_id.astype(np.int16),
            "segment_id": minus_one if p.segment_id is None else p.segment_id.astype(np.int32),
            "room_id": minus_one if p.room_id is None else p.room_id.astype(np.int32),
        },
        schemas.table_schema("points"),
    )


def instance_geometry(xyz: np.ndarray, instance_id: np.ndarray, ids: np.ndarray) -> dict[str, np.ndarray]:
    """Point count, AABB and centroid of each id in ``ids`` (vectorised: one sort, then reduceat); NaN when absent."""
    annotated = instance_id != UNANNOTATED
    order = np.argsort(instance_id[annotated], kind="stable")
    sorted_ids = instance_id[annotated][order]
    sorted_xyz = xyz[annotated][order].astype(np.float64)
    present, starts, counts = np.unique(sorted_ids, return_index=True, return_counts=True)
    lo = np.full((len(ids), 3), np.nan)
    hi = np.full((len(ids), 3), np.nan)
    mean = np.full((len(ids), 3), np.nan)
    count = np.zeros(len(ids), dtype=np.int64)
    if len(present):
        pos = np.clip(np.searchsorted(present, ids), 0, len(present) - 1)
        found = present[pos] == ids
        pos = pos[found]
        count[found] = counts[pos]
        lo[found] = np.minimum.reduceat(sorted_xyz, starts, axis=0)[pos]
        hi[found] = np.maximum.reduceat(sorted_xyz, starts, axis=0)[pos]
        mean[found] = (np.add.reduceat(sorted_xyz, starts, axis=0) / counts[:, None])[pos]
    out = {"point_count": count}
    for axis, name in enumerate("xyz"):
        out[f"{name}min"], out[f"{name}max"], out[f"c{name}"] = lo[:, axis], hi[:, axis], mean[:, axis]
    return out


def instances_to_table(scene: Scene) -> pa.Table:
    ids = np.array([i.instance_id for i in scene.instances], dtype=np.int32)
    geometry = instance_geometry(scene.points.xyz, scene.points.instance_id, ids)
    cols = {
        "scene_id": [scene.scene_id] * len(ids),
        "instance_id": ids,
        "raw_category": [i.raw_category for i in scene.instances],
        "category": [i.category for i in scene.instances],
        "nyu40_id": np.array([i.nyu40_id for i in scene.instances], dtype=np.int16),
        "nyu40_class": [i.nyu40_class for i in scene.instances],
        "scannet_label_id": np.array([i.scannet_label_id for i in scene.instances], dtype=np.int32),
        "source_instance_id": [i.source_instance_id for i in scene.instances],
        "room_id": np.array([i.room_id for i in scene.instances], dtype=np.int32),
        "point_count": geometry["point_count"],
    }
    for name in ("xmin", "ymin", "zmin", "xmax", "ymax", "zmax", "cx", "cy", "cz"):
        cols[name] = geometry[name].astype(np.float32)
    return arrow_columns.table(cols, schemas.table_schema("instances"))


def descriptions_to_table(scene: Scene) -> pa.Table:
    d = scene.descriptions
    return arrow_columns.table(
        {
            "scene_id": [scene.scene_id] * len(d),
            "description_id": [x.description_id for x in d],
            "instance_id": [x.instance_id for x in d],
            "anchor_instance_ids": [list(x.anchor_instance_ids) for x in d],
            "granularity": [x.granularity for x in d],
            "source": [x.source for x in d],
            "target_category": [x.target_category for x in d],
            "text": [x.text for x in d],
            "relation": [x.relation for x in d],
            "relation_type": [x.relation_type for x in d],
            "distractor_instance_ids": [list(x.distractor_instance_ids) for x in d],
        },
        schemas.table_schema("descriptions"),
    )


def scene_row(scene: Scene, num_frames: int, num_valid: int) -> pa.Table:
    transforms = {name: _matrix_list(m) for name, m in sorted(scene.transforms.items())}
    raw_to_world = scene.transforms.get("raw_to_world", np.eye(4))
    return arrow_columns.table(
        {
            "scene_id": [scene.scene_id],
            "source": [scene.source],
            "split": [scene.split],
            "raw_to_world": [_matrix_list(raw_to_world)],
            "transforms_json": [json.dumps(transforms, sort_keys=True)],
            "metadata_json": [json.dumps(scene.metadata, sort_keys=True)],
            "num_frames": [num_frames],
            "num_valid_frames": [num_valid],
            "num_points": [len(scene.points)],
            "num_instances": [len(scene.instances)],
            "num_descriptions": [len(scene.descriptions)],
            "raw_files": [sorted(scene.raw_files)],
        },
        schemas.table_schema("scenes"),
    )


def _batched(frames: Iterable[Frame], size: int) -> Iterator[list[Frame]]:
    batch: list[Frame] = []
    for frame in frames:
        batch.append(frame)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def marker_path(dataset_dir: StoragePath, scene_id: str) -> StoragePath:
    return dataset_dir / COMPLETE_DIR / f"{scene_id}.json"


def clear_scene(dataset_dir: StoragePath, scene_id: str) -> None:
    """Remove every shard of a scene (leftovers of an interrupted run) before it is rewritten; marker first."""
    marker_path(dataset_dir, scene_id).unlink(missing_ok=True)
    with ThreadPoolExecutor(max_workers=len(schemas.TABLES)) as pool:  # one request each on object storage
        list(pool.map(remove_tree, [dataset_dir / table / scene_id for table in schemas.TABLES]))


class SceneWrite:
    """A scene whose rows are all written, its parts still to close: their last bytes may still be on their way
    to the disk or the store. `finish` closes them, commits them and writes the scene's marker, last; `abort`
    removes everything of the scene. Holds the writers and the scene's report entries, not the scene."""

    def __init__(
        self,
        dataset_dir: StoragePath,
        scene_id: str,
        source: str,
        writers: list[TableShardWriter],
        report_entries: list[ReportEntry],
        fingerprint: str,
    ) -> None:
        self.dataset_dir, self.scene_id, self.source = dataset_dir, scene_id, source
        self.writers, self.report_entries, self.fingerprint = writers, report_entries, fingerprint

    def finish(self) -> dict:
        """Close every part (concurrently: each waits for its own upload or write), commit them and write
        the marker; returns the marker's content. On any error the scene is removed and the error re-raised."""
        try:
            with ThreadPoolExecutor(max_workers=len(self.writers)) as pool:
                parts = [part for closed in pool.map(TableShardWriter.close, self.writers) for part in closed]
            commit_parts(parts)
            marker = {
                "scene_id": self.scene_id,
                "source": self.source,
                "schema_version": schemas.SCHEMA_VERSION,
                "fingerprint": self.fingerprint,
                "files": [asdict(part.info) for part in parts],
                "report": [asdict(e) for e in self.report_entries],
            }
            atomic_write_text(
                marker_path(self.dataset_dir, self.scene_id), json.dumps(marker, indent=1, sort_keys=True) + "\n"
            )
        except BaseException:
            self.abort()
            raise
        return marker

    def abort(self) -> None:
        """Close every stream, then remove the scene's parts until the disk or store refuses (the first failure
        ends the clean-up: a store that has gone away refuses the rest too, after its retries); never
        raises. The scene has no marker, so nothing of it is visible, and the next run clears what is left."""
        with ThreadPoolExecutor(max_workers=max(1, len(self.writers))) as pool:  # each close may wait on its store
            list(pool.map(TableShardWriter.close_streams, self.writers))
        try:
            for w in self.writers:
                w.delete_parts()
            clear_scene(self.dataset_dir, self.scene_id)
        except (OSError, StorageError):
            pass


def start_scene(
    dataset_dir: str | StoragePath,
    scene: Scene,
    report_entries: list[ReportEntry],
    *,
    fingerprint: str = "",
    frames_per_row_group: int = FRAMES_PER_ROW_GROUP,
    max_file_bytes: int = MAX_FILE_BYTES,
) -> SceneWrite:
    """Write all rows of ``scene``'s tables; `SceneWrite.finish` on the result closes the parts and writes the
    marker (`write_scene` does both). A sequential ingest finishes one scene while it reads the next.

    ``report_entries`` is read after the frames have streamed, so frame defects found while
    reading are included. ``fingerprint`` identifies the ingest settings (a rerun with other
    settings rewrites the scene instead of resuming it).

    Frames stream through in batches of about `FRAMES_PER_TABLE`, a whole number of row groups of
    ``frames_per_row_group`` each (memory does not grow with the number of frames).
    On any error every part of the scene is removed and the error re-raised.
    """
    dataset_dir = as_path(dataset_dir)
    clear_scene(dataset_dir, scene.scene_id)
    write = SceneWrite(dataset_dir, scene.scene_id, scene.source, [], report_entries, fingerprint)
    try:
        frames_writer = TableShardWriter(dataset_dir, "frames", scene.scene_id, frames_per_row_group, max_file_bytes)
        write.writers.append(frames_writer)
        num_frames = num_valid = 0
        frames_per_table = frames_per_row_group * max(1, FRAMES_PER_TABLE // frames_per_row_group)
        for batch in _batched(scene.frames(), frames_per_table):
            frames_writer.write(frames_to_table(scene.scene_id, batch))
            num_frames += len(batch)
            num_valid += sum(f.pose_valid for f in batch)
        tables = {
            "points": (points_to_table(scene), POINTS_PER_ROW_GROUP),
            "instances": (instances_to_table(scene), 1 << 16),
            "descriptions": (descriptions_to_table(scene), 1 << 16),
            "scenes": (scene_row(scene, num_frames, num_valid), 1),
        }
        for table, (data, group_rows) in tables.items():
            w = TableShardWriter(dataset_dir, table, scene.scene_id, group_rows, max_file_bytes)
            write.writers.append(w)
            w.write(data)
    except BaseException:
        write.abort()
        raise
    return write


def write_scene(
    dataset_dir: str | StoragePath,
    scene: Scene,
    report_entries: list[ReportEntry],
    *,
    fingerprint: str = "",
    frames_per_row_group: int = FRAMES_PER_ROW_GROUP,
    max_file_bytes: int = MAX_FILE_BYTES,
) -> dict:
    """Write all tables of ``scene`` and then its completion marker (`start_scene`, then `SceneWrite.finish`);
    returns the marker's content."""
    return start_scene(
        dataset_dir,
        scene,
        report_entries,
        fingerprint=fingerprint,
        frames_per_row_group=frames_per_row_group,
        max_file_bytes=max_file_bytes,
    ).finish()
