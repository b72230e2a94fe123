"""Bootstrapped DQN (Osband et al., 2016), the baseline of thesis section 7.3, as a TorchRL loss.

An ensemble of ``M`` Q-heads (e.g. :class:`modules.ensembles.EnsembleQNetwork` without an
exploration head), each trained on its own target with its own target network values and a
Bernoulli(p) bootstrap mask per sample and head (the second term of eq. 7.13 over all heads):

    loss = mean_b sum_m mask_bm l(r + gamma (1 - terminated) max_a' Q^T_m(s', a') - Q_m(s, a)).

A head whose mask is 0 for a sample gets no gradient from it. Acting draws a head per episode
(:class:`modules.ensembles.EnsembleExplorationPolicy` with ``exploration_head=False``);
evaluation takes the heads' majority vote (:class:`modules.ensembles.MajorityVotePolicy`).

Keys read (remap with ``set_keys``): ``observation``, ``action`` (one-hot ``[B, A]`` or an
index), ``bootstrap_mask [B, M]``, ``("next", "observation")``, ``("next", "reward") [B, 1]``,
``("next", "terminated") [B, 1]``. Output: ``loss`` and the detached diagnostic ``q_spread``
(mean standard deviation of the heads' ``Q(s, a)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictParams
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from modules.ensembles import action_values_of, ensemble_action_values, masked_head_loss

__all__ = ["BDQNLoss"]


class BDQNLoss(LossModule):
    """Bootstrapped DQN on an ensemble writing ``action_value [B, M, A]``; see the module doc.

    Args:
        value_network: a ``TensorDictModule`` writing ``action_value`` ``[B, M, A]``.
        gamma: discount factor.
        loss_function: ``"l2"``, ``"smooth_l1"`` (Huber) or ``"l1"``.
        action_space: ``"one_hot"`` or ``"categorical"``.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of a transition; remap with ``set_keys``."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        action_value: NestedKey = "action_value"
        bootstrap_mask: NestedKey = "bootstrap_mask"
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")
        next_observation: NestedKey = ("next", "observation")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss"]

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network: TensorDictModule, *, gamma: float,
                 loss_function: str = "l2", action_space: str = "one_hot") -> None:
        super().__init__()
        if not 0 <= gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        self.gamma, self.loss_function, self.action_space = gamma, loss_function, action_space
        self.convert_to_functional(value_network, "value_network", create_target_params=True)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: the targets are computed in :meth:`forward`."""

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        q = ensemble_action_values(self, tensordict, keys.observation,
                                   self.value_network_params)  # [B, M, A]
        q_taken = action_values_of(q, tensordict.get(keys.action), self.action_space)  # [B, M]
        with torch.no_grad():
            next_q = ensemble_action_values(self, tensordict, keys.next_observation,
                                            self.target_value_network_params)  # [B, M, A]
            reward = tensordict.get(keys.reward).reshape(-1, 1).to(q.dtype)  # [B, 1]
            terminated = tensordict.get(keys.terminated).reshape(-1, 1)
            discount = self.gamma * (~terminated.bool()).to(q.dtype)  # [B, 1]
            target = reward + discount * next_q.amax(-1)  # [B, M]
        loss = masked_head_loss(q_taken, target, tensordict.get(keys.bootstrap_mask),
                                self.loss_function)
        return TensorDict({"loss": loss, "q_spread": q_taken.detach().std(-1).mean()},
                          batch_size=[])

