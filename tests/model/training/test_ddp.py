"""DDP on CPU: two gloo processes train together, hold identical weights after each step, and only rank 0 writes."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

from model.network.config import tiny
from model.network.g3dlf import G3DLF
from tests.model.training.test_train import metrics, run, write_dataset
from tests.s3_fixtures import free_port

WORLD = 2
STEPS = 2


def train_rank(rank: int, dataset: Path, out: Path, port: int, weights_dir: Path) -> None:
    """One torchrun-like process: the launcher's environment, then the ordinary trainer."""
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(WORLD), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    result = run(dataset, out, steps=STEPS, checkpoint_every=1, device="cpu")
    save_file(
        {k: v.contiguous() for k, v in result.model.state_dict().items()}, weights_dir / f"rank{rank}.safetensors"
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ddp"))


def test_two_gloo_ranks_train_in_step(dataset, tmp_path):
    out, weights_dir = tmp_path / "run", tmp_path / "weights"
    weights_dir.mkdir()
    mp.spawn(train_rank, args=(dataset, out, free_port(), weights_dir), nprocs=WORLD, join=True)

    rank0, rank1 = (load_file(weights_dir / f"rank{r}.safetensors") for r in range(WORLD))
    torch.manual_seed(0)
    initial = G3DLF(tiny()).state_dict()
    assert rank0.keys() == rank1.keys() == initial.keys()
    for name in rank0:
        assert torch.equal(rank0[name], rank1[name]), name  # gradients were averaged: the replicas never drift
    assert any(not torch.equal(rank0[name], initial[name]) for name in rank0)  # and they did train

    rows = metrics(out)
    assert [r["step"] for r in rows] == [1, 2]  # rank 1 wrote nothing
    assert all(r["episodes"] == WORLD and r["skipped_steps"] == 0 for r in rows)
    assert json.loads((out / "run.json").read_text())["identity"]["world_size"] == WORLD
    assert json.loads((out / "checkpoints" / "latest.json").read_text())["latest"] == "step-00000002"
    state = torch.load(out / "checkpoints" / "step-00000002" / "training.pt", weights_only=True)
    assert len(state["rng"]) == WORLD and not torch.equal(
        state["rng"][0]["torch"], state["rng"][1]["torch"]
    )  # dropout differs per rank
