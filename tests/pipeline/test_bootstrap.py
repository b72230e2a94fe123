"""pipeline/bootstrap.py: bootstrap masks drawn on write into a replay buffer."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from pipeline.bootstrap import MASK_KEY, BootstrapMasks


def make_buffer(probability: float, seed: int = 0) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(storage=LazyTensorStorage(5000), batch_size=64,
                                  transform=BootstrapMasks(9, probability, seed=seed))


def transitions(n: int) -> TensorDict:
    return TensorDict({"observation": torch.arange(n, dtype=torch.float32).unsqueeze(-1)},
                      batch_size=[n])


def test_masks_are_bernoulli_and_stored_with_the_transition() -> None:
    buffer = make_buffer(0.5)
    buffer.extend(transitions(4000))
    stored = buffer.storage[:][MASK_KEY]  # [4000, 9]
    assert stored.shape == (4000, 9) and set(stored.unique().tolist()) <= {0.0, 1.0}
    assert abs(stored.mean().item() - 0.5) < 0.02  # 36000 draws: sd 0.0026
    sample = buffer.sample()
    rows = sample["observation"].squeeze(-1).long()
    assert torch.equal(sample[MASK_KEY], stored[rows])  # the same mask at every sampling


def test_probability_one_keeps_every_sample_and_seeds_fix_the_masks() -> None:
    full = make_buffer(1.0)
    full.extend(transitions(100))
    assert bool((full.storage[:][MASK_KEY] == 1).all())
    first, second, other = make_buffer(0.5, seed=1), make_buffer(0.5, seed=1), make_buffer(0.5, 2)
    for buffer in (first, second, other):
        buffer.extend(transitions(100))
    assert torch.equal(first.storage[:][MASK_KEY], second.storage[:][MASK_KEY])
    assert not torch.equal(first.storage[:][MASK_KEY], other.storage[:][MASK_KEY])


def test_the_generator_is_in_the_buffer_state_dict() -> None:
    buffer = make_buffer(0.5, seed=3)
    buffer.extend(transitions(10))
    restored = make_buffer(0.5, seed=4)
    restored.load_state_dict(buffer.state_dict())
    buffer.extend(transitions(10))
    restored.extend(transitions(10))
    assert torch.equal(buffer.storage[:][MASK_KEY], restored.storage[:][MASK_KEY])


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="num_heads must be >= 1"):
        BootstrapMasks(0)
    with pytest.raises(ValueError, match=r"probability must be in \(0, 1\]"):
        BootstrapMasks(3, probability=0.0)
