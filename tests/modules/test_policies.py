import copy
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType, set_exploration_type

from modules.policies import TanhPolicy, nopg_actor


def test_deterministic_policy_is_max_action_times_tanh_of_the_network():
    policy = TanhPolicy(obs_dim=1, act_dim=1, hidden=2, max_action=3.0, stochastic=False)
    hidden, output = policy.net[0], policy.net[2]
    assert isinstance(hidden, torch.nn.Linear) and isinstance(output, torch.nn.Linear)
    with torch.no_grad():  # f(s) = relu(s) + 2 relu(-s) - 0.5
        hidden.weight.copy_(torch.tensor([[1.0], [-1.0]]))
        hidden.bias.zero_()
        output.weight.copy_(torch.tensor([[1.0, 2.0]]))
        output.bias.fill_(-0.5)
    obs = torch.tensor([[2.0], [-1.0], [0.25], [-10.0]])  # f = 1.5, 1.5, -0.25, 19.5
    expected = torch.tensor([[3 * math.tanh(1.5)], [3 * math.tanh(1.5)],
                             [3 * math.tanh(-0.25)], [3 * math.tanh(19.5)]])
    torch.testing.assert_close(policy(obs), expected)


def test_stochastic_policy_has_a_sigmoid_scale_per_action_dimension():
    torch.manual_seed(1)
    policy = TanhPolicy(obs_dim=3, act_dim=2, hidden=4, max_action=1.0, stochastic=True)
    obs = torch.randn(8, 3)
    mean, scale = policy(obs)
    raw = policy.net(obs)  # [8, 4]: two mean heads, then two scale heads
    torch.testing.assert_close(mean, torch.tanh(raw[:, :2]))
    torch.testing.assert_close(scale, torch.sigmoid(raw[:, 2:]))


def test_nopg_actor_pairs_a_stochastic_actor_with_its_mean():
    torch.manual_seed(2)
    actor, greedy = nopg_actor(2, 1, hidden=6, max_action=2.0, stochastic=True)
    td = TensorDict({"observation": torch.randn(5, 2)}, [5])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        mode = actor(td.clone())["action"]
    torch.testing.assert_close(greedy(td.clone())["action"], mode)
    assert hasattr(actor, "get_dist") and not hasattr(greedy, "get_dist")
    deterministic, same = nopg_actor(2, 1, hidden=6, max_action=2.0, stochastic=False)
    assert deterministic is same


def test_the_mean_of_a_stochastic_actor_copies_with_its_weights():
    torch.manual_seed(3)
    actor, greedy = nopg_actor(2, 1, hidden=4, max_action=1.0, stochastic=True)
    td = TensorDict({"observation": torch.randn(6, 2)}, [6])
    before = greedy(td.clone())["action"]
    frozen = copy.deepcopy(greedy)
    with torch.no_grad():
        for parameter in actor.parameters():
            parameter.add_(1.0)
    assert not torch.equal(greedy(td.clone())["action"], before)  # the mean follows the actor
    torch.testing.assert_close(frozen(td.clone())["action"], before)  # the copy does not
    frozen.load_state_dict(greedy.state_dict())
    torch.testing.assert_close(frozen(td.clone())["action"], greedy(td.clone())["action"])


def test_a_standardised_policy_is_the_raw_policy_of_the_standardised_observation():
    torch.manual_seed(4)
    loc, scale = torch.tensor([-0.5, 0.002]), torch.tensor([0.4, 0.03])
    raw = TanhPolicy(obs_dim=2, act_dim=1, hidden=5, max_action=1.0, stochastic=True)
    standardised = TanhPolicy(obs_dim=2, act_dim=1, hidden=5, max_action=1.0, stochastic=True,
                              observation_loc=loc, observation_scale=scale)
    standardised.net.load_state_dict(raw.net.state_dict())
    obs = torch.tensor([[-0.5, 0.002], [-0.1, 0.032], [-0.9, -0.028]])
    z = torch.tensor([[0.0, 0.0], [1.0, 1.0], [-1.0, -1.0]])  # (obs - loc) / scale
    for got, want in zip(standardised(obs), raw(z), strict=True):
        torch.testing.assert_close(got, want)
    # the statistics are buffers: in state_dict, absent from a raw policy's
    assert {"observation_loc", "observation_scale"} <= set(standardised.state_dict())
    assert set(raw.state_dict()) == {"net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias"}


@pytest.mark.parametrize(("loc", "scale", "message"), [
    (torch.zeros(2), None, "both"),
    (torch.zeros(3), torch.ones(3), "shape"),
    (torch.zeros(2), torch.tensor([1.0, 0.0]), "> 0"),
    (torch.tensor([0.0, float("nan")]), torch.ones(2), "finite"),
])
def test_bad_standardisation_statistics_are_refused(loc, scale, message):
    with pytest.raises(ValueError, match=message):
        nopg_actor(2, 1, hidden=3, max_action=1.0, stochastic=False,
                   observation_loc=loc, observation_scale=scale)
