"""What `g3dlf eval` writes: the report of `model.evaluation.evaluate` as tables (terminal and Markdown), JSON and a
picture.

In: the report dict of `model.evaluation.evaluate.Evaluator.run` and its held-out examples
(`model.evaluation.evaluate.Example`).
Out: `tables` (title, header, rows per section: first the headline figures with their intervals against each
baseline, then every figure per source with its count and baselines), `text_table` for the terminal, `markdown` (with
the per-category table and the 5 best and worst categories), `examples_picture` (per example: the scene's top view
with the ground-truth target in red beside the text's heat map over it, the peak cells numbered, as the paper's
appendix figures) and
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
from model.evaluation.evaluate import LOCALISATION_FIGURES, MIN_RAYS, OVERALL, TOP_K, Example
from model.evaluation.intervals import distinct_top_positions
from model.evaluation.text_query import HeatMap, ScenePoints, bev_background, cell_pixels, cell_records, heat_picture
from model.network.config import BEVConfig

Table = tuple[str, list[str], list[list[str]]]
TARGET_RGB = (220, 30, 30)
TARGET_DILATE_PX = 5  # the target's points are drawn this thick, so thin objects (doors on a wall) show


def _f(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _ci(figures: dict[str, Any], name: str) -> str:
    """A figure with its 95% interval: ``0.306 [0.251, 0.362]``."""
    bounds = figures.get("intervals", {}).get(name)
    return _f(figures.get(name)) + (f" [{_f(bounds[0])}, {_f(bounds[1])}]" if bounds else "")


def _against(figures: dict[str, Any], figure: str, baseline: str | None) -> str:
    """A baseline with its interval and whether the model's paired interval lies above it."""
    if baseline is None or baseline not in figures:
        return "-"
    verdict = figures.get("versus", {}).get(figure, {}).get(baseline)
    return _ci(figures, baseline) + (f" ({verdict})" if verdict else "")


def _segmentation_rows(by_source: dict[str, dict[str, Any]]) -> list[list[str]]:
    return [
        [
            source,
            str(f["rays"]),
            str(f["no_feature_rays"]),
            f"{_ci(f, 'top1')} ({_f(f['majority_rate'])})",
            f"{_ci(f, 'balanced_acc')} ({_f(f['chance'])}, C={f['balanced_classes']})",
            f"{_ci(f, 'miou')} ({_f(f['prior_miou'])})",
            f"{_ci(f, 'macc')} ({_f(f['prior_macc'])})",
            " / ".join(_f(f.get(f"lift_{n}")) for n in ("top1", "balanced_acc", "miou")),
        ]
        for source, f in by_source.items()
    ]


SEGMENTATION_HEADER = [
    "source",
    "rays",
    "no feature",
    "top-1 [95% CI] (majority)",
    "balanced acc (1/C)",
    "mIoU (prior)",
    "mAcc (prior)",
    "lift: top-1 / bal. acc / mIoU",
]
HEADLINE_HEADER = ["figure", "model [95% CI]", "chance", "text-blind prior", "lift (no field)"]
SEGMENTATION_BASELINES = {  # figure -> (chance, prior, lift)
    "top1": (None, "majority_rate", "lift_top1"),
    "balanced_acc": ("chance", None, "lift_balanced_acc"),
    "miou": (None, "prior_miou", "lift_miou"),
    "macc": (None, "prior_macc", "lift_macc"),
}
LOCALISATION_NAMES = {"acc1": "Acc@1", "acc5": f"Acc@{TOP_K} (distinct instances)"}
BEST_WORST = 5


def _localisation_name(figure: str) -> str:
    return LOCALISATION_NAMES.get(figure, figure.replace("acc_", "Acc@"))


def headline_rows(report: dict[str, Any]) -> list[list[str]]:
    """One row per overall figure: the model with its interval, then each baseline with its interval and whether
    the model's paired interval lies above it ("above"), below it or overlaps it."""
    rows = []

    def add(label: str, figures: dict[str, Any], figure: str, baselines: tuple[str | None, ...]) -> None:
        rows.append([label, _ci(figures, figure), *(_against(figures, figure, b) for b in baselines)])

    for kind, title in (("view", "novel views"), ("bev", "BEV maps")):
        overall = report["segmentation"][kind][OVERALL]
        for figure, baselines in SEGMENTATION_BASELINES.items():
            add(f"{title}: {figure}", overall, figure, baselines)
    scannet20 = report.get("scannet20") or {}
    for kind, title in (("view", "novel views"), ("bev", "BEV maps")):
        if scannet20.get(kind):
            add(
                f"ScanNet-20 {title}: balanced_acc",
                scannet20[kind],
                "balanced_acc",
                SEGMENTATION_BASELINES["balanced_acc"],
            )
    located = report["localisation"][OVERALL]["all"]
    for figure in LOCALISATION_FIGURES:
        add(
            f"localisation: {_localisation_name(figure)}",
            located,
            figure,
            (f"random_{figure}", f"prior_{figure}", f"lift_{figure}"),
        )
    add("agreement: cosine", report["agreement"][OVERALL], "cosine", ("random_frame_cosine", None, None))
    return rows


def tables(report: dict[str, Any]) -> list[Table]:
    """The report's sections as (title, header, rows)."""
    out: list[Table] = [("headline figures (overall)", HEADLINE_HEADER, headline_rows(report))]
    for kind, title in (("view", "novel views"), ("bev", "BEV maps")):
        out.append(
            (
                f"open-vocabulary segmentation of {title} (vocabulary)",
                SEGMENTATION_HEADER,
                _segmentation_rows(report["segmentation"][kind]),
            )
        )
    scannet20 = report.get("scannet20")
    if scannet20:
        title = f"ScanNet-20 benchmark classes (ScanNet scenes; {scannet20['prompt']} prompt '{scannet20['template']}')"
        if scannet20.get("view"):
            rows = _segmentation_rows({"novel views": scannet20["view"], "BEV maps": scannet20["bev"]})
            out.append((title, ["rays of", *SEGMENTATION_HEADER[1:]], rows))
        if not scannet20.get("view"):
            out.append((title, ["note"], [[scannet20["note"]]]))
    rows = [
        [
            source,
            part,
            str(f["texts"]),
            *(
                f"{_ci(f, n)} ({_f(f.get(f'random_{n}'))} / {_f(f.get(f'prior_{n}'))} / {_f(f.get(f'lift_{n}'))})"
                for n in ("acc1", "acc5", "acc_0.5m", "acc_1.0m")
            ),
        ]
        for source, parts in report["localisation"].items()
        for part, f in parts.items()
    ]
    out.append(
        (
            "text localisation on whole-scene BEV maps (baselines: random / text-blind prior / lift)",
            ["source", "targets", "texts", "Acc@1", f"Acc@{TOP_K} (distinct instances)", "Acc@0.5m", "Acc@1.0m"],
            rows,
        )
    )
    out.append(
        (
            "novel-view feature agreement with CLIP",
            ["source", "episodes", "cosine to the true image", "cosine to a random other frame"],
            [
                [s, str(f["episodes"]), _ci(f, "cosine"), _ci(f, "random_frame_cosine")]
                for s, f in report["agreement"].items()
            ],
        )
    )
    return out


def category_rows(report: dict[str, Any], kind: str = "view") -> list[list[str]]:
    """The per-category table of a segmentation (overall): rays, recall, IoU, by rays (most first)."""
    per_class = report["segmentation"][kind][OVERALL]["per_class"]
    ordered = sorted(per_class.items(), key=lambda item: (-item[1]["rays"], item[0]))
    return [[name, str(f["rays"]), _f(f["recall"]), _f(f["iou"])] for name, f in ordered]


def best_and_worst(report: dict[str, Any], kind: str = "view", count: int = BEST_WORST) -> tuple[list[str], list[str]]:
    """The ``count`` categories with the highest and with the lowest recall, among those with enough rays to count
    in balanced accuracy."""
    per_class = report["segmentation"][kind][OVERALL]["per_class"]
    counted = sorted(
        ((f["recall"], name) for name, f in per_class.items() if f["rays"] >= MIN_RAYS and f["recall"] is not None),
        key=lambda item: (-item[0], item[1]),
    )
    best = [f"{name} {recall:.3f}" for recall, name in counted[:count]]
    worst = [f"{name} {recall:.3f}" for recall, name in counted[::-1][:count]]
    return best, worst


def _summary_line(report: dict[str, Any]) -> str:
    boot = report.get("bootstrap", {})
    return (
        f"{report['config']} model on {report['dataset']} split {report['split']}: {report['episodes']} episode(s) "
        f"over {report['scenes']} scene(s), seed {report['seed']}; descriptions: {report.get('descriptions', 'all')}; "
        f"95% intervals from {boot.get('resamples', 0)} bootstrap resamples of the scenes"
    )


def text_table(report: dict[str, Any]) -> str:
    """The tables aligned for a terminal."""
    lines = [_summary_line(report), *(f"note: {note}" for note in report.get("notes", []))]
    for title, header, rows in tables(report):
        widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
        lines += ["", title, "  ".join(h.ljust(w) for h, w in zip(header, widths))]
        lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *("| " + " | ".join(r) + " |" for r in rows)]


def markdown(report: dict[str, Any], picture: str | None) -> str:
    """The tables in Markdown, with the protocol in one paragraph, the per-category table and the picture linked."""
    lines = [
        f"# Evaluation of the {report['config']} model on split `{report['split']}`",
        "",
        f"Dataset `{report['dataset']}`; {report['episodes']} held-out episode(s) over {report['scenes']} scene(s), "
        f"seed {report['seed']}; model `{report['model']['source']}` (vocabulary: {report['model']['vocabulary']}; "
        f"CLIP: {report['model'].get('clip', 'unknown')}); descriptions: {report.get('descriptions', 'all')}. "
        "Every figure carries a bootstrap 95% interval over scenes "
        f"({report.get('bootstrap', {}).get('resamples', 0)} seeded resamples). Beside each baseline: whether the "
        "paired interval of (model - baseline) lies above 0 (**above**: the interval excludes the baseline), below "
        "it, or holds it (**overlaps**: not distinguishable on these scenes). Baselines: chance (1 / C for balanced "
        "accuracy, a uniformly random feature-bearing cell for localisation, 5 distinct random instances drawn as the "
        "cells are for Acc@5, a random other frame of the scene for feature agreement); the text-blind prior (the "
        "most frequent class for every ray; the instances of the most frequent target category); lift (CLIP patch "
        "features of the context frames that see each point, averaged, no learned field). Rays that meet no feature "
        "point are counted apart, never scored.",
        *(f"\n**Note.** {note}" for note in report.get("notes", [])),
    ]
    for title, header, rows in tables(report):
        lines += ["", f"## {title}", "", *_markdown_table(header, rows)]
    best, worst = best_and_worst(report)
    lines += [
        "",
        "## novel views per category (overall, by rays)",
        "",
        f"Best {BEST_WORST} by recall (categories with >= {MIN_RAYS} rays): {', '.join(best) or '-'}.  ",
        f"Worst {BEST_WORST}: {', '.join(worst) or '-'}.",
        "",
        *_markdown_table(["category", "rays", "recall", "IoU"], category_rows(report)),
    ]
    if picture:
        lines += ["", f"![held-out examples]({picture})"]
    return "\n".join(lines) + "\n"


def distinct_peak_cells(heat: HeatMap, points: ScenePoints, count: int) -> list[dict[str, Any]]:
    """The peak cell of each of the ``count`` best distinct instances, best first, as `top_cells` gives cells: the
    candidates Acc@k counts (the cells on no instance are one candidate together, as there)."""
    flat = np.flatnonzero(heat.has_features.reshape(-1))
    labels = points.instances_at(heat.world.reshape(-1, 3)[flat])
    return cell_records(heat, flat[distinct_top_positions(heat.scores.reshape(-1)[flat], labels, count)])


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
        peaks = distinct_peak_cells(heat, example.points, TOP_K)
        maps = side_by_side([Image.fromarray(truth), heat_picture(heat, peaks, background)])
        caption = text_panel(
            [
                f'{example.scene_id}: "{example.text}"',
                f"left: target instance {example.target} in red; right: score of every cell, the peaks of the "
                f"{TOP_K} best distinct instances numbered (what Acc@{TOP_K} counts); "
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
