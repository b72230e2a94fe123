"""Tests of pipeline.envs: the standard env interface, DiscreteActions, the registry, seeding."""

import itertools

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, OneHot, Unbounded
from torchrl.envs import DMControlEnv, EnvBase, TransformedEnv, check_env_specs

from pipeline.envs import (
    KNOWN_ENVS,
    DiscreteActions,
    UnknownEnvironmentError,
    episode_end_spec,
    known_envs,
    make_env,
    register_env,
    seed_generator,
    unregister_env,
)

DISCRETE_ENVS = {"gym:Acrobot-v1"}
CONTINUOUS_ENVS = [name for name in KNOWN_ENVS if name not in DISCRETE_ENVS]


def _discrete_actions(env: TransformedEnv) -> DiscreteActions:
    """The DiscreteActions transform that make_env appended last."""
    transform = env.transform[-1]
    assert isinstance(transform, DiscreteActions)
    return transform


def _uniform_actions(env: TransformedEnv, steps: int, seed: int = 0) -> torch.Tensor:
    """``steps`` actions drawn uniformly in the (box) action space, from a seeded generator."""
    low, high = env.action_spec.space.low, env.action_spec.space.high  # [d]
    generator = torch.Generator().manual_seed(seed)
    return low + (high - low) * torch.rand(steps, *low.shape, generator=generator)  # [T, d]


def _play(env: TransformedEnv, actions: torch.Tensor) -> TensorDictBase:
    """Step ``env`` from a reset with the given actions ([T, ...]); returns the [T] rollout."""
    steps = iter(actions)

    def policy(td: TensorDictBase) -> TensorDictBase:
        return td.set("action", next(steps))

    return env.rollout(len(actions), policy, break_when_any_done=False)


@pytest.mark.parametrize(
    ("name", "discrete_actions"),
    [(name, None) for name in KNOWN_ENVS] + [(name, 5) for name in CONTINUOUS_ENVS],
)
def test_known_env_has_standard_interface(name: str, discrete_actions: int | None) -> None:
    env = make_env(name, seed=0, discrete_actions=discrete_actions)
    check_env_specs(env, seed=0)

    assert set(env.observation_spec.keys()) == {"observation", "step_count", "episode_reward"}
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.dtype == torch.float32 and obs_spec.ndim == 1
    assert env.reward_spec.dtype == torch.float32 and env.reward_spec.shape == (1,)
    if discrete_actions is not None:
        action_dim = env.base_env.action_spec.shape[-1]
        assert isinstance(env.action_spec, OneHot)
        assert env.action_spec.shape == (discrete_actions**action_dim,)

    rollout = env.rollout(4)  # [T]
    steps = rollout.shape[0]
    assert rollout["observation"].dtype == torch.float32
    assert rollout["next", "observation"].shape == (steps, obs_spec.shape[0])
    assert torch.equal(rollout["next", "step_count"].squeeze(-1), torch.arange(1, steps + 1))
    # RewardSum adds float32 rewards one by one; torch.cumsum on CPU accumulates in
    # float64, so it can differ in the last bit: compare with a float32 running sum
    running_sum = torch.stack(list(itertools.accumulate(rollout["next", "reward"])))  # [T, 1]
    assert torch.equal(rollout["next", "episode_reward"], running_sum)


def test_max_steps_truncates() -> None:
    rollout = make_env("gym:Pendulum-v1", seed=0, max_steps=3).rollout(10)
    assert rollout.shape == (3,)
    assert rollout["next", "truncated"].squeeze(-1).tolist() == [False, False, True]


def test_dmc_observation_follows_the_task_spec_order() -> None:
    # finger/spin orders its observations position, velocity, touch: not alphabetical
    env = make_env("dmc:finger/spin", seed=3)
    base = DMControlEnv("finger", "spin")
    base.set_seed(3)
    keys = list(base._env.observation_spec())
    assert keys == ["position", "velocity", "touch"]
    raw = base.reset()
    expected = torch.cat([raw[key] for key in keys]).to(torch.float32)
    assert torch.equal(env.reset()["observation"], expected)


def test_other_backend_names_work() -> None:
    env = make_env("dmc:reacher/easy", seed=0)
    assert env.observation_spec["observation"].shape == (6,)  # position 2, to_target 2, velocity 2


@pytest.mark.parametrize(
    "name",
    ["nope", "dmc:cartpole/nope", "dmc:cartpole", "dmc:nodomain/easy", "gym:NoSuch-v0", "x:y"],
)
def test_unknown_name_raises_with_known_names(name: str) -> None:
    with pytest.raises(UnknownEnvironmentError) as info:
        make_env(name)
    assert isinstance(info.value, ValueError)
    message = str(info.value)
    assert repr(name) in message
    assert "dmc:cartpole/swingup" in message and "gym:Acrobot-v1" in message


def test_discrete_actions_endpoints_on_cartpole() -> None:
    env = make_env("dmc:cartpole/swingup", seed=0, discrete_actions=5)
    transform = _discrete_actions(env)
    expected = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0]).unsqueeze(-1)  # [5, 1]
    assert torch.equal(transform.values, expected)
    for index in range(5):
        one_hot = torch.nn.functional.one_hot(torch.tensor(index), 5)
        assert env.action_spec.is_in(one_hot)
        continuous = transform.inv(TensorDict(action=one_hot))["action"]
        assert torch.equal(continuous, expected[index])


def test_discrete_actions_reach_the_base_env() -> None:
    # stepping with one-hot index i == stepping the continuous env with values[i]
    discrete = make_env("dmc:cartpole/swingup", seed=1, discrete_actions=5)
    continuous = make_env("dmc:cartpole/swingup", seed=1)
    indices = torch.tensor([0, 4, 2, 1, 3, 4])
    values = _discrete_actions(discrete).values  # [5, 1]
    one_hot = torch.nn.functional.one_hot(indices, 5)  # [T, 5]
    played = _play(discrete, one_hot)
    expected = _play(continuous, values[indices])
    assert torch.equal(played["next", "observation"], expected["next", "observation"])
    assert torch.equal(played["action"], one_hot)


def test_discrete_actions_product_grid_on_reacher() -> None:
    env = make_env("gym:Reacher-v5", seed=0, discrete_actions=3)
    base_spec = env.base_env.action_spec
    assert base_spec.space.low.tolist() == [-1.0, -1.0]
    assert base_spec.space.high.tolist() == [1.0, 1.0]
    assert env.action_spec.shape == (9,)
    values = _discrete_actions(env).values  # [9, 2]
    axis = torch.tensor([-1.0, 0.0, 1.0])
    assert torch.equal(values, torch.cartesian_prod(axis, axis))  # first dim varies slowest
    assert {tuple(row) for row in values.tolist()} == set(
        itertools.product(axis.tolist(), repeat=2)
    )


def test_discrete_actions_rejects_discrete_env() -> None:
    with pytest.raises(ValueError, match="discrete_actions=5 for 'gym:Acrobot-v1'"):
        make_env("gym:Acrobot-v1", discrete_actions=5)


def test_discrete_actions_needs_two_values() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        DiscreteActions(1)


class CounterEnv(EnvBase):
    """A 1-D counter: the action is added to a float64 count; the reward is minus its size."""

    def __init__(self, start: float = 0.0, device: str = "cpu") -> None:
        super().__init__(device=device)
        self.start = start
        self.observation_spec = Composite(count=Unbounded((1,), dtype=torch.float64))
        self.action_spec = Bounded(-1.0, 1.0, (1,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        # the state lives in the env: make_env replaces "count" by "observation"
        self.count = torch.full((1,), self.start, dtype=torch.float64)
        return TensorDict(count=self.count, done=torch.zeros(1, dtype=torch.bool))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.count = self.count + tensordict["action"].double()
        return TensorDict(
            count=self.count,
            reward=-self.count.abs().float(),
            done=torch.zeros(1, dtype=torch.bool),
        )

    def _set_seed(self, seed: int | None) -> None:
        pass


@pytest.fixture
def counter_name():
    name = "test-counter"
    register_env(name)(CounterEnv)  # the decorator form
    yield name
    unregister_env(name)


def test_registered_env_gets_standard_interface(counter_name: str) -> None:
    assert counter_name in known_envs()
    env = make_env(counter_name, seed=0, start=2.0, max_steps=4)
    check_env_specs(env, seed=0)
    assert set(env.observation_spec.keys()) == {"observation", "step_count", "episode_reward"}
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.dtype == torch.float32 and obs_spec.shape == (1,)

    rollout = _play(env, torch.tensor([[0.5], [-1.0], [1.0], [1.0]]))
    assert rollout["observation"].squeeze(-1).tolist() == [2.0, 2.5, 1.5, 2.5]
    assert rollout["next", "observation"].squeeze(-1).tolist() == [2.5, 1.5, 2.5, 3.5]
    assert rollout["next", "episode_reward"][-1].item() == -10.0
    assert rollout["next", "truncated"][-1].item()


def test_registered_env_with_discrete_actions(counter_name: str) -> None:
    env = make_env(counter_name, discrete_actions=3)
    check_env_specs(env, seed=0)
    assert torch.equal(_discrete_actions(env).values, torch.tensor([[-1.0], [0.0], [1.0]]))


def test_register_env_rejects_duplicates_and_prefixes(counter_name: str) -> None:
    with pytest.raises(ValueError, match="already registered"):
        register_env(counter_name, CounterEnv)
    with pytest.raises(ValueError, match="reserved"):
        register_env("gym:Counter-v0", CounterEnv)


def test_unregistered_name_is_unknown() -> None:
    register_env("test-temporary", CounterEnv)
    unregister_env("test-temporary")
    with pytest.raises(UnknownEnvironmentError):
        make_env("test-temporary")
    with pytest.raises(KeyError):
        unregister_env("test-temporary")


@pytest.mark.parametrize("name", ["dmc:cartpole/swingup", "gym:Pendulum-v1"])
def test_same_seed_same_rollout(name: str) -> None:
    def rollout(seed: int) -> TensorDictBase:
        env = make_env(name, seed=seed)
        return _play(env, _uniform_actions(env, steps=20))

    first, again, other = rollout(7), rollout(7), rollout(8)
    for key in [("next", "observation"), ("next", "reward")]:
        assert torch.equal(first[key], again[key])
    assert not torch.equal(first["next", "observation"], other["next", "observation"])


def test_episode_end_spec_has_the_three_boolean_flags_per_batch_element():
    spec = episode_end_spec((4,))
    assert sorted(spec.keys()) == ["done", "terminated", "truncated"]
    assert spec.shape == torch.Size([4])
    for key in ("done", "terminated", "truncated"):
        assert spec[key].shape == torch.Size([4, 1]) and spec[key].dtype == torch.bool
    assert episode_end_spec()["done"].shape == torch.Size([1])


def test_seed_generator_repeats_a_seed_and_draws_fresh_without_one():
    generator = torch.Generator()
    seed_generator(generator, 7)
    first = torch.rand(3, generator=generator)
    seed_generator(generator, 7)
    assert torch.equal(torch.rand(3, generator=generator), first)
    seed_generator(generator, None)
    assert not torch.equal(torch.rand(3, generator=generator), first)
