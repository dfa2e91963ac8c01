"""Region-query results as text: a readable table, JSON or CSV (what `g3dlf-data query-region` and the demo print).

In: a `g3dlf_data.regions.queries.RegionResult` and a format name (``table``, ``json`` or ``csv``).
Out: one string (no trailing newline).
"""

from __future__ import annotations

import csv
import io
import json
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from g3dlf_data.regions.queries import RegionResult

RESULT_FORMATS = ("table", "json", "csv")
CSV_COLUMNS = (
    "scene_id",
    "instance_id",
    "category",
    "nyu40_id",
    "points_in_region",
    "point_count",
    "description_id",
    "granularity",
    "source",
    "text",
)


def format_result(result: RegionResult, fmt: str, max_texts: int = 3) -> str:
    """``result`` in ``fmt``; the table shows at most ``max_texts`` descriptions per instance (JSON and CSV: all)."""
    if fmt == "json":
        return json.dumps(result.to_json(), indent=1)
    if fmt == "csv":
        return _as_csv(result)
    if fmt == "table":
        return _as_table(result, max_texts)
    raise ValueError(f"unknown result format {fmt!r}; choose one of {', '.join(RESULT_FORMATS)}")


def _as_csv(result: RegionResult) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(CSV_COLUMNS)
    for h in result.instances:
        base = [result.scene_id, h.instance_id, h.category, h.nyu40_id, h.points_in_region, h.point_count]
        for d in h.descriptions or [None]:
            writer.writerow(
                base + ([d["description_id"], d["granularity"], d["source"], d["text"]] if d else ["", "", "", ""])
            )
    for d in result.scene_descriptions:
        writer.writerow(
            [result.scene_id, "", "", "", "", "", d["description_id"], d["granularity"], d["source"], d["text"]]
        )
    return buf.getvalue().rstrip("\n")


def _as_table(result: RegionResult, max_texts: int) -> str:
    region = {
        k: [round(v, 3) for v in val] if isinstance(val, list) else (round(val, 3) if isinstance(val, float) else val)
        for k, val in result.region.items()
    }
    lines = [f"{result.scene_id}  {json.dumps(region)}  -> {len(result.instances)} instance(s)"]
    if result.instances:
        lines.append(f"  {'id':>5}  {'category':<20} {'nyu40':>5}  {'points in region':>16}  texts")
    for h in result.instances:
        lines.append(
            f"  {h.instance_id:>5}  {h.category[:20]:<20} {h.nyu40_id:>5}  {h.points_in_region:>7}/{h.point_count:<8} "
            f" {len(h.descriptions)}"
        )
        for d in h.descriptions[:max_texts]:
            lines.append(f"         [{d['granularity']}, {d['source']}] {d['text']}")
    for d in result.scene_descriptions[:max_texts]:
        lines.append(f"  scene: [{d['source']}] {d['text']}")
    return "\n".join(lines)
