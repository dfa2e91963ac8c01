"""Learning is real: the tiny model, trained by `g3dlf train` on synthetic rooms, names the objects its rays hit
in rooms it never saw.

Data: 40 synthetic ScanNet rooms in the native release format (seed 0: 32 train, 8 val), 12 frames
each at 96x72 / 64x48, ingested with their language, vocabulary built: 19 categories.
Training (seeded, deterministic; about 300 x 8 episodes): the ``tiny`` model config, 8 episodes of 11
context views per step, the view rays' object loss alone (the other terms get weight 0, so the
panorama and BEV tasks are not run: that is what fits the CPU budget), lr 3e-3 (the paper's 1e-4 is
for 100k steps). The held-out val rooms are never trained on (training reads the train split only).
Evaluation: 96 episodes of the val rooms; every labelled target-view ray that renders a feature
(a ray with no feature point within the radius renders nothing; the reference labels it -100).

Baselines, and why: walls are ~40% of the rays, so "3x chance" on plain top-1 with chance = 1 /
categories would be met by always answering "wall". The honest chance for plain top-1 is the
majority-class rate, which cannot be tripled; so the test asks for
- balanced top-1 (the mean of the per-category recalls) >= 3 x its chance, 1 / C: no predictor
  that ignores its input can beat 1 / C (a constant answer recalls one category), and C counts the
  categories with >= 20 held-out rays (a recall over a handful of rays is a coin flip);
- plain top-1 above the majority-class rate (it learned more than the label prior);
- the object loss falling (the mean of the last 30 steps under half that of the first 30).
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.synth.scannet import write_scannet_release
from g3dlf_data.training.episodes import EpisodeSampler
from g3dlf_data.training.vocab import build_vocab, save_vocab
from model.batch import LOSS_TERMS
from model.train import evaluate_rays, train, train_config
from pipelines.ingest_driver import LanguageInputs, ingest

SCENES, VAL_SCENES = 40, 8
STEPS = 300
MIN_RAYS = 20


def test_tiny_model_labels_rays_of_unseen_rooms(tmp_path):
    release = write_scannet_release(
        tmp_path / "raw",
        scenes=SCENES,
        frames=12,
        color_size=(96, 72),
        depth_size=(64, 48),
        seed=0,
        val_scenes=VAL_SCENES,
    )
    dataset = tmp_path / "dataset"
    ingest(
        "scannet",
        release.root,
        dataset,
        language=LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent),
        progress=False,
    )
    save_vocab(dataset, build_vocab(dataset))
    held_out = DatasetReader(dataset).scene_ids(split="val")
    assert len(held_out) == VAL_SCENES

    base = train_config("tiny", batch_size=8)
    config = replace(
        base,
        lr=3e-3,
        context_frames=dict.fromkeys(base.context_frames, 11),
        loss_weights={**dict.fromkeys(LOSS_TERMS, 0.0), "view_object": 1.0},
    )
    result = train(
        dataset,
        tmp_path / "run",
        config,
        steps=STEPS,
        seed=0,
        workers=1,
        checkpoint_every=STEPS,
        scene_cache=SCENES,
        progress=False,
        echo=lambda message: None,
    )

    losses = [json.loads(line)["view_object"] for line in (result.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == STEPS
    assert np.mean(losses[-30:]) < 0.5 * np.mean(losses[:30])

    sampler = EpisodeSampler(dataset, result.episode_config, "val", seed=1)
    assert sorted(s for s, _, _ in sampler.scenes) == held_out
    accuracy = evaluate_rays(result.model, result.builder, sampler, range(96), "view", batch_size=8, min_rays=MIN_RAYS)
    chance = 1.0 / len(accuracy.classes)
    summary = (
        f"{accuracy.rays} rays, {len(accuracy.classes)} categories with >= {MIN_RAYS} rays: balanced top-1 "
        f"{accuracy.balanced_top1:.3f} = {accuracy.balanced_top1 / chance:.2f}x chance; top-1 {accuracy.top1:.3f} "
        f"vs majority {accuracy.majority_rate:.3f}"
    )
    assert len(accuracy.classes) >= 8, summary
    assert accuracy.balanced_top1 >= 3 * chance, summary
    assert accuracy.top1 > accuracy.majority_rate + 0.05, summary
