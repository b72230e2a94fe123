"""The thesis' NOPG policies (appendix B.3): one hidden ReLU layer, a tanh-bounded action.

NOPG-D: ``a = a_max tanh(f(s))``. NOPG-S: a Gaussian with mean ``a_max tanh(f(s))`` and
standard deviation ``sigmoid(g(s))``, ``f`` and ``g`` two heads of the same network.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import IndependentNormal


class TanhPolicy(torch.nn.Module):
    """``a_max tanh(f(s))`` ``[B, act_dim]`` and, if stochastic, ``sigmoid(g(s))`` beside it."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, max_action: float,
                 stochastic: bool) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.max_action = max_action
        self.stochastic = stochastic
        outputs = 2 * act_dim if stochastic else act_dim
        self.net = torch.nn.Sequential(torch.nn.Linear(obs_dim, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, outputs))

    def forward(self, observation: torch.Tensor):
        out = self.net(observation)  # [B, act_dim] or [B, 2 act_dim]
        mean = self.max_action * torch.tanh(out[..., : self.act_dim])
        return (mean, torch.sigmoid(out[..., self.act_dim :])) if self.stochastic else mean


def nopg_actor(obs_dim: int, act_dim: int, *, hidden: int, max_action: float,
               stochastic: bool) -> tuple[TensorDictModule, TensorDictModule]:
    """The actor for :class:`~modules.nopg.NOPGLoss` (a ``TensorDictModule`` writing
    ``action``, or a ``ProbabilisticActor``) and its deterministic (mean) version for
    evaluation; both read ``observation``."""
    policy = TanhPolicy(obs_dim, act_dim, hidden, max_action, stochastic)
    if not stochastic:
        actor = TensorDictModule(policy, ["observation"], ["action"])
        return actor, actor
    params = TensorDictModule(policy, ["observation"], ["loc", "scale"])
    actor = ProbabilisticActor(params, in_keys=["loc", "scale"], out_keys=["action"],
                               distribution_class=IndependentNormal)
    mean = TensorDictModule(MeanAction(policy), ["observation"], ["action"])
    return actor, mean


class MeanAction(torch.nn.Module):
    """The mean action ``a_max tanh(f(s))`` of a stochastic :class:`TanhPolicy`, with the
    policy as a submodule, so that its weights are in ``state_dict`` and copies."""

    def __init__(self, policy: TanhPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.policy(observation)[0]
