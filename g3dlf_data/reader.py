"""Read an ingested dataset back: scenes, frame metadata, selected frames, points, instances, descriptions.

Reads go straight to the Parquet shards through the manifest (no catalog connection needed), and a
frame read touches only the row groups that hold the wanted frames. Nothing is opened until first
use, so a `DatasetReader` can be created in a parent process and used in `spawn` workers, and
reading never modifies the dataset.
"""

from __future__ import annotations

import difflib
import json
from functools import cached_property
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from g3dlf_data.errors import DatasetError
from g3dlf_data.manifest import load_manifest
from g3dlf_data.scene import Intrinsics

FRAME_METADATA = ("frame_index", "view_name", "timestamp_us", "pose_valid", "camera_to_world", "camera_model",
                  "color_width", "color_height", "color_fx", "color_fy", "color_cx", "color_cy",
                  "depth_width", "depth_height", "depth_fx", "depth_fy", "depth_cx", "depth_cy",
                  "color_encoding", "depth_encoding", "depth_scale", "depth_kind")


class FrameTable:
    """Metadata of all frames of a scene (no image bytes), as numpy arrays."""

    def __init__(self, table: pa.Table):
        self.table = table
        self.frame_index = table["frame_index"].to_numpy()
        self.pose_valid = table["pose_valid"].to_numpy(zero_copy_only=False)
        flat = table["camera_to_world"].combine_chunks().flatten().to_numpy()
        self.camera_to_world = flat.reshape(-1, 4, 4)

    def __len__(self) -> int:
        return len(self.frame_index)

    def row(self, frame_index: int) -> int:
        hit = np.flatnonzero(self.frame_index == frame_index)
        if not len(hit):
            raise DatasetError(f"no frame {frame_index} (frames {self.frame_index.min()}..{self.frame_index.max()})")
        return int(hit[0])

    def intrinsics(self, row: int, which: str = "depth") -> Intrinsics:
        t = self.table
        return Intrinsics(t[f"{which}_width"][row].as_py(), t[f"{which}_height"][row].as_py(), t[f"{which}_fx"][row].as_py(),
                          t[f"{which}_fy"][row].as_py(), t[f"{which}_cx"][row].as_py(), t[f"{which}_cy"][row].as_py(),
                          t["camera_model"][row].as_py())


class DatasetReader:
    """Lazy, read-only access to one dataset directory."""

    def __init__(self, dataset_dir: str | Path):
        self.dataset_dir = Path(dataset_dir)
        load_manifest(self.dataset_dir)  # fail early with a clear message

    @cached_property
    def manifest(self) -> dict:
        return load_manifest(self.dataset_dir)

    @cached_property
    def _files(self) -> dict[tuple[str, str], list[Path]]:
        out: dict[tuple[str, str], list[Path]] = {}
        for f in self.manifest["files"]:
            out.setdefault((f["table"], f["scene_id"]), []).append(self.dataset_dir / f["path"])
        return {k: sorted(v) for k, v in out.items()}

    @cached_property
    def scenes_table(self) -> pa.Table:
        paths = [p for (table, _), ps in self._files.items() if table == "scenes" for p in ps]
        return pa.concat_tables(pq.read_table(p) for p in sorted(paths)) if paths else pa.table({"scene_id": []})

    @cached_property
    def _scene_rows(self) -> dict[str, dict]:
        """scene_id -> its scenes-table row, converted once (every read checks the scene id against it)."""
        return {r["scene_id"]: r for r in self.scenes_table.to_pylist()}

    def scene_ids(self, *, source: str | None = None, split: str | None = None) -> list[str]:
        rows = self._scene_rows.values()
        return sorted(r["scene_id"] for r in rows if (source is None or r["source"] == source) and (split is None or r["split"] == split))

    def check_scene(self, scene_id: str) -> None:
        if scene_id not in self._scene_rows:
            known = self.scene_ids()
            near = difflib.get_close_matches(scene_id, known, n=5, cutoff=0.5)
            raise DatasetError(f"{self.dataset_dir}: unknown scene {scene_id!r}; " +
                               (f"near matches: {', '.join(near)}" if near else f"the dataset has {len(known)} scene(s)"))

    def scene(self, scene_id: str) -> dict:
        """The scene's row with ``transforms`` and ``metadata`` decoded and 4x4 arrays for matrices."""
        self.check_scene(scene_id)
        row = dict(self._scene_rows[scene_id])
        row["raw_to_world"] = np.asarray(row["raw_to_world"]).reshape(4, 4)
        row["transforms"] = {k: np.asarray(v).reshape(4, 4) for k, v in json.loads(row.pop("transforms_json")).items()}
        row["metadata"] = json.loads(row.pop("metadata_json"))
        return row

    def _read(self, table: str, scene_id: str, columns: Sequence[str] | None = None) -> pa.Table:
        self.check_scene(scene_id)
        paths = self._files.get((table, scene_id), [])
        return pa.concat_tables(pq.read_table(p, columns=list(columns) if columns else None) for p in paths)

    def frames(self, scene_id: str) -> FrameTable:
        """Metadata of every frame of the scene (poses, intrinsics, encodings; no image bytes)."""
        return FrameTable(self._read("frames", scene_id, FRAME_METADATA))

    def read_frames(self, scene_id: str, frame_indices: Sequence[int], columns: Sequence[str] = ("color", "depth")) -> dict[int, dict]:
        """``{frame_index: {column: value}}`` for the wanted frames, reading only the row groups that hold them."""
        self.check_scene(scene_id)
        wanted = set(int(i) for i in frame_indices)
        out: dict[int, dict] = {}
        for path in self._files.get(("frames", scene_id), []):
            pf = pq.ParquetFile(path)
            col = pf.schema_arrow.get_field_index("frame_index")
            for rg in range(pf.metadata.num_row_groups):
                stats = pf.metadata.row_group(rg).column(col).statistics
                if stats is not None and stats.has_min_max and not any(stats.min <= i <= stats.max for i in wanted):
                    continue
                t = pf.read_row_group(rg, columns=["frame_index", *columns])
                for row, index in enumerate(t["frame_index"].to_pylist()):
                    if index in wanted:
                        out[index] = {c: t[c][row].as_py() for c in columns}
        missing = wanted - set(out)
        if missing:
            raise DatasetError(f"{self.dataset_dir}: scene {scene_id} has no frame(s) {sorted(missing)[:10]}")
        return out

    def points(self, scene_id: str, columns: Sequence[str] = ("x", "y", "z", "instance_id")) -> dict[str, np.ndarray]:
        t = self._read("points", scene_id, columns)
        return {c: t[c].to_numpy() for c in columns}

    def instances(self, scene_id: str) -> list[dict]:
        return self._read("instances", scene_id).to_pylist()

    def descriptions(self, scene_id: str) -> list[dict]:
        return self._read("descriptions", scene_id).to_pylist()
