"""The registry of curation steps: the name a recipe uses -> the step's class (its dataclass fields are the
step's parameters, their defaults the documented defaults)."""

from __future__ import annotations

from g3dlf_data.curation.steps.balance.cap_per_target import CapPerTarget
from g3dlf_data.curation.steps.balance.sample import Sample
from g3dlf_data.curation.steps.base import Step
from g3dlf_data.curation.steps.dedup.exact import DedupExact
from g3dlf_data.curation.steps.dedup.near import DedupNear
from g3dlf_data.curation.steps.grounding.target_points import TargetPoints
from g3dlf_data.curation.steps.grounding.target_visible import TargetVisible
from g3dlf_data.curation.steps.subset.granularity import Granularity
from g3dlf_data.curation.steps.subset.sources import Sources
from g3dlf_data.curation.steps.text.language import Language
from g3dlf_data.curation.steps.text.text_words import TextWords

STEPS: dict[str, type[Step]] = {
    step.name: step
    for step in (
        DedupExact,
        DedupNear,
        TargetVisible,
        TargetPoints,
        TextWords,
        Language,
        CapPerTarget,
        Sources,
        Granularity,
        Sample,
    )
}
