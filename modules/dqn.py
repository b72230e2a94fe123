"""TorchRL's DQN, the one-head baseline of thesis section 7.3, built one way for every recipe.

A ReLU ``MLP`` Q-network on ``observation`` inside a ``QValueActor`` (greedy one-hot
``action``), and TorchRL's ``DQNLoss`` on it with a target network (``delay_value``):

    loss = mean_b l(r + gamma (1 - terminated) Q^T(s', a*) - Q(s, a)),

with ``a* = argmax_a' Q^T(s', a')``, or ``argmax_a' Q(s', a')`` with ``double_dqn``. The
recipes copy the target network with ``HardUpdate`` and explore with ``EGreedyModule``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from torchrl.data import TensorSpec
from torchrl.modules import MLP, QValueActor
from torchrl.objectives import DQNLoss

__all__ = ["build_dqn"]


def build_dqn(observation_dim: int, action_spec: TensorSpec, hidden_sizes: Sequence[int], *,
              gamma: float, double_dqn: bool = False,
              loss_function: Literal["l2", "smooth_l1"] = "l2") -> tuple[DQNLoss, QValueActor]:
    """``(loss, greedy actor)``: the actor reads ``observation [*B, observation_dim]`` and
    writes ``action_value [*B, A]`` and ``action`` (one-hot ``[*B, A]``, ``A`` from
    ``action_spec``); the loss trains it against its target copy."""
    q_net = MLP(in_features=observation_dim, out_features=action_spec.shape[-1],
                num_cells=list(hidden_sizes), activation_class=torch.nn.ReLU)
    actor = QValueActor(q_net, in_keys=["observation"], spec=action_spec)
    loss = DQNLoss(actor, loss_function=loss_function, delay_value=True,
                   double_dqn=double_dqn, action_space=action_spec)
    loss.make_value_estimator(gamma=gamma)
    return loss, actor
