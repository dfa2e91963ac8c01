"""ScanRefer, Nr3D / Sr3D (ReferIt3D) and SceneVerse (ScanNet part) files for synthetic ScanNet scenes, templated from
their geometry.

In: the `SynthScene` ground truth of the train/val scenes (`g3dlf_data.synth.scannet_truth`).
Out (docs/dataset-formats.md §4, §5.1, §5.2):
```
ScanRefer/ScanRefer_filtered{,_train,_val}.json        JSON arrays, every field a string
ReferIt3D/nr3d.csv, ReferIt3D/sr3d.csv                 the released columns; list cells as Python literals
SceneVerse/ScanNet/scan_data/pcd_with_global_alignment/<scene>.pth   torch.save((xyz, rgb, sem_labels, instance))
SceneVerse/ScanNet/scan_data/instance_id_to_label/<scene>.pth        torch.save({objectId: raw category})
SceneVerse/ScanNet/annotations/refer/ssg_ref_rel2_template.json      target_id int, anchor_ids
SceneVerse/ScanNet/annotations/refer/ssg_obj_caption_gpt.json        target_id as a string
SceneVerse/ScanNet/annotations/refer/scene_cap.json                  [{scene_id, answers}]
SceneVerse/ScanNet/annotations/splits/scannetv2_{train,val}.txt      '\\n'-joined, no trailing newline
```
Walls and floor are never described (ScanRefer leaves them out too); every other annotated object gets
referrals naming its nearest annotated neighbour and how the two relate (on / under / next to / near).
"""

from __future__ import annotations

import csv
import json
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from g3dlf_data.synth.room import STRUCTURE_LABELS
from g3dlf_data.synth.scannet_truth import SynthObject, SynthScene

SCENEVERSE_UNANNOTATED = -100
COLOR_NAMES = {
    "white": (235, 235, 235),
    "grey": (128, 128, 128),
    "black": (35, 35, 35),
    "brown": (140, 95, 60),
    "beige": (205, 190, 160),
    "red": (200, 55, 50),
    "orange": (220, 130, 60),
    "yellow": (225, 215, 90),
    "green": (70, 140, 80),
    "blue": (60, 90, 170),
    "purple": (140, 100, 165),
}
TOKEN_PATTERN = re.compile(r"\d+(?:\.\d+)?|[a-z]+|[^\sa-z\d]")


@dataclass(frozen=True)
class Referral:
    """A target, its nearest annotated neighbour and the relation between them, from the ground truth."""

    target: SynthObject
    anchor: SynthObject
    relation: str  # "on top of" | "under" | "next to" | "near"
    gap_m: float
    color: str
    placement: str  # where in the room, e.g. "against the wall"


def _aabb_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Euclidean gap between two (2, 3) boxes (0 when they touch or overlap)."""
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(a[0] - b[1], b[0] - a[1]))))


def _relation(target: np.ndarray, anchor: np.ndarray, gap: float) -> str:
    overlaps_in_plan = bool(np.all(target[0, :2] < anchor[1, :2]) and np.all(anchor[0, :2] < target[1, :2]))
    if overlaps_in_plan and abs(target[0, 2] - anchor[1, 2]) < 0.03:
        return "on top of"
    if overlaps_in_plan and abs(anchor[0, 2] - target[1, 2]) < 0.03:
        return "under"
    return "next to" if gap < 0.15 else "near"


def _color_name(rgb: np.ndarray) -> str:
    names = list(COLOR_NAMES)
    distances = np.linalg.norm(np.array([COLOR_NAMES[n] for n in names]) - rgb, axis=1)
    return names[int(np.argmin(distances))]


def _placement(aabb: np.ndarray, scene: SynthScene) -> str:
    half = np.array([scene.room.width, scene.room.depth]) / 2
    wall_gaps = np.concatenate([aabb[0, :2] + half, half - aabb[1, :2]])
    near_walls = int((wall_gaps < 0.15).sum())
    if near_walls >= 2:
        return "in the corner of the room"
    if near_walls == 1:
        return "against the wall"
    if np.linalg.norm(aabb.mean(axis=0)[:2]) < 0.5 * half.min():
        return "in the middle of the room"
    return "in the room"


def referrals(scene: SynthScene) -> list[Referral]:
    """One referral per describable object (everything annotated but walls and floor)."""
    describable = [obj for obj in scene.objects if obj.label not in STRUCTURE_LABELS]
    out = []
    for target in describable:
        others = [obj for obj in describable if obj.object_id != target.object_id]
        if not others:
            continue
        gaps = [_aabb_gap(target.aabb, other.aabb) for other in others]
        anchor = others[int(np.argmin(gaps))]
        gap = min(gaps)
        color = _color_name(scene.room.objects[target.object_id].color)
        out.append(
            Referral(
                target, anchor, _relation(target.aabb, anchor.aabb, gap), gap, color, _placement(target.aabb, scene)
            )
        )
    return out


def tokenize(text: str) -> list[str]:
    """Lower-case words, numbers and punctuation marks, as ScanRefer's ``token`` lists split them."""
    return TOKEN_PATTERN.findall(text.lower())


def _with_article(phrase: str) -> str:
    return ("an " if phrase[0] in "aeiou" else "a ") + phrase


def _plural(label: str) -> str:
    if label.endswith("shelf"):
        return label[:-1] + "ves"
    return label + ("es" if label.endswith(("s", "x", "ch", "sh")) else "s")


def _anchor_sentence(ref: Referral) -> str:
    anchor = ref.anchor.label
    if ref.relation == "on top of":
        return f"it stands on the {anchor}."
    if ref.relation == "under":
        return f"there is {_with_article(anchor)} on it."
    if ref.gap_m < 0.15:
        return f"the {anchor} is right beside it."
    return f"the {anchor} is about {max(0.5, round(ref.gap_m * 2) / 2):.1f} meters away."


def _scanrefer_texts(ref: Referral) -> list[str]:
    name = ref.target.label
    height = ref.target.aabb[1, 2] - ref.target.aabb[0, 2]
    return [
        f"this is {_with_article(ref.color)} {name}. it is {ref.relation} the {ref.anchor.label}.",
        f"the {name} is {ref.placement} and {height:.1f} meters tall. {_anchor_sentence(ref)}",
    ]


def write_scanrefer(root: Path, scenes: Sequence[SynthScene]) -> Path:
    """ScanRefer_filtered{,_train,_val}.json; returns the path of ScanRefer_filtered.json."""
    root.mkdir(parents=True, exist_ok=True)
    by_split: dict[str, list[dict[str, object]]] = {"train": [], "val": []}
    for scene in scenes:
        for ref in referrals(scene):
            for ann_id, text in enumerate(_scanrefer_texts(ref)):
                by_split[scene.split].append(
                    {
                        "scene_id": scene.scene_id,
                        "object_id": str(ref.target.object_id),
                        "object_name": ref.target.label.replace(" ", "_"),
                        "ann_id": str(ann_id),
                        "description": text,
                        "token": tokenize(text),
                    }
                )
    for split, records in by_split.items():
        (root / f"ScanRefer_filtered_{split}.json").write_text(json.dumps(records))
    path = root / "ScanRefer_filtered.json"
    path.write_text(json.dumps(by_split["train"] + by_split["val"]))
    return path


NR3D_COLUMNS = (
    "assignmentid",
    "stimulus_id",
    "utterance",
    "correct_guess",
    "speaker_id",
    "listener_id",
    "scan_id",
    "instance_type",
    "target_id",
    "tokens",
    "dataset",
    "mentions_target_class",
    "uses_object_lang",
    "uses_spatial_lang",
    "uses_color_lang",
    "uses_shape_lang",
)
SR3D_COLUMNS = (
    "scan_id",
    "target_id",
    "distractor_ids",
    "utterance",
    "stimulus_id",
    "coarse_reference_type",
    "reference_type",
    "instance_type",
    "anchors_types",
    "anchor_ids",
    "tokens",
    "dataset",
    "mentions_target_class",
    "correct_guess",
)
SR3D_REFERENCE = {
    "on top of": ("support", "on"),
    "under": ("vertical", "below"),
    "next to": ("horizontal", "closest"),
    "near": ("horizontal", "closest"),
}


def _stimulus_id(scene: SynthScene, target: SynthObject) -> str:
    """``<scan>-<class with '_'>-<objects of the class>-<target>-<distractors...>``, as ReferIt3D builds it."""
    same = [obj.object_id for obj in scene.objects if obj.label == target.label]
    distractors = [i for i in same if i != target.object_id]
    return "-".join(
        [scene.scene_id, target.label.replace(" ", "_"), str(len(same)), str(target.object_id), *map(str, distractors)]
    )


def write_referit3d(root: Path, scenes: Sequence[SynthScene]) -> tuple[Path, Path]:
    """``nr3d.csv`` (free-form utterances) and ``sr3d.csv`` (templated, with anchors) with the released columns,
    one row per describable object; returns their paths."""
    root.mkdir(parents=True, exist_ok=True)
    nr3d, sr3d = [], []
    for scene in scenes:
        for ref in referrals(scene):
            target, anchor = ref.target, ref.anchor
            stimulus = _stimulus_id(scene, target)
            distractors = [
                obj.object_id
                for obj in scene.objects
                if obj.label == target.label and obj.object_id != target.object_id
            ]
            spoken = f"the {ref.color} {target.label} {ref.placement}, {ref.relation} the {anchor.label}"
            nr3d.append(
                [
                    f"A{len(nr3d):05d}",
                    stimulus,
                    spoken,
                    "True",
                    f"speaker{len(nr3d) % 3}",
                    f"listener{len(nr3d) % 4}",
                    scene.scene_id,
                    target.label,
                    target.object_id,
                    repr(tokenize(spoken)),
                    "nr3d",
                    "True",
                    "True",
                    "True",
                    "True",
                    "False",
                ]
            )
            coarse, fine = SR3D_REFERENCE[ref.relation]
            templated = f"the {target.label} that is {ref.relation} the {anchor.label}"
            sr3d.append(
                [
                    scene.scene_id,
                    target.object_id,
                    repr(distractors),
                    templated,
                    stimulus,
                    coarse,
                    fine,
                    target.label,
                    repr([anchor.label]),
                    repr([anchor.object_id]),
                    repr(tokenize(templated)),
                    "sr3d",
                    "True",
                    "True",
                ]
            )
    paths = root / "nr3d.csv", root / "sr3d.csv"
    for path, columns, rows in zip(paths, (NR3D_COLUMNS, SR3D_COLUMNS), (nr3d, sr3d)):
        with open(path, "w", encoding="utf-8", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(columns)
            writer.writerows(rows)
    return paths


def _scene_caption(scene: SynthScene, refs: list[Referral]) -> list[str]:
    counts = Counter(obj.label for obj in scene.objects if obj.label not in STRUCTURE_LABELS)
    listing = ", ".join(
        f"{n} {_plural(label)}" if n > 1 else _with_article(label) for label, n in sorted(counts.items())
    )
    kind = scene.room.scene_type.split(" / ")[0].lower()
    first = f"this {kind} has {listing}."
    stacked = [f"a {r.target.label} stands on the {r.anchor.label}" for r in refs if r.relation == "on top of"]
    second = f"the room is about {scene.room.width:.1f} by {scene.room.depth:.1f} meters" + (
        f", and {stacked[0]}." if stacked else "."
    )
    return [first, second]


def write_sceneverse_scannet(root: Path, scenes: Sequence[SynthScene]) -> Path:
    """SceneVerse's ScanNet folder: point clouds, id->label maps, referrals, captions, splits; returns ``root``."""
    import torch  # heavy; only this writer needs it

    pcd_dir = root / "scan_data" / "pcd_with_global_alignment"
    label_dir = root / "scan_data" / "instance_id_to_label"
    refer_dir = root / "annotations" / "refer"
    split_dir = root / "annotations" / "splits"
    for folder in (pcd_dir, label_dir, refer_dir, split_dir):
        folder.mkdir(parents=True, exist_ok=True)
    rel2, captions, scene_caps = [], [], []
    for scene in scenes:
        alignment = scene.axis_alignment
        xyz = scene.raw_vertices().astype(np.float64) @ alignment[:3, :3].T + alignment[:3, 3]
        instance = scene.room.vertex_instance().astype(np.int64)
        instance[instance < 0] = SCENEVERSE_UNANNOTATED
        point_cloud = (xyz, scene.room.colors.astype(np.float64), scene.vertex_nyu40().astype(np.int64), instance)
        torch.save(point_cloud, pcd_dir / f"{scene.scene_id}.pth")
        torch.save({obj.object_id: obj.label for obj in scene.objects}, label_dir / f"{scene.scene_id}.pth")
        refs = referrals(scene)
        for ref in refs:
            rel2.append(
                {
                    "item_id": f"ssg_ref_rel2_template_{len(rel2):06d}",
                    "scan_id": scene.scene_id,
                    "target_id": ref.target.object_id,
                    "instance_type": ref.target.label,
                    "utterance": f"the {ref.target.label} is {ref.relation} the {ref.anchor.label}",
                    "anchor_ids": [ref.anchor.object_id],
                }
            )
            height = ref.target.aabb[1, 2] - ref.target.aabb[0, 2]
            captions.append(
                {
                    "item_id": f"ssg_obj_caption_gpt_{len(captions):06d}",
                    "scan_id": scene.scene_id,
                    "target_id": str(ref.target.object_id),
                    "instance_type": ref.target.label,
                    "utterance": f"{_with_article(ref.color).capitalize()} {ref.target.label} {ref.placement}, "
                    f"about {height:.1f} meters tall, {ref.relation} {_with_article(ref.anchor.label)}.",
                }
            )
        scene_caps.append({"scene_id": scene.scene_id, "answers": _scene_caption(scene, refs)})
    (refer_dir / "ssg_ref_rel2_template.json").write_text(json.dumps(rel2))
    (refer_dir / "ssg_obj_caption_gpt.json").write_text(json.dumps(captions))
    (refer_dir / "scene_cap.json").write_text(json.dumps(scene_caps))
    for split in ("train", "val"):
        ids = [scene.scene_id for scene in scenes if scene.split == split]
        (split_dir / f"scannetv2_{split}.txt").write_text("\n".join(ids))
    return root
