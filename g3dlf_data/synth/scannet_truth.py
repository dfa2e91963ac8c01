"""The ground truth of a synthetic ScanNet v2 scene: the label table its .tsv is written from, and the objects,
poses and intrinsics each written scene was rendered with.

In: nothing (plain data). Out: `SynthObject` and `SynthScene`, which `g3dlf_data.synth.scannet` fills and
`g3dlf_data.synth.annotations` and the tests read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from g3dlf_data.scan.geometry import transform_points
from g3dlf_data.scan.scene import Intrinsics
from g3dlf_data.synth.room import Room

TSV_COLUMNS = (
    "id", "raw_category", "category", "count", "nyu40id", "eigen13id", "nyuClass", "nyu40class", "eigen13class",
    "ModelNet40", "ModelNet10", "ShapeNetCore55", "synsetoffset", "wnsynsetid", "wnsynsetkey", "mpcat40", "mpcat40index",
)
# A subset of scannetv2-labels.combined.tsv in its schema: every raw category the rooms use, plus a few more.
LABEL_ROWS: tuple[tuple[str, ...], ...] = (
    ("1", "wall", "wall", "8277", "1", "12", "wall", "wall", "Wall", "", "", "", "", "n04546855", "wall.n.01", "wall", "1"),
    ("2", "chair", "chair", "4646", "5", "4", "chair", "chair", "Chair", "chair", "chair", "chair", "03001627", "n03001627", "chair.n.01", "chair", "3"),
    ("3", "floor", "floor", "2203", "2", "5", "floor", "floor", "Floor", "", "", "", "", "n03365592", "floor.n.01", "floor", "2"),
    ("4", "table", "table", "1170", "7", "10", "table", "table", "Table", "table", "table", "table", "04379243", "n04379243", "table.n.02", "table", "5"),
    ("5", "door", "door", "1145", "8", "12", "door", "door", "Wall", "door", "", "", "", "n03221720", "door.n.01", "door", "4"),
    ("6", "couch", "couch", "1007", "6", "9", "sofa", "sofa", "Sofa", "sofa", "sofa", "sofa", "04256520", "n04256520", "sofa.n.01", "sofa", "10"),
    ("7", "cabinet", "cabinet", "731", "3", "6", "cabinet", "cabinet", "Furniture", "", "", "cabinet", "02933112", "n02933112", "cabinet.n.01", "cabinet", "7"),
    ("8", "shelf", "shelf", "641", "15", "6", "shelves", "shelves", "Furniture", "bookshelf", "bookshelf", "", "02871439", "n02871439", "bookshelf.n.01", "shelving", "31"),
    ("9", "desk", "desk", "680", "14", "10", "desk", "desk", "Table", "desk", "desk", "table", "04379243", "n03179701", "desk.n.01", "table", "5"),
    ("10", "office chair", "office chair", "595", "5", "4", "chair", "chair", "Chair", "chair", "chair", "chair", "03001627", "n04373704", "swivel_chair.n.01", "chair", "3"),
    ("11", "bed", "bed", "370", "4", "1", "bed", "bed", "Bed", "bed", "bed", "bed", "02818832", "n02818832", "bed.n.01", "bed", "11"),
    ("12", "trash can", "trash can", "369", "39", "6", "garbage bin", "otherfurniture", "Furniture", "", "", "trash bin", "02747177", "n02747177", "ashcan.n.01", "objects", "39"),
    ("13", "pillow", "pillow", "341", "18", "7", "pillow", "pillow", "Objects", "", "", "pillow", "03938244", "n03938244", "pillow.n.01", "cushion", "8"),
    ("14", "sink", "sink", "298", "34", "7", "sink", "sink", "Objects", "sink", "", "", "", "n04223580", "sink.n.01", "sink", "15"),
    ("15", "picture", "picture", "273", "11", "8", "picture", "picture", "Picture", "", "", "", "", "n03931044", "picture.n.01", "picture", "6"),
    ("16", "window", "window", "250", "9", "13", "window", "window", "Window", "", "", "", "", "n04587648", "window.n.01", "window", "9"),
    ("17", "toilet", "toilet", "248", "33", "7", "toilet", "toilet", "Objects", "toilet", "toilet", "", "", "n04446276", "toilet.n.01", "toilet", "18"),
    ("18", "bookshelf", "bookshelf", "241", "10", "6", "bookshelf", "bookshelf", "Furniture", "bookshelf", "bookshelf", "bookshelf", "02871439", "n02871439", "bookshelf.n.01", "shelving", "31"),
    ("19", "monitor", "monitor", "234", "40", "7", "monitor", "otherprop", "Objects", "monitor", "monitor", "monitor", "03211117", "n03782190", "monitor.n.04", "objects", "39"),
    ("21", "curtain", "curtain", "219", "16", "13", "curtain", "curtain", "Window", "curtain", "", "", "", "n03151077", "curtain.n.01", "curtain", "12"),
    ("24", "coffee table", "coffee table", "192", "7", "10", "coffee table", "table", "Table", "table", "table", "table", "04379243", "n03063968", "coffee_table.n.01", "table", "5"),
    ("26", "box", "box", "163", "29", "7", "box", "box", "Objects", "", "", "", "", "n02883344", "box.n.01", "objects", "39"),
    ("28", "lamp", "lamp", "151", "35", "7", "lamp", "lamp", "Objects", "lamp", "lamp", "lamp", "03636649", "n03636649", "lamp.n.02", "lighting", "28"),
    ("33", "nightstand", "nightstand", "114", "32", "6", "night stand", "night stand", "Furniture", "night_stand", "night_stand", "", "", "n03015254", "chest_of_drawers.n.01", "chest_of_drawers", "13"),
)
NYU40_OF_LABEL = {row[1]: int(row[4]) for row in LABEL_ROWS}


@dataclass(frozen=True)
class SynthObject:
    """Ground truth of one annotated object: ``object_id`` = aggregation objectId = ScanRefer object_id."""

    object_id: int
    label: str  # raw category (tsv raw_category)
    nyu40_id: int
    aabb: np.ndarray  # (2, 3) min/max corner in the aligned frame


@dataclass
class SynthScene:
    """Ground truth of one written scene (``room`` is the aligned-frame generator output)."""

    scene_id: str
    split: str
    scene_dir: Path
    room: Room
    axis_alignment: np.ndarray  # (4, 4) aligned = A @ raw; not written to the txt of test scenes
    objects: list[SynthObject]  # annotated objects, index == object_id
    aligned_poses: np.ndarray  # (F, 4, 4) OpenCV camera_to_world used to render each frame (also where .sens holds -inf)
    invalid_pose_frames: tuple[int, ...]
    color_intrinsics: Intrinsics
    depth_intrinsics: Intrinsics

    def raw_vertices(self) -> np.ndarray:
        """(N, 3) float32 mesh vertices in the raw frame, exactly as the PLY files store them."""
        return transform_points(np.linalg.inv(self.axis_alignment), self.room.vertices).astype(np.float32)

    def vertex_nyu40(self) -> np.ndarray:
        """(N,) NYU40 id per vertex (the labels.ply ``label``), 0 where unannotated."""
        per_object = np.array([NYU40_OF_LABEL[obj.label] if obj.annotated else 0 for obj in self.room.objects], dtype=np.uint16)
        return per_object[self.room.vertex_object]
