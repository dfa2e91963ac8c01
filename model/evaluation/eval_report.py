"""What `g3dlf eval` writes: the report of `model.evaluation.evaluate` as tables (terminal and Markdown), JSON and a
picture.

In: the report dict of `model.evaluation.evaluate.Evaluator.run` and its held-out examples
(`model.evaluation.evaluate.Example`).
Out: `tables` (title, header, rows per section: every figure per source with its count and baseline), `text_table`
for the terminal, `markdown`, `examples_picture` (per example: the scene's top view with the ground-truth target in
red beside the text's heat map over it, the peak cells numbered, as the paper's appendix figures) and
`write_report` (``OUT.json``, ``OUT.md`` and ``OUT.png`` beside it).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from PIL import Image

from g3dlf_data.inspection.pictures import save_png, side_by_side, stacked, text_panel
from g3dlf_data.storage import atomic_write_text
from model.evaluation.evaluate import TOP_K, Example
from model.evaluation.text_query import bev_background, cell_pixels, heat_picture, top_cells
from model.network.config import BEVConfig

Table = tuple[str, list[str], list[list[str]]]
TARGET_RGB = (220, 30, 30)
TARGET_DILATE_PX = 5  # the target's points are drawn this thick, so thin objects (doors on a wall) show


def _f(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _segmentation_rows(by_source: dict[str, dict[str, Any]]) -> list[list[str]]:
    return [
        [
            source,
            str(f["rays"]),
            str(f["no_feature_rays"]),
            f"{_f(f['top1'])} ({_f(f['majority_rate'])})",
            f"{_f(f['balanced_acc'])} ({_f(f['chance'])}, C={f['balanced_classes']})",
            _f(f["miou"]),
            _f(f["macc"]),
        ]
        for source, f in by_source.items()
    ]


SEGMENTATION_HEADER = [
    "source",
    "rays",
    "no feature",
    "top-1 (majority)",
    "balanced acc (1/C)",
    "mIoU",
    "mAcc",
]


def tables(report: dict[str, Any]) -> list[Table]:
    """The report's sections as (title, header, rows)."""
    out: list[Table] = []
    for kind, title in (("view", "novel views"), ("bev", "BEV maps")):
        out.append(
            (
                f"open-vocabulary segmentation of {title} (vocabulary)",
                SEGMENTATION_HEADER,
                _segmentation_rows(report["segmentation"][kind]),
            )
        )
    if report.get("scannet20"):
        out.append(
            (
                "ScanNet-20 benchmark classes (ScanNet scenes)",
                ["rays of", *SEGMENTATION_HEADER[1:]],
                _segmentation_rows(
                    {"novel views": report["scannet20"]["view"], "BEV maps": report["scannet20"]["bev"]}
                ),
            )
        )
    rows = [
        [
            source,
            part,
            str(f["texts"]),
            f"{_f(f['acc1'])} ({_f(f['random_acc1'])})",
            f"{_f(f['acc5'])} ({_f(f['random_acc5'])})",
        ]
        for source, parts in report["localisation"].items()
        for part, f in parts.items()
    ]
    out.append(
        (
            "text localisation on whole-scene BEV maps",
            ["source", "targets", "texts", "Acc@1 (random cell)", f"Acc@{TOP_K} (random cells)"],
            rows,
        )
    )
    out.append(
        (
            "novel-view feature agreement with CLIP",
            ["source", "episodes", "cosine to the true image", "cosine to a random other frame"],
            [
                [s, str(f["episodes"]), _f(f["cosine"]), _f(f["random_frame_cosine"])]
                for s, f in report["agreement"].items()
            ],
        )
    )
    return out


def text_table(report: dict[str, Any]) -> str:
    """The tables aligned for a terminal."""
    lines = [
        f"{report['config']} model on {report['dataset']} split {report['split']}: {report['episodes']} episode(s) "
        f"over {report['scenes']} scene(s), seed {report['seed']}"
    ]
    for title, header, rows in tables(report):
        widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
        lines += ["", title, "  ".join(h.ljust(w) for h, w in zip(header, widths))]
        lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def markdown(report: dict[str, Any], picture: str | None) -> str:
    """The tables in Markdown, with the protocol in one paragraph and the picture linked."""
    lines = [
        f"# Evaluation of the {report['config']} model on split `{report['split']}`",
        "",
        f"Dataset `{report['dataset']}`; {report['episodes']} held-out episode(s) over {report['scenes']} scene(s), "
        f"seed {report['seed']}; model `{report['model']['source']}` (vocabulary: {report['model']['vocabulary']}). "
        "Baselines in brackets: the majority-class rate for top-1, 1 / C for balanced accuracy (C: classes with "
        "enough rays), a uniformly random feature-bearing cell for localisation, a random other frame of the scene "
        "for feature agreement. Rays that meet no feature point are counted apart, never scored.",
    ]
    for title, header, rows in tables(report):
        lines += ["", f"## {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(row) + " |" for row in rows]
    if picture:
        lines += ["", f"![held-out examples]({picture})"]
    return "\n".join(lines) + "\n"


def examples_picture(examples: Sequence[Example], bev: BEVConfig) -> Image.Image:
    """One row per example: the top view with the target in red | the heat map of the text, the best cells
    numbered; a caption with the text and whether the peak cell hit."""
    import cv2

    rows = []
    for example in examples:
        heat = example.heat
        factor = cell_pixels(heat)
        shape = (heat.grid[0] * factor, heat.grid[1] * factor)
        background = bev_background(example.points, example.window, bev, shape, factor)
        truth = background.copy()
        mine = example.points.instance_id == example.target
        row, col = np.floor(example.window.grid_position(example.points.xyz[mine, :2], bev) * factor).astype(int).T
        inside = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
        mask = np.zeros(shape, np.uint8)
        mask[row[inside], col[inside]] = 1
        truth[cv2.dilate(mask, np.ones((TARGET_DILATE_PX, TARGET_DILATE_PX), np.uint8)) > 0] = TARGET_RGB
        maps = side_by_side([Image.fromarray(truth), heat_picture(heat, top_cells(heat, TOP_K), background)])
        caption = text_panel(
            [
                f'{example.scene_id}: "{example.text}"',
                f"left: target instance {example.target} in red; right: score of every cell, best {TOP_K} numbered; "
                f"peak cell {'hits' if example.hit else 'misses'} the target",
            ],
            maps.width,
            size=13,
        )
        rows.append(stacked([caption, maps], gap=4))
    return stacked(rows) if rows else text_panel(["no held-out description to show"], 400)


def write_report(
    report: dict[str, Any], examples: Sequence[Example], bev: BEVConfig, out_json: str | Path
) -> tuple[Path, Path, Path]:
    """``out_json``, the Markdown summary and the examples' PNG beside it (same name, .md / .png)."""
    out_json = Path(out_json)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    png, md = out_json.with_suffix(".png"), out_json.with_suffix(".md")
    save_png(examples_picture(examples, bev), png)
    atomic_write_text(out_json, json.dumps(report, indent=1) + "\n")
    atomic_write_text(md, markdown(report, png.name))
    return out_json, md, png
