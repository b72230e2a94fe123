"""ODQNLoss (modules/odqn.py) and BDQNLoss (modules/bdqn.py) on tabular Q-ensembles."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import OneHot
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate

from modules.bdqn import BDQNLoss
from modules.odqn import ODQNLoss, belief_kl

GAMMA = 0.9


class TableQ(nn.Module):
    """``action_value [B, M, A]`` looked up from a table ``[S, M, A]`` by integer observation."""

    def __init__(self, table: torch.Tensor) -> None:
        super().__init__()
        self.table = nn.Parameter(table.clone())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.table[observation.reshape(-1).long()]


def ensemble(table: torch.Tensor) -> TensorDictModule:
    return TensorDictModule(TableQ(table), in_keys=["observation"], out_keys=["action_value"])


def batch(states, actions, rewards, next_states, terminated, mask) -> TensorDict:
    num_actions = 2
    return TensorDict({
        "observation": torch.tensor(states).unsqueeze(-1),
        "action": nn.functional.one_hot(torch.tensor(actions), num_actions),
        "bootstrap_mask": torch.tensor(mask, dtype=torch.float32),
        "next": {
            "observation": torch.tensor(next_states).unsqueeze(-1),
            "reward": torch.tensor(rewards, dtype=torch.float32).unsqueeze(-1),
            "terminated": torch.tensor(terminated).unsqueeze(-1),
            "done": torch.tensor(terminated).unsqueeze(-1),
        },
    }, batch_size=[len(states)])


# table [S=3, M=3, A=2]: head 0 is Q_E, heads 1 and 2 ordinary
TABLE = torch.tensor([
    [[0.0, 0.5], [1.0, 2.0], [0.0, -1.0]],
    [[0.5, 0.0], [0.0, 1.0], [1.0, 0.0]],
    [[0.1, 0.2], [3.0, 0.0], [2.0, 1.0]],
])
DATA = dict(states=[0, 2], actions=[1, 0], rewards=[1.0, 0.0], next_states=[1, 2],
            terminated=[False, True])


def test_odqn_losses_hand_computed() -> None:
    loss = ODQNLoss(ensemble(TABLE), gamma=GAMMA, eta=2.0, iota_max=1.0)
    out = loss(batch(**DATA, mask=[[1.0, 0.0], [1.0, 1.0]]))
    # sample 0: s=0, a=1 -> Q_1 = 2, Q_2 = -1; next state 1: max Q_1 = 1, max Q_2 = 1
    # sample 1: s=2, a=0 -> Q_1 = 3, Q_2 = 2; terminated: targets = reward = 0
    ordinary = ((1 + GAMMA * 1 - 2.0) ** 2 + (0 - 3.0) ** 2 + (0 - 2.0) ** 2) / 2
    assert out["loss_ordinary"].item() == pytest.approx(ordinary, rel=1e-6)
    # Q_E target at s'=1: w = (max(0 + .5, 1 + 0), max(1 + .5, 0 + 0)) = (1, 1.5), v = (1, 1)
    eta = 2.0
    bonus_target = (math.log((math.exp(eta * GAMMA * 1.0) + math.exp(eta * GAMMA * 1.5)) / 2)
                    / eta - GAMMA * 1.0)
    exploration = ((bonus_target - 0.5) ** 2 + (0.0 - 0.1) ** 2) / 2  # Q_E(0, 1), Q_E(2, 0)
    assert out["loss_exploration"].item() == pytest.approx(exploration, rel=1e-6)
    assert out["eta"].item() == 2.0
    assert out["q_e_mean"].item() == pytest.approx((0.5 + 0.1) / 2)


def test_identical_heads_with_zero_q_e_give_dqn_times_the_heads() -> None:
    torch.manual_seed(0)
    head = torch.randn(4, 2)  # [S, A]
    table = torch.cat([torch.zeros(4, 1, 2), head.unsqueeze(1).expand(4, 3, 2)], dim=1)
    odqn = ODQNLoss(ensemble(table), gamma=GAMMA, eta=5.0)
    data = batch(states=[0, 1, 3, 2], actions=[1, 0, 0, 1], rewards=[1.0, 0.0, -1.0, 2.0],
                 next_states=[1, 3, 3, 0], terminated=[False, False, True, False],
                 mask=[[1.0, 1.0, 1.0]] * 4)
    out = odqn(data)
    assert out["loss_exploration"].item() == 0.0  # the exploration target is exactly 0
    assert out["bonus_max"].item() == 0.0
    actor = QValueActor(TableQ(head), in_keys=["observation"], spec=OneHot(2))
    dqn = DQNLoss(actor, delay_value=True, double_dqn=False, loss_function="l2")
    dqn.make_value_estimator(gamma=GAMMA)
    assert out["loss_ordinary"].item() == pytest.approx(3 * dqn(data)["loss"].item(), rel=1e-6)
    bdqn = BDQNLoss(ensemble(head.unsqueeze(1).expand(4, 3, 2)), gamma=GAMMA)
    assert bdqn(data)["loss"].item() == pytest.approx(3 * dqn(data)["loss"].item(), rel=1e-6)


def test_ordinary_heads_learn_as_bdqn_whatever_q_e_holds() -> None:
    # distinct heads and a non-zero Q_E: the ordinary heads' loss and gradients are BDQN's on
    # those heads alone, so Q_E changes only what the ensemble does, not how it is trained
    torch.manual_seed(1)
    table = torch.randn(4, 4, 2)  # [S, M=4, A]: Q_E and 3 ordinary heads
    data = batch(states=[0, 1, 3, 2, 1], actions=[1, 0, 0, 1, 1],
                 rewards=[1.0, 0.0, -1.0, 2.0, 0.5], next_states=[1, 3, 3, 0, 2],
                 terminated=[False, False, True, False, False],
                 mask=[[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 0.0], [1.0, 1.0, 1.0],
                       [0.0, 0.0, 1.0]])
    bdqn = BDQNLoss(ensemble(table[:, 1:]), gamma=GAMMA)
    bdqn_loss = bdqn(data)["loss"]
    bdqn_loss.backward()
    bdqn_grad = bdqn.value_network_params["module", "table"].grad  # [S, 3, A]
    for q_e_shift in (0.0, 5.0):
        shifted = table.clone()
        shifted[:, 0] += q_e_shift
        odqn = ODQNLoss(ensemble(shifted), gamma=GAMMA, eta=3.0)
        out = odqn(data)
        assert out["loss_ordinary"].item() == pytest.approx(bdqn_loss.item(), rel=1e-6)
        out["loss_ordinary"].backward()
        grad = odqn.value_network_params["module", "table"].grad  # [S, M, A]
        torch.testing.assert_close(grad[:, 1:], bdqn_grad)
        assert grad[:, 0].abs().sum().item() == 0.0


def test_a_masked_head_gets_no_gradient_from_the_sample() -> None:
    loss = ODQNLoss(ensemble(TABLE), gamma=GAMMA)
    out = loss(batch(**DATA, mask=[[1.0, 0.0], [1.0, 1.0]]))
    (out["loss_ordinary"] + out["loss_exploration"]).backward()
    grad = loss.value_network_params["module", "table"].grad  # [S, M, A]
    assert grad[0, 2, 1].item() == 0.0  # head 2 masked out for sample 0 (s=0, a=1)
    assert grad[0, 1, 1].item() != 0.0 and grad[0, 0, 1].item() != 0.0
    assert grad[1].abs().sum().item() == 0.0  # next states get no gradient (target network)
    bdqn = BDQNLoss(ensemble(TABLE), gamma=GAMMA)
    bdqn(batch(**DATA, mask=[[0.0, 1.0, 0.0], [1.0, 1.0, 1.0]]))["loss"].backward()
    grad = bdqn.value_network_params["module", "table"].grad
    assert grad[0, 0, 1].item() == 0.0 and grad[0, 2, 1].item() == 0.0
    assert grad[0, 1, 1].item() != 0.0


def test_targets_come_from_the_target_network_until_it_is_updated() -> None:
    loss = ODQNLoss(ensemble(TABLE), gamma=GAMMA, eta=2.0)
    data = batch(**DATA, mask=[[1.0, 1.0], [1.0, 1.0]])
    before = loss(data)["loss_ordinary"].item()
    with torch.no_grad():
        loss.value_network_params["module", "table"][1] += 10.0  # the next state's values
    assert loss(data)["loss_ordinary"].item() == pytest.approx(before, rel=1e-6)
    HardUpdate(loss, value_network_update_interval=1).step()
    assert loss(data)["loss_ordinary"].item() != pytest.approx(before, rel=1e-3)


def test_eta_adapts_from_the_violations_counted_between_target_updates() -> None:
    loss = ODQNLoss(ensemble(TABLE), gamma=GAMMA, eta=2.0, iota_max=0.01)
    data = batch(**DATA, mask=[[1.0, 1.0], [1.0, 1.0]])
    loss(data)
    loss(data)
    # sample 0 (next state 1): w = (1, 1.5); sample 1 terminated: belief uniform, KL 0
    kl = belief_kl(torch.tensor([1.0, 1.5]), GAMMA, 2.0).item()
    assert kl > 0.01
    assert (int(loss.violations), int(loss.constraints)) == (2, 4)
    assert loss.adapt_eta() == pytest.approx(2.0 / (0.5 + 10 * 0.5))
    assert (int(loss.violations), int(loss.constraints)) == (0, 0)
    assert loss.adapt_eta() == pytest.approx(2.0 / 5.5)  # nothing counted: eta kept
    fixed = ODQNLoss(ensemble(TABLE), gamma=GAMMA, eta=2.0, iota_max=0.01, adaptive_eta=False)
    fixed(data)
    assert fixed.adapt_eta() == 2.0
    restored = ODQNLoss(ensemble(TABLE), gamma=GAMMA, eta=7.0)
    restored.load_state_dict(loss.state_dict())
    assert float(restored.eta) == pytest.approx(2.0 / 5.5)


def test_a_nan_divergence_counts_as_a_violated_constraint() -> None:
    """A NaN KL (values that overflowed) must lower eta, not pass for a satisfied constraint."""
    table = TABLE.clone()
    table[1, 1, 0] = float("nan")  # the next state's value of one ordinary head
    loss = ODQNLoss(ensemble(table), gamma=GAMMA, eta=2.0, iota_max=0.01)
    out = loss(batch(**DATA, mask=[[1.0, 1.0], [1.0, 1.0]]))
    assert math.isnan(out["kl_mean"].item())
    assert (int(loss.violations), int(loss.constraints)) == (1, 2)  # sample 1 is terminal


def test_errors_name_the_problem() -> None:
    with pytest.raises(ValueError, match="eta must be finite and > 0"):
        ODQNLoss(ensemble(TABLE), gamma=GAMMA, eta=0.0)
    loss = ODQNLoss(ensemble(TABLE), gamma=GAMMA)
    with pytest.raises(ValueError, match="bootstrap_mask must have shape"):
        loss(batch(**DATA, mask=[[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]))
    flat = TensorDictModule(TableQ(TABLE[:, 0]), in_keys=["observation"],
                            out_keys=["action_value"])
    with pytest.raises(ValueError, match=r"shape \[B, M, A\]"):
        BDQNLoss(flat, gamma=GAMMA)(batch(**DATA, mask=[[1.0, 1.0]] * 2))
