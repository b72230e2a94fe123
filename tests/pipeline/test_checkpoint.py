import random

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from pipeline import checkpoint
from pipeline.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    seed_everything,
)


def make_objects():
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.1)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(50), batch_size=4)
    return {"model": model, "optimizer": optimizer, "buffer": buffer}


def train_step(objects):
    batch = objects["buffer"].sample()
    loss = objects["model"](batch["x"]).pow(2).sum()
    objects["optimizer"].zero_grad()
    loss.backward()
    objects["optimizer"].step()
    return loss.item(), random.random(), np.random.rand(), torch.rand(()).item()


def test_resume_continues_exactly(tmp_path):
    seed_everything(0)
    objects = make_objects()
    objects["buffer"].extend(TensorDict({"x": torch.randn(30, 3)}, batch_size=[30]))
    for _ in range(3):
        train_step(objects)
    save_checkpoint(tmp_path / "ckpt.pt", objects, counters={"step": 3, "elapsed_s": 1.5})
    uninterrupted = [train_step(objects) for _ in range(5)]

    seed_everything(123)  # a new process would start from other states
    restored = make_objects()
    counters = load_checkpoint(tmp_path / "ckpt.pt", restored)
    assert counters == {"step": 3, "elapsed_s": 1.5}
    assert len(restored["buffer"]) == 30
    assert [train_step(restored) for _ in range(5)] == uninterrupted
    for p, q in zip(objects["model"].parameters(), restored["model"].parameters(), strict=True):
        assert torch.equal(p, q)


def test_failed_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    objects = make_objects()
    path = save_checkpoint(tmp_path / "ckpt.pt", objects, counters={"step": 1})

    def torn_save(payload, handle):
        handle.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint.torch, "save", torn_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, objects, counters={"step": 2})
    monkeypatch.undo()
    assert load_checkpoint(path, make_objects()) == {"step": 1}


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint at .*nothing to resume"):
        load_checkpoint(tmp_path / "missing.pt", make_objects())
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(tmp_path / "garbage.pt", make_objects())
    objects = make_objects()
    save_checkpoint(tmp_path / "ckpt.pt", objects)
    del objects["buffer"]
    with pytest.raises(CheckpointError, match=r"holds \['buffer', 'model', 'optimizer'\]"):
        load_checkpoint(tmp_path / "ckpt.pt", objects)


def test_seed_everything_is_reproducible():
    seed_everything(7)
    first = (random.random(), np.random.rand(), torch.rand(()).item())
    seed_everything(7)
    assert (random.random(), np.random.rand(), torch.rand(()).item()) == first
