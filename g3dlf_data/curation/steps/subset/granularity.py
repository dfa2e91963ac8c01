"""`granularity {include | exclude}`: the granularities a selection holds (`by_label.ByLabel`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from g3dlf_data.curation.scene_batch import SceneBatch
from g3dlf_data.curation.steps.subset.by_label import ByLabel


@dataclass
class Granularity(ByLabel):
    name: ClassVar[str] = "granularity"
    label: ClassVar[str] = "granularity"

    def _labels(self, batch: SceneBatch) -> np.ndarray:
        return batch.granularities
