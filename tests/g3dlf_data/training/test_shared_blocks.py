"""Reusable shared-memory blocks: a block is reused only once no view of it is alive in either process."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from g3dlf_data.training import shared_blocks
from g3dlf_data.training.loader import _new_shared, for_transfer
from g3dlf_data.training.shared_blocks import BlockPool

pytestmark = pytest.mark.skipif(not shared_blocks.available(), reason="memfd_create and /proc (Linux)")


def test_an_array_crosses_as_a_descriptor_and_frees_its_block_when_dropped():
    pool = BlockPool()
    try:
        array = pool.array((3, 5), np.uint16)
        array[...] = np.arange(15).reshape(3, 5)
        descriptor = pool.describe(array)
        assert len(pickle.dumps(descriptor)) < 300  # a few numbers, not the 30 bytes... or 30 MB of an image
        received = pickle.loads(pickle.dumps(descriptor))  # as the main process rebuilds it
        assert received.dtype == np.uint16 and np.array_equal(received, np.arange(15).reshape(3, 5))
        block = pool.blocks[0]
        del array
        assert not block.free()  # the receiver still holds a view
        view = received[1:]
        del received
        assert not block.free()  # ... a view of a view is enough
        assert view[0, 0] == 5
        del view
        assert block.free()
        again = pool.array((2, 4), np.uint16)
        assert (
            len(pool.blocks) == 1 and again.__array_interface__["data"][0] == block.address + shared_blocks.HEADER_BYTES
        )
    finally:
        pool.close()


def test_a_block_held_in_the_worker_is_not_handed_out_again():
    pool = BlockPool()
    try:
        first = pool.array((1000,), np.uint8)
        second = pool.array((1000,), np.uint8)
        assert len(pool.blocks) == 2
        first[:], second[:] = 1, 2
        assert first.sum() == 1000 and second.sum() == 2000
        assert pool.describe(np.zeros(10)) is None  # not on a block
    finally:
        pool.close()


def test_the_pool_stays_within_its_bytes(monkeypatch):
    monkeypatch.setattr(shared_blocks, "POOL_BYTES", 3 << 20)
    pool = BlockPool()
    try:
        held = [pool.array((1 << 20,), np.uint8) for _ in range(3)]
        assert pool.array((1 << 20,), np.uint8) is None  # full: the caller uses memory of its own
        del held[0]
        assert pool.array((1 << 19,), np.uint8) is not None  # a free block is reused
    finally:
        pool.close()


class _Numbered(Dataset):
    """Item i: a (1024, 1536) uint8 image (1.5 MB: above the by-value size) of value i on a worker block, sent the way
    episodes are."""

    def __len__(self) -> int:
        return 24

    def __getitem__(self, index: int):
        image = _new_shared((1024, 1536), torch.uint8)
        image.fill_(index)
        return for_transfer({"index": index, "image": image})


def _blocks_mapped_here() -> set[tuple[int, int]]:
    """(worker pid, block serial) of every block this process maps now."""
    return {(pid, serial) for pid, serial, _ in list(shared_blocks._maps.keys())}


def test_blocks_are_reused_once_dropped_and_kept_batches_are_never_overwritten():
    loader = DataLoader(
        _Numbered(), batch_size=None, num_workers=1, multiprocessing_context="spawn", persistent_workers=True
    )
    seen: set[tuple[int, int]] = set()
    for item in loader:  # each batch dropped before the next: the worker reuses its blocks
        assert bool((item["image"] == item["index"]).all())
        seen |= _blocks_mapped_here()
        del item
    assert len(seen) <= 6  # the batches in flight (prefetch 2, the one being built, the one held here), not 24
    kept = [item for item in loader]  # every batch kept alive: the worker must make new blocks instead
    assert [int(item["image"].float().mean()) for item in kept] == list(range(24))
    assert all(bool((item["image"] == item["index"]).all()) for item in kept)
    assert len(_blocks_mapped_here()) == 24
    del kept, loader
