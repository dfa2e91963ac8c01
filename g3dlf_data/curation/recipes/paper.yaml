# A paper-like corpus from SceneVerse + ScanRefer + VLA-3D (docs/curation.md#the-paper-recipe): one copy of
# every text, one statement of every VLA-3D fact, targets a frame shows, and at most 20 texts per target.
steps:
  - dedup_exact: {}
  - dedup_near: {threshold: 0.6, keep: 1, seed: 0}
  - target_visible: {min_frames: 1}
  - text_words: {min: 2}
  - cap_per_target: {max: 20, seed: 0}
