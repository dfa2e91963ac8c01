"""The ingest report: every skipped or flagged frame, scene and annotation, with reason and count.

Readers get a `SceneReport` and call `skip`/`flag`; nothing is dropped silently. Reports are plain
data so worker processes can send them back to the parent, which merges them into `IngestReport`.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class ReportEntry:
    scene_id: str
    item: str  # "frame" | "scene" | "annotation" | "instance" | "point" | "file"
    action: str  # "skipped" (left out of the dataset) | "flagged" (kept, but worth knowing)
    reason: str  # short stable code, e.g. "invalid_pose", "unknown_object"
    file: str
    count: int = 1
    detail: str = ""


@dataclass
class SceneReport:
    """Collects the entries of one scene; cheap to pickle across processes."""

    scene_id: str
    entries: list[ReportEntry] = field(default_factory=list)

    def skip(self, item: str, reason: str, file: str | Path, count: int = 1, detail: str = "") -> None:
        self.entries.append(ReportEntry(self.scene_id, item, "skipped", reason, str(file), count, detail))

    def flag(self, item: str, reason: str, file: str | Path, count: int = 1, detail: str = "") -> None:
        self.entries.append(ReportEntry(self.scene_id, item, "flagged", reason, str(file), count, detail))


@dataclass
class IngestReport:
    """The whole run's report, written as JSON plus a short human summary."""

    source: str
    scenes_written: list[str] = field(default_factory=list)
    scenes_resumed: list[str] = field(default_factory=list)
    scenes_failed: dict[str, str] = field(default_factory=dict)
    scenes_skipped: dict[str, str] = field(default_factory=dict)
    entries: list[ReportEntry] = field(default_factory=list)

    def add(self, scene_report: SceneReport) -> None:
        self.entries.extend(scene_report.entries)

    def totals(self) -> dict[str, int]:
        """Counts per (action, item, reason), e.g. ``{"skipped frame invalid_pose": 3}``."""
        counts: Counter[str] = Counter()
        for e in self.entries:
            counts[f"{e.action} {e.item} {e.reason}"] += e.count
        return dict(sorted(counts.items()))

    def summary(self) -> str:
        lines = [
            f"ingest {self.source}: {len(self.scenes_written)} scene(s) written, "
            f"{len(self.scenes_resumed)} already complete (resumed), {len(self.scenes_skipped)} skipped, "
            f"{len(self.scenes_failed)} failed"
        ]
        for scene_id, message in sorted(self.scenes_failed.items()):
            lines.append(f"  FAILED {scene_id}: {message}")
        for key, count in self.totals().items():
            lines.append(f"  {count:>7}  {key}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {
            "source": self.source,
            "scenes_written": sorted(self.scenes_written),
            "scenes_resumed": sorted(self.scenes_resumed),
            "scenes_failed": dict(sorted(self.scenes_failed.items())),
            "scenes_skipped": dict(sorted(self.scenes_skipped.items())),
            "totals": self.totals(),
            "entries": [asdict(e) for e in self.entries],
        }

    def write(self, dataset_dir: Path) -> Path:
        """Write ``reports/ingest-<source>.json`` and ``.txt``; returns the JSON path."""
        from g3dlf_data.storage import atomic_write_text

        reports = dataset_dir / "reports"
        reports.mkdir(parents=True, exist_ok=True)
        path = reports / f"ingest-{self.source}.json"
        atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")
        atomic_write_text(reports / f"ingest-{self.source}.txt", self.summary() + "\n")
        return path
