"""Small synthetic datasets the tests share: a ScanNet release written in its native formats, ingested with
its ScanRefer and SceneVerse language (and, on request, its vocabulary)."""

from __future__ import annotations

from pathlib import Path

from g3dlf_data.synth.scannet import SynthRelease, write_scannet_release
from g3dlf_data.training.vocab import build_vocab, save_vocab
from pipelines.ingest_driver import LanguageInputs, ingest

SMALL_SCANNET = {"scenes": 1, "frames": 12, "color_size": (96, 72), "depth_size": (64, 48)}


def ingested_scannet(
    root: Path, *, out: str = "ds", vocab: bool = False, **release_options
) -> tuple[SynthRelease, Path]:
    """A release under ``root/raw`` (`SMALL_SCANNET`, overridden by ``release_options``) ingested into ``root/out``."""
    release = write_scannet_release(root / "raw", **{**SMALL_SCANNET, **release_options})
    dataset = root / out
    ingest(
        "scannet",
        release.root,
        dataset,
        language=LanguageInputs(release.scanrefer_file, release.sceneverse_root.parent),
        progress=False,
    )
    if vocab:
        save_vocab(dataset, build_vocab(dataset))
    return release, dataset
