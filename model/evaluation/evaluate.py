"""`g3dlf eval`: how good a trained g3D-LF field is on scenes it was not trained on, in the figures its users publish.

In: a `G3DLF` with its frozen CLIP, an ingested dataset with its vocabulary, a split (default ``val``), a number of
episodes, a seed (episode ``i`` is a pure function of the seed: `g3dlf_data.training.episodes.EpisodeSampler`) and
the context-frame counts per source the model trained with.
Out: `evaluate` returns the report (a JSON-able dict; `write_report` also writes it as JSON, a Markdown summary and a
PNG of held-out examples). Every figure is given per source (scannet / structured3d / hm3d) and overall, with its
count and its baseline beside it:

- ``segmentation``: open-vocabulary segmentation of novel views (the target view's rays) and of BEV maps (the
  episode's BEV rays). Each labelled ray that renders a feature is classified against the CLIP text embeddings of
  the vocabulary ("The {name}", as in training); from the confusion matrix: top-1 (baseline: the majority-class
  rate), mIoU and mAcc over the classes present in the ground truth (OpenScene's protocol), and balanced accuracy,
  the mean per-class recall over the classes with at least `MIN_RAYS` rays (baseline ``1 / C``, which no predictor
  that ignores its input can beat). Rays that meet no feature point render nothing: counted apart, never scored.
- ``scannet20``: the same for ScanNet scenes over the 20 ScanNet benchmark classes, through the instances' NYU40
  ids, prompts "a {class} in a scene", rays of other classes ignored: comparable with published 3D open-vocabulary
  results.
- ``localisation``: for each description that names an instance (ScanRefer, Nr3D / Sr3D, SceneVerse referrals and
  object captions) of the scenes the episodes visit, the whole-scene BEV map (rendered once per scene, as
  ``g3dlf query`` renders it) is scored against the text; the peak cell is a hit when the instance under it (the
  nearest annotated point within ``INSTANCE_RADIUS_M`` of the cell's rendered point) is the target. Acc@1 and
  Acc@5 (any of the 5 best cells), split "unique" / "multiple" (whether the scene holds another instance of the
  target's category) as ScanRefer does; baseline: the rate at which a uniformly random feature-bearing cell (or 5
  distinct ones) lands on the target.
- ``agreement``: the cosine between the view encoder's token of a held-out target view (what the CLIP-distillation
  loss trains) and CLIP's feature of the true image, against the cosine with CLIP's feature of a random other frame
  of the same scene.
- ``headline``: the figures `model.training.settings.EVAL_METRICS` names (overall), which validation during training
  logs.

Deterministic: the model runs in eval mode, the episodes and the random frames come from the seed, nothing is
timed in the report, so two runs give identical JSON.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from g3dlf_data.curation.selection import load_selection
from g3dlf_data.dataset.reader import DatasetReader
from g3dlf_data.errors import DatasetError, InputError
from g3dlf_data.storage import StoragePath, as_path
from g3dlf_data.training.episodes import EpisodeSampler, color_min_side_for
from g3dlf_data.training.loader import episode_to_dict
from g3dlf_data.training.vocab import Vocabulary, load_vocab
from model.evaluation.text_query import (
    BEVMap,
    BEVWindow,
    ScenePoints,
    build_scene_field,
    context_frame_indices,
    context_height,
    decode_scene_views,
    render_bev_map,
    whole_scene_window,
)
from model.network.g3dlf import G3DLF
from model.training.batch import CLIP_CHUNK, BatchBuilder, category_embeddings, episode_config
from model.training.settings import EVAL_METRICS

REPORT_FORMAT = "g3dlf-eval"
REPORT_VERSION = 1
MIN_RAYS = 20  # classes with fewer held-out rays count in top-1 / mIoU / mAcc but not in balanced accuracy
TOP_K = 5
OVERALL = "overall"
LOCALISED_GRANULARITIES = ("referral", "object_caption")
SCANNET20 = (  # the ScanNet benchmark's 20 classes: (NYU40 id, name)
    (1, "wall"),
    (2, "floor"),
    (3, "cabinet"),
    (4, "bed"),
    (5, "chair"),
    (6, "sofa"),
    (7, "table"),
    (8, "door"),
    (9, "window"),
    (10, "bookshelf"),
    (11, "picture"),
    (12, "counter"),
    (14, "desk"),
    (16, "curtain"),
    (24, "refrigerator"),
    (28, "shower curtain"),
    (33, "toilet"),
    (34, "sink"),
    (36, "bathtub"),
    (39, "otherfurniture"),
)
SCANNET20_PROMPT = "a {} in a scene"
DIGITS = 6  # figures are rounded so the JSON is stable and readable


def vocabulary_record(vocab: Vocabulary) -> dict[str, Any]:
    """What a run records of the vocabulary it trained with: its size and the sha256 of its names in id order."""
    names = json.dumps(vocab.names).encode()
    return {"categories": len(vocab), "sha256": hashlib.sha256(names).hexdigest()}


def check_vocabulary(recorded: dict[str, Any] | None, vocab: Vocabulary, model_source: str, dataset: str) -> str:
    """Refuse a model trained with another vocabulary than the dataset's; returns what the report says of it."""
    if not recorded:
        return "not recorded by the model: unchecked"
    have = vocabulary_record(vocab)
    if recorded.get("sha256") != have["sha256"]:
        raise DatasetError(
            f"{model_source}: trained with a different vocabulary ({recorded.get('categories')} categories, sha256 "
            f"{str(recorded.get('sha256'))[:12]}) than {dataset}/vocab.json ({have['categories']} categories, sha256 "
            f"{have['sha256'][:12]}); evaluate on a dataset with the vocabulary the model trained with"
        )
    return f"matches the dataset's ({have['categories']} categories)"


def _round(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), DIGITS)


class Confusion:
    """A confusion matrix of ray classes (rows: truth, columns: prediction) and the rays left unscored."""

    def __init__(self, names: Sequence[str]) -> None:
        self.names = list(names)
        self.matrix = np.zeros((len(names), len(names)), dtype=np.int64)
        self.no_feature = 0

    def add(self, truth: np.ndarray, guess: np.ndarray, no_feature: int) -> None:
        np.add.at(self.matrix, (truth, guess), 1)
        self.no_feature += int(no_feature)

    def figures(self, min_rays: int = MIN_RAYS) -> dict[str, Any]:
        """top-1, balanced accuracy, mIoU, mAcc with their baselines and counts (None where no ray was scored)."""
        rows, cols, hits = self.matrix.sum(1), self.matrix.sum(0), np.diag(self.matrix)
        total = int(rows.sum())
        present = np.flatnonzero(rows > 0)
        counted = present[rows[present] >= min_rays]
        recall = hits[present] / rows[present] if len(present) else np.zeros(0)
        iou = hits[present] / np.maximum(rows[present] + cols[present] - hits[present], 1) if len(present) else recall
        balanced = hits[counted] / rows[counted] if len(counted) else np.zeros(0)
        return {
            "rays": total,
            "no_feature_rays": self.no_feature,
            "classes": len(present),
            "top1": _round(hits.sum() / total) if total else None,
            "majority_rate": _round(rows.max() / total) if total else None,
            "balanced_acc": _round(balanced.mean()) if len(counted) else None,
            "balanced_classes": len(counted),
            "chance": _round(1.0 / len(counted)) if len(counted) else None,
            "miou": _round(iou.mean()) if len(present) else None,
            "macc": _round(recall.mean()) if len(present) else None,
            "per_class": {
                self.names[c]: {"rays": int(rows[c]), "recall": _round(r), "iou": _round(i)}
                for c, r, i in zip(present, recall, iou)
            },
        }


class Localisation:
    """Hits of the peak cell (and of the best `TOP_K`) and their random-cell baselines, for unique / multiple."""

    def __init__(self) -> None:
        self.rows: dict[str, list[tuple[float, float, float, float]]] = {"unique": [], "multiple": []}

    def add(self, unique: bool, hit1: bool, hit5: bool, base1: float, base5: float) -> None:
        self.rows["unique" if unique else "multiple"].append((float(hit1), float(hit5), base1, base5))

    def figures(self) -> dict[str, Any]:
        out = {}
        for name, rows in (("all", self.rows["unique"] + self.rows["multiple"]), *self.rows.items()):
            values = np.array(rows, dtype=np.float64).reshape(-1, 4)
            mean = values.mean(0) if len(values) else [None] * 4
            out[name] = {
                "texts": len(values),
                "acc1": _round(mean[0]),
                "acc5": _round(mean[1]),
                "random_acc1": _round(mean[2]),
                "random_acc5": _round(mean[3]),
            }
        return out


def _random_hit(cells: int, on_target: int, draws: int) -> float:
    """The chance that ``draws`` distinct uniformly random cells of ``cells`` include one of ``on_target``."""
    if cells == 0 or on_target == 0:
        return 0.0
    draws = min(draws, cells)
    if cells - on_target < draws:
        return 1.0
    return 1.0 - math.comb(cells - on_target, draws) / math.comb(cells, draws)


@dataclass
class Example:
    """A held-out description and its scene's map, for the picture."""

    scene_id: str
    text: str
    target: int
    hit: bool
    points: ScenePoints
    window: BEVWindow
    heat: Any  # model.evaluation.text_query.HeatMap


class Evaluator:
    """The held-out episodes and scenes of one split, fixed at construction (an empty split fails here), and the
    text embeddings they are classified against; `run` evaluates a model on them."""

    def __init__(
        self,
        dataset: str | Path | StoragePath,
        model: G3DLF,
        context_frames: dict[str, int | None],
        *,
        split: str = "val",
        episodes: int = 64,
        seed: int = 0,
        batch_size: int = 4,
        examples: int = 0,
        kept: Mapping[str, frozenset[str]] | None = None,
    ) -> None:
        """``kept``: scene id -> the description ids episodes and text localisation may use (a selection's)."""
        if model.clip is None:
            raise ValueError("the model has no CLIP encoder to embed the vocabulary with")
        if episodes < 1:
            raise DatasetError(f"--episodes must be >= 1, got {episodes}")
        self.dataset, self.split, self.seed = as_path(dataset), split, seed
        self.vocab = load_vocab(self.dataset)
        self.config = model.config
        self.sampler = EpisodeSampler(
            self.dataset,
            episode_config(model.config, context_frames, episodes),
            split,
            seed,
            cache_scenes=4,
            kept=kept,
        )
        self.episodes, self.batch_size, self.examples = list(range(episodes)), batch_size, examples
        self.scenes = list(dict.fromkeys(self.sampler.plan(i).scene_id for i in self.episodes))
        self.source_of = {scene_id: source for scene_id, source, _ in self.sampler.scenes}
        self.builder = BatchBuilder(
            model.config, model.clip, category_embeddings(model.clip, self.vocab.names), tasks=("view", "bev")
        )
        prompts = [SCANNET20_PROMPT.format(name) for _, name in SCANNET20]
        self.scannet20 = torch.nn.functional.normalize(model.clip.encode_text(prompts).eot.float(), dim=-1)
        self._nyu40: dict[str, dict[int, int]] = {}
        self.texts_scored = 0
        self.last_examples: list[Example] = []  # of the latest `run`, for the picture

    @torch.no_grad()
    def run(self, model: G3DLF, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
        """The report (see the module docstring) of ``model`` on the fixed episodes and scenes."""
        was_training = model.training
        model.eval()
        try:
            segmentation, scannet20, agreement = self.evaluate_episodes(model, progress)
            localisation, examples = self.evaluate_texts(model, progress)
        finally:
            model.train(was_training)
        report = {
            "format": REPORT_FORMAT,
            "version": REPORT_VERSION,
            "dataset": str(self.dataset),
            "split": self.split,
            "seed": self.seed,
            "episodes": len(self.episodes),
            "scenes": len(self.scenes),
            "config": model.config.name,
            "segmentation": segmentation,
            "scannet20": scannet20,
            "localisation": localisation,
            "agreement": agreement,
        }
        report["headline"] = headline(report)
        self.last_examples = examples
        return report

    # ---- episodes: segmentation and feature agreement ------------------------------------------------
    def _nyu40_classes(self, scene_id: str) -> dict[int, int]:
        """instance id -> ScanNet-20 class index of a scene's instances (those of other NYU40 classes left out)."""
        if scene_id not in self._nyu40:
            index = {nyu: k for k, (nyu, _) in enumerate(SCANNET20)}
            self._nyu40[scene_id] = {
                int(r["instance_id"]): index[int(r["nyu40_id"])]
                for r in self.sampler.reader.instances(scene_id)
                if r.get("nyu40_id") is not None and int(r["nyu40_id"]) in index
            }
        return self._nyu40[scene_id]

    @torch.no_grad()
    def evaluate_episodes(self, model: G3DLF, progress=None) -> tuple[dict, dict, dict]:
        """(segmentation, ScanNet-20, agreement) sections over the episodes."""
        names = self.vocab.names
        seg = {kind: {OVERALL: Confusion(names)} for kind in ("view", "bev")}
        s20 = {kind: Confusion([n for _, n in SCANNET20]) for kind in ("view", "bev")}
        cosines: dict[str, list[tuple[float, float]]] = {OVERALL: []}
        for start in range(0, len(self.episodes), self.batch_size):
            chosen = self.episodes[start : start + self.batch_size]
            items = [episode_to_dict(self.sampler.episode(i)) for i in chosen]
            batch = self.builder(items, torch.zeros(len(items), dtype=torch.long)).to(model.device)
            field = model.build_field(batch.context)
            view = model.forward_view(field, batch.view)
            rendered = {"view": view["rendered"], "bev": model.render_bev_rays(field, batch.bev)}
            labels = {"view": batch.supervision["view_ray_vocab"], "bev": batch.supervision["bev_ray_vocab"]}
            instances = {
                "view": torch.stack([e["ray_instance"].reshape(-1) for e in items]),
                "bev": torch.stack([e["bev_instance"].reshape(-1) for e in items]),
            }
            for kind in ("view", "bev"):
                features = rendered[kind].features.float()
                has = rendered[kind].has_features.cpu()
                guess = (features @ self.builder.vocab_embeddings.T).argmax(-1).cpu()
                guess20 = (features @ self.scannet20.to(features.device).T).argmax(-1).cpu()
                for b, item in enumerate(items):
                    truth, scored = labels[kind][b].cpu(), has[b]
                    keep = (truth >= 0) & scored
                    for source in (OVERALL, item["source"]):
                        seg[kind].setdefault(source, Confusion(names)).add(
                            truth[keep].numpy(), guess[b][keep].numpy(), int(((truth >= 0) & ~scored).sum())
                        )
                    if item["source"] == "scannet":
                        classes = self._nyu40_classes(item["scene_id"])
                        truth20 = torch.tensor([classes.get(int(i), -1) for i in instances[kind][b].tolist()])
                        keep = (truth20 >= 0) & scored
                        s20[kind].add(
                            truth20[keep].numpy(), guess20[b][keep].numpy(), int(((truth20 >= 0) & ~scored).sum())
                        )
            token = torch.nn.functional.normalize(view["view"].float(), dim=-1)
            true = torch.nn.functional.normalize(batch.supervision["view_clip"].float(), dim=-1)
            others = self._other_frames(items, chosen)
            for b, item in enumerate(items):
                pair = (float(token[b] @ true[b]), float(token[b] @ others[b].to(token.device)))
                for source in (OVERALL, item["source"]):
                    cosines.setdefault(source, []).append(pair)
            if progress:
                progress(f"episodes {start + len(chosen)}/{len(self.episodes)}")
        segmentation = {kind: {s: c.figures() for s, c in by.items()} for kind, by in seg.items()}
        has_scannet = any(self.source_of.get(s) == "scannet" for s in self.scenes)
        scannet20 = {kind: c.figures() for kind, c in s20.items()} if has_scannet else None
        agreement = {
            source: {
                "episodes": len(pairs),
                "cosine": _round(np.mean([p[0] for p in pairs])) if pairs else None,
                "random_frame_cosine": _round(np.mean([p[1] for p in pairs])) if pairs else None,
            }
            for source, pairs in cosines.items()
        }
        return segmentation, scannet20, agreement

    def _other_frames(self, items: list[dict], indices: Sequence[int]) -> torch.Tensor:
        """(B, D) normalised CLIP image features of one random context frame of each episode (a frame of the same
        scene other than the target), drawn from (seed, episode index)."""
        images = []
        for item, index in zip(items, indices):
            colors = item["context_color"]
            count = len(colors)
            k = int(np.random.default_rng([self.seed, index, 1]).integers(count))
            images.append(colors[k])
        return torch.nn.functional.normalize(self.builder.features.encode(images).image.float(), dim=-1)

    # ---- scenes: text localisation -------------------------------------------------------------------
    def scene_map(self, model: G3DLF, reader: DatasetReader, scene_id: str) -> tuple[BEVMap, BEVWindow, ScenePoints]:
        """The whole-scene BEV map of a scene, as ``g3dlf query`` renders it (its default context frames)."""
        frames = reader.frames(scene_id)
        indices = context_frame_indices(frames)
        points = ScenePoints.read(reader, scene_id)
        field = build_scene_field(
            model, decode_scene_views(reader, scene_id, frames, indices, color_min_side_for(model.clip.image_size))
        )
        window = whole_scene_window(points.xyz, model.config.bev, top=context_height(frames, indices))
        return render_bev_map(model, field, window), window, points

    @staticmethod
    def _texts(model: G3DLF, texts: list[str]) -> torch.Tensor:
        """(N, D) L2-normalised CLIP end-of-text embeddings, `CLIP_CHUNK` texts per forward."""
        if not texts:
            return torch.zeros(0, model.config.feature_dim)
        eot = torch.cat([model.encode_text(texts[i : i + CLIP_CHUNK]).eot for i in range(0, len(texts), CLIP_CHUNK)])
        return torch.nn.functional.normalize(eot.float().cpu(), dim=-1)

    @torch.no_grad()
    def evaluate_texts(self, model: G3DLF, progress=None) -> tuple[dict, list[Example]]:
        """The localisation section over the descriptions of the scenes, and the examples for the picture."""
        reader = self.sampler.reader
        scores: dict[str, Localisation] = {OVERALL: Localisation()}
        examples: list[Example] = []
        for done, scene_id in enumerate(self.scenes):
            described = [
                d
                for d in reader.descriptions(scene_id)
                if d["instance_id"] is not None and d["granularity"] in LOCALISED_GRANULARITIES
            ]
            if not described:
                continue
            bev_map, window, points = self.scene_map(model, reader, scene_id)
            has = bev_map.has_features.reshape(-1)
            cells = bev_map.features.reshape(-1, bev_map.features.shape[-1])[torch.from_numpy(has)]
            under = points.instances_at(bev_map.world.reshape(-1, 3)[has])
            categories = list(points.categories.values())
            described = [d for d in described if int(d["instance_id"]) in points.categories]
            texts = self._texts(model, [d["text"] for d in described])
            for description, text in zip(described, texts):
                target = int(description["instance_id"])
                order = torch.argsort(cells @ text, descending=True, stable=True)[:TOP_K].numpy()
                on_target = int((under == target).sum())
                unique = categories.count(points.categories[target]) == 1
                hit1 = bool(len(order)) and under[order[0]] == target
                hit5 = bool((under[order] == target).any())
                base1, base5 = _random_hit(len(under), on_target, 1), _random_hit(len(under), on_target, TOP_K)
                for source in (OVERALL, self.source_of[scene_id]):
                    scores.setdefault(source, Localisation()).add(unique, hit1, hit5, base1, base5)
                self.texts_scored += 1
                if len(examples) < self.examples and not any(e.scene_id == scene_id for e in examples):
                    examples.append(  # the first description of each of the first scenes
                        Example(scene_id, description["text"], target, hit1, points, window, bev_map.heat(text))
                    )
            if progress:
                progress(f"scenes {done + 1}/{len(self.scenes)}")
        return {source: loc.figures() for source, loc in scores.items()}, examples


def headline(report: dict[str, Any]) -> dict[str, float | None]:
    """The overall figures `model.training.settings.EVAL_METRICS` names, from a report."""
    out: dict[str, float | None] = {}
    for name in EVAL_METRICS:
        section, figure = name.split(".")
        if section in ("view", "bev"):
            out[name] = report["segmentation"][section][OVERALL][figure]
        elif section == "localisation":
            out[name] = report["localisation"][OVERALL]["all"][figure]
        else:
            out[name] = report["agreement"][OVERALL][figure]
    return out


# ---- loading what is evaluated ------------------------------------------------------------------------
@dataclass
class EvaluatedModel:
    model: G3DLF  # in eval mode, with its CLIP
    source: str  # the model directory or checkpoint folder
    vocabulary: dict[str, Any] | None  # `vocabulary_record` of its training, where known
    context_frames: dict[str, int | None]


def load_evaluated_model(
    model_dir: str | Path | None = None,
    *,
    run: str | Path | None = None,
    checkpoint: str = "latest",
    device: str = "cpu",
) -> EvaluatedModel:
    """An exported model directory, or a run's checkpoint (``latest``, ``best`` or ``step-N``), with its CLIP, the
    vocabulary record and the context-frame counts it trained with (those of its preset where unrecorded)."""
    from model.files.clip import load_clip
    from model.files.export import (
        ModelInfo,
        check_clip,
        load_model,
        load_model_clip,
        read_export_source,
        read_model_info,
    )
    from model.training import checkpoint as training
    from model.training.settings import preset

    if (model_dir is None) == (run is None):
        raise DatasetError("give exactly one of MODEL_DIR or --run RUN")
    if model_dir is not None:
        info = read_model_info(model_dir)
        model = load_model(model_dir, clip=load_model_clip(model_dir), device=device)
        provenance, source = info.provenance, str(model_dir)
    else:
        run = Path(run)
        folder = (
            training.latest_checkpoint(run) if checkpoint == "latest" else run / training.CHECKPOINTS_DIR / checkpoint
        )
        if folder is None or not (folder / training.CONFIG_FILE).is_file():
            raise InputError(
                folder or run / training.CHECKPOINTS_DIR,
                "no such training checkpoint",
                "pass --checkpoint latest, best or step-N of a run that has it",
            )
        exported = read_export_source(folder)
        if exported.clip_dir is None:
            raise InputError(folder, "the run does not say which CLIP it trained with", "export it with --clip DIR")
        clip = load_clip(exported.clip_dir, expected=exported.config.clip)
        check_clip(ModelInfo(exported.config, exported.clip_hash), clip, folder)
        model = G3DLF(exported.config, clip=clip)
        model.load_state_dict(exported.state_dict, strict=True)
        model = model.to(device).eval()
        provenance, source = exported.provenance, str(folder)
    frames = provenance.get("context_frames") or preset(model.config.name).context_frames
    return EvaluatedModel(model, source, provenance.get("vocabulary"), dict(frames))


def evaluate(
    dataset: str | Path,
    loaded: EvaluatedModel,
    *,
    split: str = "val",
    episodes: int = 64,
    seed: int = 0,
    examples: int = 0,
    progress: Callable[[str], None] | None = None,
    selection: str | None = None,
) -> tuple[dict[str, Any], Evaluator]:
    """The report of a loaded model on a dataset's split (the vocabulary checked first), and the evaluator (its
    examples and counts)."""
    vocab = load_vocab(dataset)
    note = check_vocabulary(loaded.vocabulary, vocab, loaded.source, str(dataset))
    chosen = None if selection is None else load_selection(dataset, selection)
    evaluator = Evaluator(
        dataset,
        loaded.model,
        loaded.context_frames,
        split=split,
        episodes=episodes,
        seed=seed,
        examples=examples,
        kept=None if chosen is None else chosen.kept,
    )
    report = evaluator.run(loaded.model, progress)
    if chosen is not None:
        report["selection"] = chosen.run_record()
    report["model"] = {"source": loaded.source, "vocabulary": note, "context_frames": loaded.context_frames}
    return report, evaluator
