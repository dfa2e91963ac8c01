"""Which frames of a scene can be an episode's view: pinhole, valid pose, the scene's most common image sizes.

In: a frames table with (at least) `USABILITY_COLUMNS`. Out: the usable frame indices (int32, in table order).
The sampler needs them for every scene at start-up; the catalog keeps them per scene (table ``usable_frames``)
so that a start-up over thousands of scenes reads one table instead of every scene's frames part.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from g3dlf_data.dataset.arrow_columns import numpy_values

USABILITY_COLUMNS = (
    "frame_index",
    "pose_valid",
    "camera_model",
    "color_width",
    "color_height",
    "depth_width",
    "depth_height",
)
USABLE_FRAMES_VERSION = 1  # bump when `usable_frames` changes: caches and catalogs keyed by it are then rebuilt


def usable_frames(table: pa.Table) -> np.ndarray:
    """Frame indices of the pinhole views with valid poses and the scene's most common image sizes."""
    index = numpy_values(table["frame_index"])
    sizes = np.column_stack(
        [numpy_values(table[c]) for c in ("color_width", "color_height", "depth_width", "depth_height")]
    )
    candidate = numpy_values(table["pose_valid"]) & (np.asarray(table["camera_model"].to_pylist()) == "pinhole")
    if not candidate.any():
        return index[candidate]
    kinds, counts = np.unique(sizes[candidate], axis=0, return_counts=True)
    return index[candidate & (sizes == kinds[counts.argmax()]).all(1)]
