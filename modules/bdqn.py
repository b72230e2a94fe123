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

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

from modules.ensembles import EnsembleQLoss, masked_head_loss

__all__ = ["BDQNLoss"]


class BDQNLoss(EnsembleQLoss):
    """Bootstrapped DQN on an ensemble writing ``action_value [B, M, A]``; see the module doc.

    Args:
        value_network: a ``TensorDictModule`` writing ``action_value`` ``[B, M, A]``.
        gamma: discount factor.
        loss_function: ``"l2"``, ``"smooth_l1"`` (Huber) or ``"l1"``.
        action_space: ``"one_hot"`` or ``"categorical"``.
    """

    out_keys = ["loss"]

    def __init__(self, value_network: TensorDictModule, *, gamma: float,
                 loss_function: str = "l2", action_space: str = "one_hot") -> None:
        super().__init__(value_network, gamma=gamma, loss_function=loss_function,
                         action_space=action_space)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        q_taken, next_q, reward, discount = self.transition_values(tensordict)
        target = reward.unsqueeze(-1) + discount.unsqueeze(-1) * next_q.amax(-1)  # [B, M]
        loss = masked_head_loss(q_taken, target, tensordict.get(self.tensor_keys.bootstrap_mask),
                                self.loss_function)
        return TensorDict({"loss": loss, "q_spread": q_taken.detach().std(-1, correction=0).mean()},
                          batch_size=[])

