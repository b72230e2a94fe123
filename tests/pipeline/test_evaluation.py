import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule, QValueActor

from pipeline.envs import make_env
from pipeline.evaluation import evaluate_episodes, evaluate_policy


def zero_torque():
    return TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1), ["observation"],
                            ["action"])


def test_returns_are_the_episode_reward_sums_from_the_seeded_states():
    env = make_env("gym:Pendulum-v1", max_steps=7)
    returns = evaluate_policy(env, zero_torque(), episodes=3, max_steps=100, seed=5)
    env.set_seed(5)
    expected = [env.rollout(100, zero_torque())["next", "reward"].sum() for _ in range(3)]
    assert returns.shape == (3,)
    assert torch.equal(returns, torch.stack(expected))
    assert len(set(returns.tolist())) == 3  # three different initial states
    assert torch.equal(evaluate_policy(env, zero_torque(), episodes=3, max_steps=100, seed=5),
                       returns)


def test_max_steps_caps_an_episode():
    env = make_env("gym:Pendulum-v1")
    capped = evaluate_policy(env, zero_torque(), episodes=1, max_steps=4, seed=0)
    env.set_seed(0)
    assert torch.equal(capped[0], env.rollout(4, zero_torque())["next", "reward"].sum())


def test_episodes_have_their_lengths_and_discounted_returns():
    env = make_env("gym:MountainCarContinuous-v0")
    push_right = TensorDictModule(lambda obs: torch.ones(*obs.shape[:-1], 1), ["observation"],
                                  ["action"])
    episodes = evaluate_episodes(env, push_right, episodes=2, max_steps=40, seed=0, gamma=0.5)
    assert episodes.lengths.tolist() == [40, 40]  # pushing right alone cannot reach the goal
    assert torch.allclose(episodes.returns, torch.full((2,), -0.1 * 40))  # -0.1 a^2 per step
    discounted = -0.1 * (1 - 0.5 ** 40) / (1 - 0.5)  # sum_{t<40} 0.5^t (-0.1)
    assert torch.allclose(episodes.discounted_returns,
                          torch.full((2,), discounted, dtype=torch.float64))
    assert torch.equal(evaluate_policy(env, push_right, episodes=2, max_steps=40, seed=0),
                       episodes.returns)
    pump = TensorDictModule(lambda obs: torch.tanh(1000 * obs[..., 1:]), ["observation"],
                            ["action"])
    env.set_seed(0)
    rollout = env.rollout(500, pump)
    assert rollout["next", "terminated"][-1].item()  # pumping reaches the goal
    rewards = rollout["next", "reward"].reshape(-1).double()  # [T]
    episodes = evaluate_episodes(env, pump, episodes=1, max_steps=500, seed=0, gamma=0.99)
    assert episodes.lengths.tolist() == [rollout.shape[0]]
    assert torch.equal(episodes.returns[0], rollout["next", "reward"].sum())
    assert episodes.discounted_returns[0].item() == pytest.approx(
        (rewards * 0.99 ** torch.arange(len(rewards), dtype=torch.float64)).sum().item())
    undiscounted = evaluate_episodes(env, pump, episodes=1, max_steps=500, seed=0)
    assert undiscounted.discounted_returns[0].item() == pytest.approx(rewards.sum().item())


def test_epsilon_greedy_policy_is_evaluated_greedily():
    env = make_env("dmc:cartpole/balance", discrete_actions=3, frame_skip=10)
    q_net = torch.nn.Linear(5, 3)
    actor = QValueActor(q_net, in_keys=["observation"], spec=env.action_spec)
    noisy = TensorDictSequential(actor, EGreedyModule(env.action_spec, eps_init=1.0))
    greedy = evaluate_policy(env, actor, episodes=2, max_steps=100, seed=1)
    with set_exploration_type(ExplorationType.RANDOM):  # evaluation overrides the caller's mode
        evaluated = evaluate_policy(env, noisy, episodes=2, max_steps=100, seed=1)
    assert torch.equal(evaluated, greedy)


def test_needs_at_least_one_episode():
    with pytest.raises(ValueError, match="episodes must be >= 1, got 0"):
        evaluate_policy(make_env("gym:Pendulum-v1"), zero_torque(), episodes=0, max_steps=5,
                        seed=0)
