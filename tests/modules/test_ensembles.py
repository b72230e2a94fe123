"""modules/ensembles.py: the batched ensemble, action selection from heads, masked losses."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from modules.ensembles import (
    EnsembleExplorationPolicy,
    EnsembleLinear,
    EnsembleQNetwork,
    HeadPolicy,
    MajorityVotePolicy,
    action_values_of,
    masked_head_loss,
)


def linear_layers(net: EnsembleQNetwork) -> list[EnsembleLinear]:
    """The network's layers, input first."""
    layers = [layer for layer in net.layers if isinstance(layer, EnsembleLinear)]
    assert len(layers) == len(net.layers)
    return layers


def test_ensemble_linear_equals_one_matmul_per_head() -> None:
    torch.manual_seed(0)
    layer = EnsembleLinear(4, 3, 5)
    x = torch.randn(4, 7, 3)  # [M, N, in]
    expected = torch.stack([x[m] @ layer.weight[m] + layer.bias[m] for m in range(4)])
    torch.testing.assert_close(layer(x), expected, rtol=1e-6, atol=1e-6)


def test_ensemble_network_heads_are_independent_and_q_e_starts_near_zero() -> None:
    torch.manual_seed(0)
    net = EnsembleQNetwork(6, 3, num_heads=10, hidden=(100,), exploration_head=True)
    q = net(torch.randn(256, 6))  # [B, M, A]
    assert q.shape == (256, 10, 3)
    ordinary = q[:, 1:]
    assert ordinary.abs().mean() > 0.1
    assert q[:, 0].abs().max() < 1e-3 * ordinary.abs().max() * 10
    flat = linear_layers(net)[0].weight.reshape(10, -1)
    correlation = torch.corrcoef(flat)[~torch.eye(10, dtype=torch.bool)]
    assert correlation.abs().max() < 0.2  # independent draws, 600 weights per head
    assert net(torch.randn(6)).shape == (10, 3)  # unbatched


def test_ensemble_network_head_equals_its_own_mlp() -> None:
    torch.manual_seed(1)
    net = EnsembleQNetwork(4, 2, num_heads=3, hidden=(8, 5))
    x = torch.randn(9, 4)
    *hidden, output = linear_layers(net)
    for m in range(3):
        h = x
        for layer in hidden:
            h = torch.relu(h @ layer.weight[m] + layer.bias[m])
        expected = h @ output.weight[m] + output.bias[m]
        torch.testing.assert_close(net(x)[:, m], expected, rtol=1e-6, atol=1e-6)


def test_shared_torso_gets_gradients_from_every_head() -> None:
    torch.manual_seed(2)
    torso = nn.Linear(5, 8)
    net = EnsembleQNetwork(8, 2, num_heads=4, hidden=(16,), torso=torso)
    for m in range(4):
        torso.zero_grad()
        net(torch.randn(3, 5))[:, m].sum().backward()
        assert torso.weight.grad is not None and torso.weight.grad.abs().sum() > 0


def test_action_values_of_one_hot_and_categorical() -> None:
    q = torch.arange(12.0).reshape(2, 2, 3)  # [B=2, M=2, A=3]
    one_hot = torch.tensor([[0, 0, 1], [1, 0, 0]])
    assert action_values_of(q, one_hot, "one_hot").tolist() == [[2.0, 5.0], [6.0, 9.0]]
    index = torch.tensor([[2], [0]])
    assert action_values_of(q, index, "categorical").tolist() == [[2.0, 5.0], [6.0, 9.0]]
    with pytest.raises(ValueError, match="one-hot action must have shape"):
        action_values_of(q, torch.tensor([2, 0]), "one_hot")
    with pytest.raises(ValueError, match="action_space must be"):
        action_values_of(q, index, "discrete")


def test_masked_head_loss_value_and_zero_gradient_where_masked() -> None:
    prediction = torch.tensor([[1.0, 2.0], [0.0, -1.0]], requires_grad=True)  # [B=2, M=2]
    target = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    mask = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    loss = masked_head_loss(prediction, target, mask, "l2")
    assert loss.item() == pytest.approx((1.0 + 0.0 + 1.0 + 4.0) / 2)
    loss.backward()
    assert prediction.grad is not None and prediction.grad[0, 1].item() == 0.0
    assert prediction.grad.tolist() == [[1.0, 0.0], [-1.0, -2.0]]  # d/dp (p - t)^2 / B
    with pytest.raises(ValueError, match="bootstrap_mask must have shape"):
        masked_head_loss(prediction, target, mask[:, :1], "l2")


def _heads_prefer_their_index(batch: int = 1) -> torch.Tensor:
    """``[B, M=4, A=4]``: ordinary head k prefers action k; Q_E (head 0) strongly action 0."""
    q = torch.eye(4).unsqueeze(0).repeat(batch, 1, 1)
    q[:, 0] = torch.tensor([100.0, 0.0, 0.0, 0.0])
    return q


def test_exploration_policy_draws_a_head_per_episode_and_q_e_with_probability_chi() -> None:
    policy = EnsembleExplorationPolicy(exploration_head=True, chi=0.25, seed=0)
    actions = []
    for _ in range(400):
        td = TensorDict({"action_value": _heads_prefer_their_index(),
                         "is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
        first = policy(td)["action"].argmax(-1).item()
        td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
        assert policy(td)["action"].argmax(-1).item() == first  # same head within an episode
        actions.append(first)
    counts = torch.bincount(torch.tensor(actions), minlength=4)
    assert 70 <= counts[0] <= 130  # psi = 1: Q_E wins; 100 expected, sd 8.7
    assert all(counts[k] >= 70 for k in (1, 2, 3))  # the ordinary heads, uniformly


def test_bootstrapped_policy_uses_every_head_and_never_adds_q_e() -> None:
    policy = EnsembleExplorationPolicy(exploration_head=False, seed=1)
    q = torch.eye(4).unsqueeze(0)  # head k prefers action k, head 0 action 0
    seen = set()
    for _ in range(100):
        td = TensorDict({"action_value": q, "is_init": torch.ones(1, 1, dtype=torch.bool)},
                        batch_size=[1])
        seen.add(policy(td)["action"].argmax(-1).item())
    assert seen == {0, 1, 2, 3}


def _action_encodes_head_and_psi(batch: int) -> torch.Tensor:
    """``[B, M=4, A=6]`` where ``argmax_a Q_i + psi Q_E`` is action ``2 (i - 1) + psi``: head
    ``i`` (1..3) rates action ``2 (i - 1)`` 2 and ``2 (i - 1) + 1`` 1.5, Q_E adds 1 to the
    odd actions (so 2 beats 1.5, but 1.5 + 1 beats 2 and every other 0 + 1)."""
    q = torch.zeros(batch, 4, 6)
    for head in (1, 2, 3):
        q[:, head, 2 * (head - 1)] = 2.0
        q[:, head, 2 * (head - 1) + 1] = 1.5
    q[:, 0, 1::2] = 1.0
    return q


def test_exploration_policy_writes_the_episode_flag_it_acts_on() -> None:
    """``optimistic`` is the drawn ``psi`` (the parity of the encoded action), kept through the
    episode; without an exploration head it is always False."""
    batch = 16
    policy = EnsembleExplorationPolicy(exploration_head=True, chi=0.5, seed=5)
    flags = []
    for is_init in (True, False, False):
        td = policy(TensorDict({"action_value": _action_encodes_head_and_psi(batch),
                                "is_init": torch.full((batch, 1), is_init)}, [batch]))
        assert td["optimistic"].shape == (batch, 1) and td["optimistic"].dtype == torch.bool
        assert td["optimistic"].squeeze(-1).tolist() == [
            a % 2 == 1 for a in td["action"].argmax(-1).tolist()]
        flags.append(td["optimistic"].squeeze(-1).tolist())
    assert flags[0] == flags[1] == flags[2] and 0 < sum(flags[0]) < batch
    bootstrapped = EnsembleExplorationPolicy(exploration_head=False, seed=5)
    td = bootstrapped(TensorDict({"action_value": _action_encodes_head_and_psi(batch),
                                  "is_init": torch.ones(batch, 1, dtype=torch.bool)}, [batch]))
    assert not td["optimistic"].any()


def test_exploration_policy_state_dict_resumes_the_draws() -> None:
    """A policy loaded mid-episode keeps the episode's head and psi and draws the next
    episodes' as the uninterrupted policy does."""
    batch = 8
    policy = EnsembleExplorationPolicy(exploration_head=True, chi=0.5, seed=3)

    def step(module: EnsembleExplorationPolicy, is_init: list[bool]) -> list[int]:
        td = TensorDict({"action_value": _action_encodes_head_and_psi(batch),
                         "is_init": torch.tensor(is_init).reshape(batch, 1)},
                        batch_size=[batch])
        return module(td)["action"].argmax(-1).tolist()

    first = step(policy, [True] * batch)  # the episodes' draws: action 2 (head - 1) + psi
    assert len(set(first)) >= 4  # the draws differ between the copies: the test can tell
    assert {a % 2 for a in first} == {0, 1}  # psi = 0 and psi = 1 both drawn
    copy = EnsembleExplorationPolicy(exploration_head=True, chi=0.5, seed=99)
    copy.load_state_dict(policy.state_dict())
    # mid-episode (is_init False): the restored head and psi act, as they do uninterrupted
    assert step(copy, [False] * batch) == step(policy, [False] * batch) == first
    # half the copies start a new episode: their new draws agree, the others' episodes go on
    restart = [index % 2 == 0 for index in range(batch)]
    resumed, uninterrupted = step(copy, restart), step(policy, restart)
    assert resumed == uninterrupted
    assert [a for a, new in zip(resumed, restart, strict=True) if not new] == first[1::2]


def test_majority_vote_excludes_the_exploration_head() -> None:
    q = torch.tensor([[[9.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 3.0, 0.0]]])
    td = TensorDict({"action_value": q}, batch_size=[1])
    assert MajorityVotePolicy(exploration_head=True)(td.clone())["action"].tolist() == [[0, 1, 0]]
    # with head 0 voting, actions 0 and 1 tie at two votes each: the lower index wins
    assert MajorityVotePolicy(exploration_head=False)(td)["action"].tolist() == [[1, 0, 0]]


def test_head_policy_acts_on_one_head_with_or_without_the_exploration_head() -> None:
    # head 0 (Q_E) prefers action 2 by 3; head 1 prefers action 0 by 1, head 2 action 1 by 4
    q = torch.tensor([[[0.0, 0.0, 3.0], [1.0, 0.0, 0.0], [0.0, 4.0, 0.0]]])  # [1, 3, 3]
    td = TensorDict({"action_value": q}, batch_size=[1])

    def act(policy: HeadPolicy) -> list:
        return policy(td.clone())["action"].tolist()

    assert act(HeadPolicy(1)) == [[1, 0, 0]]
    assert act(HeadPolicy(1, optimistic=True)) == [[0, 0, 1]]  # 1 + 0 < 0 + 3
    assert act(HeadPolicy(2, optimistic=True)) == [[0, 1, 0]]  # Q_E's 3 < head 2's gap 4
    assert act(HeadPolicy(0)) == [[0, 0, 1]]
    with pytest.raises(ValueError, match="head 0 is Q_E"):
        HeadPolicy(0, optimistic=True)
    with pytest.raises(ValueError, match="out of range"):
        HeadPolicy(3)(td.clone())
