"""The thesis' NOPG policies (appendix B.3): one hidden ReLU layer, a tanh-bounded action.

NOPG-D: ``a = a_max tanh(f(s))``. NOPG-S: a Gaussian with mean ``a_max tanh(f(s))`` and
standard deviation ``sigmoid(g(s))``, ``f`` and ``g`` two heads of the same network. The
network reads the raw observation, as in the thesis, or, given ``observation_loc`` and
``observation_scale``, the standardised ``(s - loc) / scale`` (e.g. the data's mean and
standard deviation, for observations of very different scales).
"""

from __future__ import annotations

import warnings

import torch
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import IndependentNormal
from torchrl.objectives import BCLoss


class TanhPolicy(torch.nn.Module):
    """``a_max tanh(f(s))`` ``[B, act_dim]`` and, if stochastic, ``sigmoid(g(s))`` beside it.

    ``observation_loc`` and ``observation_scale`` (``[obs_dim]``, both or neither; the scale
    finite and > 0) make ``f`` and ``g`` read ``(s - loc) / scale``; they are buffers, so
    they travel with the weights in ``state_dict`` and copies.
    """

    observation_loc: torch.Tensor | None
    observation_scale: torch.Tensor | None

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, max_action: float,
                 stochastic: bool, observation_loc: torch.Tensor | None = None,
                 observation_scale: torch.Tensor | None = None) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.max_action = max_action
        self.stochastic = stochastic
        outputs = 2 * act_dim if stochastic else act_dim
        self.net = torch.nn.Sequential(torch.nn.Linear(obs_dim, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, outputs))
        loc, scale = _standardisation(obs_dim, observation_loc, observation_scale)
        self.register_buffer("observation_loc", loc)
        self.register_buffer("observation_scale", scale)

    def forward(self, observation: torch.Tensor):
        loc, scale = self.observation_loc, self.observation_scale
        if loc is not None and scale is not None:
            observation = (observation - loc) / scale
        out = self.net(observation)  # [B, act_dim] or [B, 2 act_dim]
        mean = self.max_action * torch.tanh(out[..., : self.act_dim])
        return (mean, torch.sigmoid(out[..., self.act_dim :])) if self.stochastic else mean


def _standardisation(obs_dim: int, loc: torch.Tensor | None, scale: torch.Tensor | None
                     ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``loc`` and ``scale`` as float tensors ``[obs_dim]``, checked; or ``(None, None)``."""
    if loc is None and scale is None:
        return None, None
    if loc is None or scale is None:
        raise ValueError("give both observation_loc and observation_scale, or neither")
    loc = torch.as_tensor(loc, dtype=torch.get_default_dtype()).detach().clone()
    scale = torch.as_tensor(scale, dtype=torch.get_default_dtype()).detach().clone()
    for name, value in (("observation_loc", loc), ("observation_scale", scale)):
        if value.shape != (obs_dim,):
            raise ValueError(f"{name} must have shape ({obs_dim},), got {tuple(value.shape)}")
    if not (torch.isfinite(loc).all() and torch.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError(f"observation_loc must be finite and observation_scale finite and "
                         f"> 0, got {loc.tolist()} and {scale.tolist()}")
    return loc, scale


def nopg_actor(obs_dim: int, act_dim: int, *, hidden: int, max_action: float,
               stochastic: bool, observation_loc: torch.Tensor | None = None,
               observation_scale: torch.Tensor | None = None
               ) -> tuple[TensorDictModule, TensorDictModule]:
    """The actor for :class:`~modules.nopg.NOPGLoss` (a ``TensorDictModule`` writing
    ``action``, or a ``ProbabilisticActor``) and its deterministic (mean) version for
    evaluation; both read ``observation`` (standardised inside the policy when
    ``observation_loc`` and ``observation_scale`` are given, see :class:`TanhPolicy`)."""
    policy = TanhPolicy(obs_dim, act_dim, hidden, max_action, stochastic,
                        observation_loc, observation_scale)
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


def behaviour_cloning_loss(policy: TensorDictModule) -> BCLoss:
    """TorchRL's ``BCLoss`` of a deterministic ``policy`` writing ``action``:
    ``loss_bc = mean((policy(s) - a)^2)`` over a batch of (s, a)."""
    with warnings.catch_warnings():  # TorchRL 0.15's BCLoss declares no target parameters
        warnings.filterwarnings("ignore", "The name target_actor_network_params")
        return BCLoss(policy, loss_function="l2")
