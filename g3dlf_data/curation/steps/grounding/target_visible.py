"""`target_visible`: drop descriptions whose target no (or too few) frames show, so they never supervise a ray.

"Shows" is what ``query-region --frame`` reports (`visibility.frames_seen`, computed once per scene and cached).
Scene-level descriptions have no target and are kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from g3dlf_data.curation.scene_batch import NO_INSTANCE, SceneBatch
from g3dlf_data.curation.steps.base import Drops, Step, no_drops


@dataclass
class TargetVisible(Step):
    name: ClassVar[str] = "target_visible"
    min_frames: int = 1

    def check(self) -> None:
        if self.min_frames < 1:
            raise ValueError(f"min_frames must be at least 1, got {self.min_frames}")

    def drop(self, batch: SceneBatch, rows: np.ndarray) -> Drops:
        targeted = rows[batch.instance_ids[rows] != NO_INSTANCE]
        if not len(targeted):
            return no_drops()
        seen = batch.per_instance(batch.frames_seen)[targeted]
        low = seen < self.min_frames
        return targeted[low], [f"target seen in {n} frame(s) (< {self.min_frames})" for n in seen[low].tolist()]
