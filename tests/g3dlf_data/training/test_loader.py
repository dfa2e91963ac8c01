"""The torch wrapper: tensors per episode, collation, and spawn workers that give the same episodes."""

from __future__ import annotations

import multiprocessing
import resource
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from g3dlf_data.training import shared_blocks
from g3dlf_data.training.episodes import EpisodeConfig, EpisodeSampler, SourceSettings
from g3dlf_data.training.loader import EpisodeDataset, SceneGroupedOrder, _reuse_freed_memory, collate, make_loader
from tests.g3dlf_data.training.test_episodes import write_room_dataset

CONFIG = EpisodeConfig(
    sources={"scannet": SourceSettings(2), "hm3d": SourceSettings(3)}, episodes_per_scene=2, color_min_side=None
)


@pytest.fixture(scope="module")
def rooms(tmp_path_factory) -> Path:
    return write_room_dataset(tmp_path_factory.mktemp("torch") / "dataset")


def test_item_holds_the_episode_as_tensors(rooms):
    item = EpisodeDataset(rooms, CONFIG, seed=5)[1]
    episode = EpisodeSampler(rooms, CONFIG, seed=5).episode(1)
    assert item["scene_id"] == episode.scene_id and item["target_frame_index"] == episode.target.frame_index
    assert item["context_frame_index"].tolist() == [v.frame_index for v in episode.context]
    assert item["context_color"].shape == (2, 48, 64, 3) and item["context_color"].dtype == torch.uint8
    assert item["context_depth_units"].dtype == torch.uint16 and item["context_depth_K"].shape == (2, 3, 3)
    assert item["context_depth_scale"].tolist() == [1000.0, 1000.0] and item["target_depth_scale"] == 1000.0
    assert (
        torch.equal(item["ray_instance"], torch.from_numpy(episode.rays.instance))
        and item["ray_instance"].dtype == torch.int32
    )
    assert item["ray_surface"].shape == (12, 12, 3) and item["bev_instance"].shape == (168, 168)
    assert torch.equal(item["bev_label"], torch.from_numpy(episode.bev.label))
    assert item["target_color_K"][0, 0].item() == 40.0 and item["target_color_K"][0, 2].item() == 31.5
    assert item["instance_id"].tolist() == [i.instance_id for i in episode.instances]
    assert item["instance_bev_cell"].shape == (len(episode.instances), 2)
    assert item["view_texts"] == [[t["text"] for t in i.view_texts] for i in episode.instances]
    assert item["counters"] == episode.counters and item["flags"] == episode.flags


def test_collate_stacks_fixed_shapes_and_lists_the_rest(rooms):
    dataset = EpisodeDataset(rooms, CONFIG)
    batch = collate([dataset[0], dataset[1]])  # hm3d_empty (3 context views, no instances) and room0 (2 views)
    assert batch["ray_instance"].shape == (2, 12, 12) and batch["bev_surface"].shape == (2, 168, 168, 3)
    assert batch["target_color"].shape == (2, 48, 64, 3)
    assert isinstance(batch["context_color"], list) and [c.shape[0] for c in batch["context_color"]] == [3, 2]
    assert isinstance(batch["instance_id"], list) and batch["instance_id"][0].numel() == 0
    assert batch["scene_id"] == ["hm3d_empty", "room0"]
    item = dataset[1]
    single = collate([item])
    assert single["context_color"].shape == (1, 2, 48, 64, 3)
    assert (
        single["context_color"].data_ptr() == item["context_color"].data_ptr()
    )  # a batch of one is a view, not a copy


def test_spawn_workers_yield_the_same_episodes_as_the_main_process(rooms):
    def episodes(workers: int) -> list[dict]:  # by index: the delivery order depends on the worker count
        return sorted(
            make_loader(rooms, CONFIG, seed=11, num_workers=workers), key=lambda batch: int(batch["index"][0])
        )

    serial, parallel = episodes(0), episodes(2)
    assert len(serial) == len(parallel) == 6
    for a, b in zip(serial, parallel):
        assert a["scene_id"] == b["scene_id"] and a["target_frame_index"] == b["target_frame_index"]
        for key in (
            "context_frame_index",
            "ray_instance",
            "ray_label",
            "bev_instance",
            "bev_label",
            "target_color",
            "context_depth_units",
        ):
            assert torch.equal(a[key], b[key]), key
        for key in ("ray_surface", "bev_surface"):
            assert np.allclose(a[key].numpy(), b[key].numpy(), equal_nan=True), key
        assert a["view_texts"] == b["view_texts"]


def _block_holding(tensor: torch.Tensor) -> tuple | None:
    """The key of the worker block this process maps ``tensor``'s memory from, None if it is on none."""
    for key, mapped in list(shared_blocks._maps.items()):
        start = np.frombuffer(mapped, np.uint8, 1).ctypes.data
        if start <= tensor.data_ptr() < start + len(mapped):
            return key
    return None


@pytest.mark.skipif(not shared_blocks.available(), reason="shared blocks need Linux memfd")
def test_a_workers_bev_arrays_arrive_together_on_one_shared_block(rooms):
    loader = make_loader(rooms, CONFIG, num_workers=1)
    for batch in loader:
        blocks = {_block_holding(batch[key]) for key in ("bev_surface", "bev_instance", "bev_label")}
        assert len(blocks) == 1 and None not in blocks  # no bytes through the pipe, one map for all three
        assert _block_holding(batch["ray_instance"]) is None  # small: sent by value


def _page_faults_of_growing_temporaries(tune: bool) -> int:
    """Minor page faults of writing 20 temporaries of growing size (1-2 MB, each freed before the next), in this
    process."""
    if tune:
        _reuse_freed_memory()
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for k in range(20):
        np.ones((1 << 20) + k * (52 << 10), np.uint8)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc")
def test_a_worker_keeps_freed_memory_for_its_next_temporaries():
    # glibc maps each temporary above its (dynamic) threshold afresh: every page faults again
    faults = {}
    for tune in (False, True):
        with ProcessPoolExecutor(
            1, mp_context=multiprocessing.get_context("spawn")
        ) as pool:  # a fresh process, as a worker is
            faults[tune] = pool.submit(_page_faults_of_growing_temporaries, tune).result()
    assert faults[False] > 20 * 256  # ~1.5 MB of fresh pages each
    assert faults[True] < faults[False] / 4  # one heap, grown once, reused


def test_shuffled_order_repeats_for_a_seed(rooms):
    def order(seed: int) -> list[int]:
        return [int(b["index"][0]) for b in make_loader(rooms, CONFIG, seed=seed, shuffle=True)]

    assert order(1) == order(1) and sorted(order(1)) == list(range(6))


def test_scene_grouped_order_gives_each_worker_runs_of_one_scene():
    scenes, per_scene, workers = 4, 3, 2
    order = list(SceneGroupedOrder(scenes, per_scene, workers=workers))
    assert sorted(order) == list(range(scenes * per_scene))
    for worker in range(workers):  # the DataLoader hands batch j to worker j mod workers
        visited = [i % scenes for i in order[worker::workers]]
        runs = [s for k, s in enumerate(visited) if k == 0 or s != visited[k - 1]]
        assert len(runs) == len(set(runs)) == scenes // workers  # each scene in one run, on one worker
    batched = list(SceneGroupedOrder(scenes, per_scene, workers=workers, batch_size=2))
    assert sorted(batched) == list(range(scenes * per_scene)) and batched[:2] == [0, 4] and batched[2:4] == [2, 6]
    shuffled = [
        list(SceneGroupedOrder(scenes, per_scene, workers=workers, generator=torch.Generator().manual_seed(s)))
        for s in (1, 1, 2)
    ]
    assert shuffled[0] == shuffled[1] != shuffled[2] and sorted(shuffled[0]) == sorted(order)


def test_grouped_delivery_keeps_each_episode_a_function_of_seed_and_index(rooms):
    grouped = {int(b["index"][0]): b for b in make_loader(rooms, CONFIG, seed=3, num_workers=2)}
    plain = {int(b["index"][0]): b for b in make_loader(rooms, CONFIG, seed=3, group_by_scene=False)}
    assert sorted(grouped) == sorted(plain) == list(range(6))
    for index, batch in plain.items():
        assert grouped[index]["scene_id"] == batch["scene_id"]
        for key in ("context_frame_index", "ray_instance", "bev_instance", "target_color"):
            assert torch.equal(grouped[index][key], batch[key]), key
