"""NYU40 label names and colours, shared by every source and picture (one place for each).

`NYU40_CLASSES` spells the names as ScanNet's scannetv2-labels.combined.tsv does, so all sources
agree on ``nyu40_class``; `NYU40_PALETTE` is ScanNet's BenchmarkScripts/util.py palette.
"""

from __future__ import annotations

import numpy as np

NYU40_CLASSES: dict[int, str] = dict(
    enumerate(
        (
            "wall",
            "floor",
            "cabinet",
            "bed",
            "chair",
            "sofa",
            "table",
            "door",
            "window",
            "bookshelf",
            "picture",
            "counter",
            "blinds",
            "desk",
            "shelves",
            "curtain",
            "dresser",
            "pillow",
            "mirror",
            "floor mat",
            "clothes",
            "ceiling",
            "books",
            "refridgerator",
            "television",
            "paper",
            "towel",
            "shower curtain",
            "box",
            "whiteboard",
            "person",
            "night stand",
            "toilet",
            "sink",
            "lamp",
            "bathtub",
            "bag",
            "otherstructure",
            "otherfurniture",
            "otherprop",
        ),
        start=1,
    )
)

# Structured3D's metadata/labelids.txt spells two NYU40 names differently; the ids are the same.
LABELIDS_SPELLING: dict[int, str] = {24: "refrigerator", 32: "nightstand"}

# BenchmarkScripts/util.py create_color_palette(): RGB per NYU40 id, index 0 = unlabeled.
NYU40_PALETTE = np.array(
    [
        (0, 0, 0),
        (174, 199, 232),
        (152, 223, 138),
        (31, 119, 180),
        (255, 187, 120),
        (188, 189, 34),
        (140, 86, 75),
        (255, 152, 150),
        (214, 39, 40),
        (197, 176, 213),
        (148, 103, 189),
        (196, 156, 148),
        (23, 190, 207),
        (178, 76, 76),
        (247, 182, 210),
        (66, 188, 102),
        (219, 219, 141),
        (140, 57, 197),
        (202, 185, 52),
        (51, 176, 203),
        (200, 54, 131),
        (92, 193, 61),
        (78, 71, 183),
        (172, 114, 82),
        (255, 127, 14),
        (91, 163, 138),
        (153, 98, 156),
        (140, 153, 101),
        (158, 218, 229),
        (100, 125, 154),
        (178, 127, 135),
        (120, 185, 128),
        (146, 111, 194),
        (44, 160, 44),
        (112, 128, 144),
        (96, 207, 209),
        (227, 119, 194),
        (213, 92, 176),
        (94, 106, 211),
        (82, 84, 163),
        (100, 85, 144),
    ],
    dtype=np.uint8,
)
