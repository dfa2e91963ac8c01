"""Reusable shared-memory blocks for the image arrays that leave DataLoader workers.

In: (shape, dtype) requests from a worker building an episode. Out: numpy arrays on blocks of anonymous
shared memory (``memfd_create``), which travel to the main process as small `SharedBlockArray`
descriptors (worker pid and file descriptor, generation, offset, shape, dtype: no bytes) and arrive
there as arrays on the same memory (opened through ``/proc/<pid>/fd``), no copy.

Why not torch's own sharing: it puts every tensor in a fresh shared-memory segment, and first-touching
fresh pages is the single largest cost of a worker's episode (136 MB of full-resolution images:
~0.2 CPU s to fill fresh, ~0.01 s to fill again; `benchmarks/bench_episodes.py` prints both).
Here a worker keeps its blocks and reuses one as soon as it is free:
- the worker holds no view of it (a finalizer on the array it handed out), and
- if it was sent, the main process has dropped every view of it: its arrays are built on a
  `_ReleasingMap`, which, once garbage, writes the generation it mapped into the block's header;
  the worker reuses the block only when that equals the generation it sent. A batch kept by the
  user keeps its blocks; the worker then simply makes new ones. Nothing is ever overwritten while
  a view of it is alive, in either process.
A worker maps at most `POOL_BYTES` of blocks (free ones are closed to make room; past that, arrays
go to memory of the caller's choosing), which bounds its resident size. Blocks have no name, so
nothing is left behind when a worker exits or is killed: their memory goes when the last map of
it closes. Linux only; elsewhere `available` is False and callers keep torch's sharing.
"""

from __future__ import annotations

import itertools
import math
import mmap
import os
import struct
import weakref
from multiprocessing import util
from typing import Any

import numpy as np

HEADER_BYTES = 64  # u64 generation last sent (written by the worker), u64 generation released (by the main process)
POOL_BYTES = (
    416 << 20
    # most a worker maps in blocks (in use or free): 3 full-resolution ScanNet episodes, a worker's in flight at
    # prefetch_factor 2
)
_serials = itertools.count(1)


def available() -> bool:
    """Anonymous shared memory (``memfd_create``) that a parent can open through ``/proc/<pid>/fd`` (Linux)."""
    return hasattr(os, "memfd_create") and os.path.isdir("/proc/self/fd")


class _Block:
    """One anonymous shared-memory file (no name: nothing is left behind if a process dies) and its worker-side
    state."""

    def __init__(self, data_bytes: int):
        self.fd = os.memfd_create("g3dlf-block", os.MFD_CLOEXEC)
        os.ftruncate(self.fd, HEADER_BYTES + data_bytes)
        self.buffer = mmap.mmap(self.fd, HEADER_BYTES + data_bytes)
        self.serial = next(_serials)  # names the block in this process for its whole life (fd numbers get reused)
        self.capacity = data_bytes
        self.local_views = 0  # arrays handed out in this process and still alive
        self.sent = 0  # generation last sent to the main process (0 = never)
        self.address = np.frombuffer(self.buffer, np.uint8, 1).__array_interface__["data"][0]

    def released(self) -> int:
        return struct.unpack_from("<Q", self.buffer, 8)[0]

    def free(self) -> bool:
        return self.local_views == 0 and self.released() == self.sent

    def close(self) -> None:
        """Close the file; the memory lives on while any process still maps it."""
        os.close(self.fd)
        try:
            self.buffer.close()
        except BufferError:  # a view still exists in this process: the map closes with it
            pass


class BlockPool:
    """A worker's blocks (one pool per process: `worker_pool`)."""

    def __init__(self) -> None:
        self.blocks: list[_Block] = []
        util.Finalize(self, self.close, exitpriority=10)

    def array(self, shape: tuple, dtype: Any) -> np.ndarray | None:
        """An uninitialised array on a free block (a new one when none fits), or None when a new block would
        pass `POOL_BYTES` (the caller then uses memory of its own: the pool bounds a worker's resident size)."""
        dtype = np.dtype(dtype)
        nbytes = max(1, math.prod(shape) * dtype.itemsize)
        fitting = [b for b in self.blocks if b.capacity >= nbytes and b.free()]
        block = min(fitting, key=lambda b: b.capacity) if fitting else self._new_block(nbytes)
        if block is None:
            return None
        array = np.ndarray(shape, dtype, buffer=block.buffer, offset=HEADER_BYTES)
        block.local_views += 1
        weakref.finalize(array, _drop_local_view, weakref.ref(block))
        return array

    def _new_block(self, nbytes: int) -> _Block | None:
        """A new block, after closing free ones (smallest first) as far as `POOL_BYTES` needs; None if it still would
        not fit."""
        free = sorted((b for b in self.blocks if b.free()), key=lambda b: b.capacity)
        while free and sum(b.capacity for b in self.blocks) + nbytes > POOL_BYTES:
            extra = free.pop(0)
            extra.close()
            self.blocks.remove(extra)
        if sum(b.capacity for b in self.blocks) + nbytes > POOL_BYTES:
            return None
        block = _Block(nbytes)
        self.blocks.append(block)
        return block

    def describe(self, array: np.ndarray | Any) -> SharedBlockArray | None:
        """The descriptor that sends ``array`` (a C-contiguous array on one of this pool's blocks), marking its
        block sent; None for any other array."""
        if not isinstance(array, np.ndarray) or not array.flags.c_contiguous:
            return None
        start = array.__array_interface__["data"][0]
        for block in self.blocks:
            offset = start - block.address
            if HEADER_BYTES <= offset and offset + array.nbytes <= HEADER_BYTES + block.capacity:
                if block.sent == block.released():  # first array of this block in this delivery: a new generation
                    block.sent += 1
                    struct.pack_into("<Q", block.buffer, 0, block.sent)
                return SharedBlockArray(
                    os.getpid(),
                    block.fd,
                    block.serial,
                    block.sent,
                    HEADER_BYTES + block.capacity,
                    offset,
                    array.shape,
                    array.dtype.str,
                )
        return None

    def close(self) -> None:
        for block in self.blocks:
            block.close()
        self.blocks.clear()


def _drop_local_view(block_ref: weakref.ref) -> None:
    block = block_ref()
    if block is not None:
        block.local_views -= 1


_pool: BlockPool | None = None


def worker_pool() -> BlockPool:
    """This process's pool, made on first use."""
    global _pool
    if _pool is None:
        _pool = BlockPool()
    return _pool


class _ReleasingMap(mmap.mmap):
    """A main-process map of a block; when it is garbage (no view of it is left) it releases its generation."""

    generation = 0

    def __del__(self, _pack=struct.pack_into) -> None:  # bound now: module globals may be gone at interpreter exit
        try:
            _pack("<Q", self, 8, self.generation)
        except (ValueError, TypeError):  # already closed
            pass


_maps: weakref.WeakValueDictionary[tuple[int, int, int], _ReleasingMap] = weakref.WeakValueDictionary()


class SharedBlockArray:
    """An array on a worker's block, as it crosses the queue: pickled as a few numbers, rebuilt on the same memory."""

    __slots__ = ("pid", "fd", "serial", "generation", "size", "offset", "shape", "dtype")

    def __init__(
        self, pid: int, fd: int, serial: int, generation: int, size: int, offset: int, shape: tuple, dtype: str
    ):
        self.pid, self.fd, self.serial, self.generation = pid, fd, serial, generation
        self.size, self.offset, self.shape, self.dtype = size, offset, shape, dtype

    def fields(self) -> tuple:
        """The arguments of `attach` that rebuild the array."""
        return self.pid, self.fd, self.serial, self.generation, self.size, self.offset, self.shape, self.dtype

    def __reduce__(self) -> tuple:
        return attach, self.fields()


def attach(
    pid: int, fd: int, serial: int, generation: int, size: int, offset: int, shape: tuple, dtype: str
) -> np.ndarray:
    """The array a `SharedBlockArray` describes, on a (shared per block generation) `_ReleasingMap` of its block,
    opened through the worker's ``/proc/<pid>/fd/<fd>`` (a parent may open its children's files)."""
    key = (pid, serial, generation)
    mapped = _maps.get(key)
    if mapped is None:
        path = f"/proc/{pid}/fd/{fd}"
        try:
            handle = os.open(path, os.O_RDWR)
        except OSError as err:
            raise RuntimeError(
                f"cannot open the shared block {path} of DataLoader worker {pid} ({err.strerror}); did the worker exit?"
            ) from err
        try:
            mapped = _ReleasingMap(handle, size)
        finally:
            os.close(handle)
        mapped.generation = generation
        _maps[key] = mapped
    dtype = np.dtype(dtype)
    return np.frombuffer(mapped, dtype, math.prod(shape), offset).reshape(shape)
