"""Bootstrap masks for ensemble learners, drawn when transitions enter a replay buffer.

Bootstrapped and optimistic DQN (thesis section 7.2.2, Osband et al.) train each ordinary head
on its own random subset of the data: every stored transition carries ``bootstrap_mask
[num_heads]``, each entry 1 with probability ``p`` (0.5 in Table D.4). :class:`BootstrapMasks`
is a replay-buffer transform that draws the masks on write (``extend``/``add``), so that a
transition keeps the same mask every time it is sampled::

    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(5000), batch_size=32,
                                    transform=BootstrapMasks(num_heads=9, probability=0.5))

The masks come from the transform's own ``torch.Generator`` (part of its state dict, so a
checkpointed buffer resumes the same draws). ``probability=1`` gives all-ones masks (no
bootstrap).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

__all__ = ["MASK_KEY", "BootstrapMasks"]

MASK_KEY = "bootstrap_mask"


class BootstrapMasks(Transform):
    """Writes ``bootstrap_mask [*batch, num_heads]`` (float32 0/1, Bernoulli(``probability``))
    into the transitions written to a replay buffer; passes sampled data through unchanged."""

    def __init__(self, num_heads: int, probability: float = 0.5, seed: int = 0) -> None:
        super().__init__(in_keys=[], out_keys=[])
        if num_heads < 1:
            raise ValueError(f"num_heads must be >= 1, got {num_heads}")
        if not 0.0 < probability <= 1.0:
            raise ValueError(f"probability must be in (0, 1], got {probability}")
        self.num_heads, self.probability = num_heads, probability
        self.generator = torch.Generator().manual_seed(seed)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict.batch_size, self.num_heads)
        draws = torch.rand(shape, generator=self.generator)
        return tensordict.set(MASK_KEY, (draws < self.probability).to(torch.float32))

    def get_extra_state(self) -> dict:
        return {"generator": self.generator.get_state()}

    def set_extra_state(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
