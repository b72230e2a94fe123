"""Q-function ensembles for bootstrapped and optimistic DQN (thesis section 7.2.2).

:class:`EnsembleQNetwork` evaluates ``M`` Q-heads in one vectorised call: every layer after an
optional shared torso is an :class:`EnsembleLinear`, ``M`` independent weight matrices applied
by one batched matrix product over head-major activations ``[M, N, width]``, so ``M`` heads
cost one kernel launch per layer instead of ``M``. Each head's weights are drawn independently
(Glorot uniform, Table D.4), and with ``exploration_head=True`` head 0 is the exploration head
``Q_E``, whose output layer starts at ``exploration_init_scale`` times its Glorot draw with
zero bias, so that ``Q_E ~ 0`` at first.

Acting (Algorithm 3) and evaluating with an ensemble, on a ``TensorDict`` holding the heads'
``action_value [*B, M, A]``:

- :class:`EnsembleExplorationPolicy`: at the start of each episode (``is_init``, from TorchRL's
  ``InitTracker``) draw an ordinary head ``i`` and, with probability ``chi``, the optimistic
  flag ``psi``; act ``argmax_a Q_i(s, a) + psi Q_E(s, a)``. Without an exploration head this is
  bootstrapped DQN's behaviour (a head per episode).
- :class:`MajorityVotePolicy`: the greedy action most ordinary heads agree on (evaluation).
- :class:`HeadPolicy`: one head's greedy action, optionally with ``Q_E`` added: what an episode
  of :class:`EnsembleExplorationPolicy` does once its head and flag are drawn (inspection).

Actions are written one-hot (``[*B, A]``), as TorchRL's ``QValueModule`` writes them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule
from torchrl.objectives.utils import distance_loss

__all__ = [
    "EnsembleExplorationPolicy",
    "EnsembleLinear",
    "EnsembleQNetwork",
    "MajorityVotePolicy",
    "EnsembleQLoss",
    "action_values_of",
    "masked_head_loss",
]


class EnsembleLinear(nn.Module):
    """``M`` independent linear layers, head-major: ``x [M, N, in] -> [M, N, out]`` in one
    ``baddbmm`` (bias and batched product fused).

    Weights ``[M, in, out]`` drawn per head from Glorot's uniform distribution, biases 0.
    An input shared by the heads can be passed as ``x.expand(M, N, in)`` (a view).
    """

    def __init__(self, num_heads: int, in_features: int, out_features: int) -> None:
        super().__init__()
        if min(num_heads, in_features, out_features) < 1:
            raise ValueError(f"num_heads, in_features and out_features must be >= 1, got "
                             f"{(num_heads, in_features, out_features)}")
        bound = math.sqrt(6.0 / (in_features + out_features))
        self.weight = nn.Parameter(torch.empty(num_heads, in_features, out_features)
                                   .uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(num_heads, out_features))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


class EnsembleQNetwork(nn.Module):
    """``M`` Q-heads: observation ``[..., D]`` -> ``action_value [..., M, A]``.

    Args:
        in_features: ``D``, or the torso's output width when a ``torso`` is given.
        num_actions: ``A``.
        num_heads: ``M`` (with an exploration head, head 0 is ``Q_E``).
        hidden: widths of each head's hidden layers (ReLU).
        torso: a module shared by all heads, applied first (e.g. a convolution).
        exploration_head: make head 0 the exploration head ``Q_E`` (output starts near 0).
        exploration_init_scale: factor on ``Q_E``'s initial output weights.
    """

    def __init__(self, in_features: int, num_actions: int, *, num_heads: int,
                 hidden: Sequence[int] = (100,), torso: nn.Module | None = None,
                 exploration_head: bool = False, exploration_init_scale: float = 1e-3) -> None:
        super().__init__()
        if num_heads < (2 if exploration_head else 1):
            raise ValueError(f"num_heads must be >= {2 if exploration_head else 1} "
                             f"(exploration_head={exploration_head}), got {num_heads}")
        self.num_heads, self.num_actions = num_heads, num_actions
        self.exploration_head = exploration_head
        self.torso = torso
        widths = [in_features, *hidden, num_actions]
        layers = [EnsembleLinear(num_heads, w_in, w_out)
                  for w_in, w_out in zip(widths[:-1], widths[1:], strict=True)]
        if exploration_head:
            with torch.no_grad():
                layers[-1].weight[0] *= exploration_init_scale
                layers[-1].bias[0] = 0.0
        self.layers = nn.ModuleList(layers)

    def forward(self, observation: Tensor) -> Tensor:
        features = self.torso(observation) if self.torso is not None else observation
        batch = features.shape[:-1]
        flat = features.reshape(-1, features.shape[-1])  # [N, D]
        h = flat.expand(self.num_heads, *flat.shape)  # [M, N, D], a view
        for layer in self.layers[:-1]:
            h = torch.relu(layer(h))
        q = self.layers[-1](h)  # [M, N, A]
        return q.transpose(0, 1).reshape(*batch, self.num_heads, self.num_actions)


def action_values_of(action_value: Tensor, action: Tensor, action_space: str) -> Tensor:
    """Each head's value of the taken action: ``[B, M, A]`` and the action -> ``[B, M]``.

    ``action`` is one-hot ``[B, A]`` (``action_space="one_hot"``) or an index ``[B]`` /
    ``[B, 1]`` (``"categorical"``).
    """
    if action_space == "one_hot":
        if action.shape != action_value.shape[:1] + action_value.shape[-1:]:
            raise ValueError(f"a one-hot action must have shape [B, A] = "
                             f"{[action_value.shape[0], action_value.shape[-1]]}, got "
                             f"{list(action.shape)}")
        index = action.argmax(-1)
    elif action_space == "categorical":
        index = action.reshape(-1).long()
        if index.shape[0] != action_value.shape[0]:
            raise ValueError(f"a categorical action must have shape [B] or [B, 1] with "
                             f"B = {action_value.shape[0]}, got {list(action.shape)}")
    else:
        raise ValueError(f"action_space must be 'one_hot' or 'categorical', got {action_space!r}")
    expanded = index.view(-1, 1, 1).expand(-1, action_value.shape[1], 1)  # [B, M, 1]
    return action_value.gather(-1, expanded).squeeze(-1)


def masked_head_loss(prediction: Tensor, target: Tensor, mask: Tensor,
                     loss_function: str) -> Tensor:
    """``mean_b sum_m mask_bm loss(prediction_bm, target_bm)``: ``[B, M]`` each -> ``[]``.

    A head whose mask is 0 for a sample gets no gradient from it (the bootstrap of Osband
    et al.); ``loss_function`` is TorchRL's ``"l2"``, ``"smooth_l1"`` (Huber) or ``"l1"``.
    """
    if mask.shape != prediction.shape:
        raise ValueError(f"bootstrap_mask must have shape {list(prediction.shape)} (one entry "
                         f"per sample and head), got {list(mask.shape)}")
    per_head = distance_loss(prediction, target, loss_function)  # [B, M]
    return (mask.to(per_head.dtype) * per_head).sum(-1).mean()


class EnsembleExplorationPolicy(TensorDictModuleBase):
    """Algorithm 3's behaviour: ``argmax_a Q_i(s, a) + psi Q_E(s, a)``, ``i`` and ``psi`` drawn
    per episode.

    Reads ``action_value [*B, M, A]`` and ``is_init [*B, 1]`` (episodes that start now), writes
    a one-hot ``action [*B, A]`` and the episode's flag ``optimistic [*B, 1]`` (``psi``, bool),
    which a collected batch then carries, so that the optimistic steps and episodes can be told
    apart. With ``exploration_head=True`` head 0 is ``Q_E`` and ``i`` is drawn from heads
    ``1..M-1``, ``psi = 1`` with probability ``chi``; otherwise ``i`` is drawn from all heads and
    ``psi = 0`` (bootstrapped DQN). The drawn heads are part of the state dict, so a checkpoint
    resumes mid-episode.
    """

    in_keys = ["action_value", "is_init"]
    out_keys = ["action", "optimistic"]

    def __init__(self, *, exploration_head: bool, chi: float = 0.25, seed: int = 0) -> None:
        super().__init__()
        if not 0.0 <= chi <= 1.0:
            raise ValueError(f"chi must be in [0, 1], got {chi}")
        self.exploration_head, self.chi = exploration_head, chi
        self.generator = torch.Generator().manual_seed(seed)
        self.head = torch.empty(0, dtype=torch.long)  # [*B] drawn per episode
        self.optimistic = torch.empty(0, dtype=torch.bool)  # [*B] psi

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q = tensordict.get("action_value")  # [*B, M, A]
        batch = q.shape[:-2]
        restart = tensordict.get("is_init").reshape(batch).bool()
        if self.head.shape != batch:
            self.head = torch.zeros(batch, dtype=torch.long)
            self.optimistic = torch.zeros(batch, dtype=torch.bool)
            restart = torch.ones(batch, dtype=torch.bool)
        first = 1 if self.exploration_head else 0
        drawn = first + torch.randint(q.shape[-2] - first, batch, generator=self.generator)
        self.head = torch.where(restart, drawn, self.head)
        if self.exploration_head:
            flip = torch.rand(batch, generator=self.generator) < self.chi
            self.optimistic = torch.where(restart, flip, self.optimistic)
        values = q.gather(-2, self.head[..., None, None].expand(*batch, 1, q.shape[-1]))
        values = values.squeeze(-2)  # [*B, A]
        if self.exploration_head:
            values = values + self.optimistic.unsqueeze(-1) * q[..., 0, :]
        tensordict.set("optimistic", self.optimistic.unsqueeze(-1).clone())
        return tensordict.set("action", _one_hot_argmax(values))

    def get_extra_state(self) -> dict:
        return {"generator": self.generator.get_state(), "head": self.head.clone(),
                "optimistic": self.optimistic.clone()}

    def set_extra_state(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.head, self.optimistic = state["head"].clone(), state["optimistic"].clone()


class MajorityVotePolicy(TensorDictModuleBase):
    """The greedy action most ordinary heads agree on: ``action_value [*B, M, A]`` -> one-hot
    ``action [*B, A]`` (ties to the lowest action index). Head 0 does not vote when it is the
    exploration head."""

    in_keys = ["action_value"]
    out_keys = ["action"]

    def __init__(self, *, exploration_head: bool) -> None:
        super().__init__()
        self.first = 1 if exploration_head else 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q = tensordict.get("action_value")[..., self.first:, :]  # [*B, M', A]
        votes = nn.functional.one_hot(q.argmax(-1), q.shape[-1]).sum(-2)  # [*B, A]
        return tensordict.set("action", _one_hot_argmax(votes.to(q.dtype)))


class HeadPolicy(TensorDictModuleBase):
    """``argmax_a Q_head(s, a) + psi Q_E(s, a)`` for a fixed ``head`` and ``psi``
    (``optimistic``): ``action_value [*B, M, A]`` -> one-hot ``action [*B, A]``.

    ``optimistic=True`` needs an exploration head (head 0), which then cannot be ``head``.
    """

    in_keys = ["action_value"]
    out_keys = ["action"]

    def __init__(self, head: int, *, optimistic: bool = False) -> None:
        super().__init__()
        if head < 0 or (optimistic and head == 0):
            raise ValueError(f"head must be >= 0 (>= 1 with optimistic=True: head 0 is Q_E), "
                             f"got {head}")
        self.head, self.optimistic = head, optimistic

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q = tensordict.get("action_value")  # [*B, M, A]
        if self.head >= q.shape[-2]:
            raise ValueError(f"head {self.head} out of range: the ensemble has {q.shape[-2]} "
                             f"heads")
        values = q[..., self.head, :]  # [*B, A]
        if self.optimistic:
            values = values + q[..., 0, :]
        return tensordict.set("action", _one_hot_argmax(values))


def _one_hot_argmax(values: Tensor) -> Tensor:
    """One-hot (int64) of the argmax over the last axis: ``[*B, A] -> [*B, A]``."""
    return nn.functional.one_hot(values.argmax(-1), values.shape[-1])


class EnsembleQLoss(LossModule):
    """Shared base of :class:`modules.bdqn.BDQNLoss` and :class:`modules.odqn.ODQNLoss`: the
    keys of a transition, the value network writing ``action_value [B, M, A]`` and its target
    copy (``target_value_network_params``, copied by TorchRL's ``HardUpdate``/``SoftUpdate``).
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

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network: TensorDictModule, *, gamma: float, loss_function: str,
                 action_space: str) -> None:
        super().__init__()
        if not 0 <= gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        if loss_function not in ("l1", "l2", "smooth_l1"):
            raise ValueError(f"loss_function must be 'l1', 'l2' or 'smooth_l1', got "
                             f"{loss_function!r}")
        if action_space not in ("one_hot", "categorical"):
            raise ValueError(f"action_space must be 'one_hot' or 'categorical', got "
                             f"{action_space!r}")
        self.gamma, self.loss_function, self.action_space = gamma, loss_function, action_space
        self.convert_to_functional(value_network, "value_network", create_target_params=True)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: the targets are computed in ``forward``."""

    def transition_values(self, tensordict: TensorDictBase
                          ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """What both losses read from a batch of ``B`` transitions: each head's value of the
        taken action ``[B, M]`` (online network, with gradients), the target network's
        ``action_value`` at the next state ``[B, M, A]``, the reward ``[B]`` and the discount
        ``gamma (1 - terminated)`` ``[B]`` (the last three detached)."""
        keys = self.tensor_keys
        q = self.action_values(tensordict, keys.observation)  # [B, M, A]
        q_taken = action_values_of(q, tensordict.get(keys.action), self.action_space)
        with torch.no_grad():
            next_q = self.action_values(tensordict, keys.next_observation, target=True)
            reward = tensordict.get(keys.reward).reshape(-1).to(q.dtype)  # [B]
            terminated = tensordict.get(keys.terminated).reshape(-1)
            discount = self.gamma * (~terminated.bool()).to(q.dtype)  # [B]
        return q_taken, next_q, reward, discount

    def action_values(self, tensordict: TensorDictBase, observation_key: NestedKey, *,
                      target: bool = False) -> Tensor:
        """``action_value [B, M, A]`` at ``observation_key``, of the online or target network."""
        network = self.value_network
        params = self.target_value_network_params if target else self.value_network_params
        inputs = TensorDict({network.in_keys[0]: tensordict.get(observation_key)},
                            batch_size=tensordict.batch_size)
        with params.to_module(network):
            network(inputs)
        q = inputs.get(self.tensor_keys.action_value)
        if q.dim() != 3:
            raise ValueError(f"the value network must write {self.tensor_keys.action_value!r} "
                             f"with shape [B, M, A], got {list(q.shape)}")
        return q
