"""`sources {include | exclude}`: the description sources a selection holds (`by_label.ByLabel`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from g3dlf_data.curation.scene_batch import SceneBatch
from g3dlf_data.curation.steps.subset.by_label import ByLabel


@dataclass
class Sources(ByLabel):
    name: ClassVar[str] = "sources"
    label: ClassVar[str] = "source"

    def _labels(self, batch: SceneBatch) -> np.ndarray:
        return batch.sources
