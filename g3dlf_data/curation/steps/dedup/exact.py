"""`dedup_exact`: one copy of each text said of the same target, across sources.

Two descriptions are duplicates when they have the same target (the same instance, or both scene-level) and the
same text after case folding, whitespace collapsing and dropping a trailing full stop. The copy kept is the one
whose source comes first in ``priority`` (shell-style patterns, first match wins; human-written before LLM- and
template-written by default), then the smallest description id. A recipe may give its own ``priority``.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from g3dlf_data.curation.scene_batch import SceneBatch
from g3dlf_data.curation.steps.base import Drops, Step, keys_to_groups, no_drops

SOURCE_PRIORITY = [
    "scanrefer",
    "nr3d",
    "*human*",
    "*gpt*",
    "sceneverse/*",
    "sr3d",
    "vla3d",
    "*template*",
    "*",
]  # human-written, LLM-written, then template-written; a source no pattern matches comes last


def source_ranks(sources: np.ndarray, priority: list[str]) -> np.ndarray:
    """Each source's position in ``priority`` (its first matching pattern), len(priority) when none matches."""
    rank_of = {
        s: next((n for n, pattern in enumerate(priority) if fnmatch.fnmatchcase(s, pattern)), len(priority))
        for s in set(sources.tolist())
    }
    return np.asarray([rank_of[s] for s in sources], dtype=np.int64)


@dataclass
class DedupExact(Step):
    name: ClassVar[str] = "dedup_exact"
    priority: list[str] = field(default_factory=lambda: list(SOURCE_PRIORITY))

    def check(self) -> None:
        if not isinstance(self.priority, list) or not all(isinstance(p, str) for p in self.priority):
            raise ValueError("priority must be a list of source names or patterns")

    def drop(self, batch: SceneBatch, rows: np.ndarray) -> Drops:
        if len(rows) < 2:
            return no_drops()
        groups = keys_to_groups(list(zip(batch.instance_ids[rows].tolist(), batch.normalised_texts[rows].tolist())))
        ranks = source_ranks(batch.sources[rows], self.priority)
        # rows are in description-id order, so a stable sort by (group, rank) puts each group's keeper first
        order = np.lexsort((ranks, groups))
        first = np.ones(len(order), dtype=bool)
        first[1:] = groups[order][1:] != groups[order][:-1]
        keeper_of_group = rows[order[first]]
        dropped = order[~first]
        keepers = keeper_of_group[np.searchsorted(groups[order[first]], groups[dropped])]
        ids = batch.description_ids
        return rows[dropped], [f"same text as {ids[k]}" for k in keepers]
