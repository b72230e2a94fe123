"""modules/dqn.py: TorchRL's DQN as the recipes build it, on a linear Q-network set by hand."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import OneHot

from modules.dqn import build_dqn

GAMMA = 0.9


def transition(terminated: bool = False) -> TensorDict:
    """s = (1, 0), a = 1, r = 1, s' = (0, 1)."""
    done = torch.tensor([[terminated]])
    return TensorDict({"observation": torch.tensor([[1.0, 0.0]]),
                       "action": torch.tensor([[0, 1]]),
                       "next": {"observation": torch.tensor([[0.0, 1.0]]),
                                "reward": torch.tensor([[1.0]]),
                                "terminated": done, "done": done}}, batch_size=[1])


def linear_dqn(double_dqn: bool = False):
    """A DQN with no hidden layer, Q(s) = W s, whose target network holds W_T (below) and whose
    online network then gets W_O."""
    loss, actor = build_dqn(2, OneHot(2), (), gamma=GAMMA, double_dqn=double_dqn)
    (layer,) = [module for module in actor.modules() if isinstance(module, nn.Linear)]
    with torch.no_grad():
        layer.weight.copy_(torch.tensor([[1.0, 2.0], [3.0, 4.0]]))  # W_T: Q_T(s') = (2, 4)
        layer.bias.zero_()
    loss.target_value_network_params.update_(loss.value_network_params)
    with torch.no_grad():
        layer.weight.copy_(torch.tensor([[1.0, 5.0], [3.0, 0.0]]))  # W_O: Q(s) = (1, 3),
    return loss, actor                                               # Q(s') = (5, 0)


def test_dqn_target_is_the_target_networks_max() -> None:
    loss, _ = linear_dqn()
    # target 1 + 0.9 max(2, 4) = 4.6 against Q(s, 1) = 3
    assert loss(transition())["loss"].item() == pytest.approx((4.6 - 3.0) ** 2, rel=1e-6)


def test_double_dqn_picks_the_next_action_with_the_online_network() -> None:
    loss, _ = linear_dqn(double_dqn=True)
    # argmax Q(s') = 0, valued by the target network: 1 + 0.9 * 2 = 2.8 against 3
    assert loss(transition())["loss"].item() == pytest.approx((2.8 - 3.0) ** 2, rel=1e-5)


def test_terminal_transition_targets_the_reward_alone() -> None:
    loss, _ = linear_dqn()
    assert loss(transition(terminated=True))["loss"].item() == pytest.approx((1.0 - 3.0) ** 2)


def test_the_actor_is_greedy_and_shares_the_trained_weights() -> None:
    loss, actor = linear_dqn()
    out = actor(TensorDict({"observation": torch.tensor([[1.0, 0.0], [0.0, 1.0]])}, [2]))
    assert out["action_value"].tolist() == [[1.0, 3.0], [5.0, 0.0]]
    assert out["action"].tolist() == [[0, 1], [1, 0]]
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.1)
    loss(transition())["loss"].backward()
    optimizer.step()
    # d/dW_1 (Q(s, 1) - 4.6)^2 = 2 (3 - 4.6) s = (-3.2, 0) and d/db_1 = -3.2:
    # W_1 = (3.32, 0), b_1 = 0.32, so Q(s, 1) = 3.64; row 0 has no gradient
    after = actor(TensorDict({"observation": torch.tensor([[1.0, 0.0]])}, [1]))
    assert after["action_value"][0].tolist() == pytest.approx([1.0, 3.64])


def test_hidden_layers_and_shapes() -> None:
    loss, actor = build_dqn(4, OneHot(3), (8, 5), gamma=GAMMA)
    widths = [(m.in_features, m.out_features) for m in actor.modules() if isinstance(m, nn.Linear)]
    assert widths == [(4, 8), (8, 5), (5, 3)]
    out = actor(TensorDict({"observation": torch.zeros(7, 4)}, [7]))
    assert out["action_value"].shape == (7, 3) and out["action"].shape == (7, 3)
    assert sum(p.numel() for p in loss.parameters()) == 4 * 8 + 8 + 8 * 5 + 5 + 5 * 3 + 3
