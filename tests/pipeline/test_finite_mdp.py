"""Tests of pipeline.finite_mdp (the tabular env, value iteration) and pipeline.tabular_tasks
(chain, taxi, frozen lake)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import check_env_specs

from pipeline.finite_mdp import FiniteMDPEnv, value_iteration
from pipeline.tabular_tasks import (
    CHAIN_LARGE_REWARD,
    CHAIN_SMALL_REWARD,
    TAXI_GOAL_REWARDS,
    _tables_from_toy_text,
    chain_env,
    frozen_lake_env,
    taxi_env,
    taxi_state,
)

CHAIN_LEFT, CHAIN_RIGHT = range(2)
UP, RIGHT, DOWN, LEFT = range(4)  # taxi
TAXI_ACTIONS = {"U": UP, "R": RIGHT, "D": DOWN, "L": LEFT}
NO_FLAGS = (False, False, False)
ALL_FLAGS = (True, True, True)
GOAL = (0, 6)


def _fixed_policy(actions: Sequence[int]) -> Callable[[TensorDictBase], TensorDictBase]:
    """A policy playing ``actions`` in order, one per call."""
    remaining = iter(actions)
    return lambda td: td.set("action", torch.tensor(next(remaining)))


def _rollout(env: FiniteMDPEnv, actions: Sequence[int], **kwargs) -> TensorDictBase:
    return env.rollout(len(actions), policy=_fixed_policy(actions), **kwargs)


def _taxi_route(route: str) -> list[int]:
    return [TAXI_ACTIONS[char] for char in route]


def _two_state_tables(terminal_1: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """States 0 and 1. From 0: action 0 stays (reward 1), action 1 goes to 1 (reward 6).
    From 1: action 0 stays (reward 2), action 1 goes to 0 or stays, 1/2 each (reward 0 to 0,
    2 to 1)."""
    transition = torch.tensor(
        [[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [0.5, 0.5]]], dtype=torch.float64
    )
    reward = torch.tensor([[[1.0, 0.0], [0.0, 6.0]], [[0.0, 2.0], [0.0, 2.0]]])
    return transition, reward, torch.tensor([False, terminal_1])


# ------------------------------------------------------------------------------ specs


@pytest.mark.parametrize(
    "make",
    [
        chain_env,
        lambda: chain_env(3),
        taxi_env,
        lambda: taxi_env(slip=0.0, max_steps=5),
        frozen_lake_env,
        lambda: frozen_lake_env(map_name="4x4", slippery=False),
        lambda: chain_env(4, batch_size=3),
        lambda: taxi_env(max_steps=7, batch_size=5),
    ],
    ids=["chain", "chain-3", "taxi", "taxi-deterministic", "frozen-lake", "frozen-lake-4x4",
         "chain-batch", "taxi-batch"],
)
def test_check_env_specs(make: Callable[[], FiniteMDPEnv]) -> None:
    check_env_specs(make(), seed=0, break_when_any_done="both")


def test_specs_and_keys() -> None:
    env = taxi_env(seed=0)
    td = env.reset()
    assert td["observation"].shape == () and td["observation"].dtype == torch.int64
    assert env.observation_spec["observation"].n == 264
    assert env.action_spec.n == 4 and env.action_spec.shape == ()
    td = env.rand_step(td)
    assert td["next", "reward"].shape == (1,) and td["next", "reward"].dtype == torch.float32
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].shape == (1,) and td["next", key].dtype == torch.bool


def test_tables_are_read_only_copies() -> None:
    env = chain_env(5)
    transition = env.transition
    transition.zero_()
    assert env.transition.sum() == 10
    assert env.transition.dtype == env.reward.dtype == env.initial.dtype == torch.float64
    assert env.terminal.dtype == torch.bool
    with pytest.raises(AttributeError):
        env.transition = transition  # type: ignore[misc]  # (read-only: what is tested)


# ------------------------------------------------------------------------------ batches


def test_batched_copies_step_and_reset_independently() -> None:
    env = taxi_env(slip=0.0, max_steps=12, batch_size=3, seed=0)
    td = env.reset()
    assert td["observation"].tolist() == [taxi_state(0, 0, NO_FLAGS)] * 3
    # copy 0: S to G without flags in 10 steps (terminates), then, restarted at S, down twice;
    # copy 1: down twice, away from S, bumps into the left edge 8 times, then right twice
    # to (2, 2) (restarted at S, it would bump twice into the wall at (0, 1) and stay at S);
    # copy 2: down once, 9 bumps, then down and right to (2, 1) (restarted at S: down to
    # (1, 0), then into the wall at (1, 1)).
    # Copies 1 and 2 reach max_steps = 12 at the last step (truncated) only if no reset
    # restarted their step counts; copy 0's count restarted at its reset (2 steps by then).
    routes = ["DDRRRRRUUR" + "DD", "DD" + "L" * 8 + "RR", "D" + "L" * 9 + "DR"]
    cells = [  # hand-traced next cells of each copy, step by step
        [(1, 0), (2, 0), (2, 1), (2, 2), (2, 3), (2, 4), (2, 5), (1, 5), (0, 5), (0, 6),
         (1, 0), (2, 0)],
        [(1, 0)] + [(2, 0)] * 9 + [(2, 1), (2, 2)],
        [(1, 0)] * 10 + [(2, 0), (2, 1)],
    ]
    start = taxi_state(0, 0, NO_FLAGS)
    for step in range(12):
        td["action"] = torch.tensor([TAXI_ACTIONS[route[step]] for route in routes])
        stepped, td = env.step_and_maybe_reset(td)
        expected_next = [taxi_state(*copy[step], NO_FLAGS) for copy in cells]
        assert stepped["next", "observation"].tolist() == expected_next, step
        terminated = stepped["next", "terminated"].squeeze(-1).tolist()
        truncated = stepped["next", "truncated"].squeeze(-1).tolist()
        assert terminated == ([True, False, False] if step == 9 else [False] * 3), step
        assert truncated == ([False, True, True] if step == 11 else [False] * 3), step
        if step == 9:  # only copy 0 restarts; copies 1 and 2 stay where they are
            assert td["observation"].tolist() == [start] + expected_next[1:]
    # after the last step copies 1 and 2 restart at S, copy 0 stays two cells down
    assert td["observation"].tolist() == [taxi_state(2, 0, NO_FLAGS), start, start]


def test_batched_copies_are_independent_draws() -> None:
    env = frozen_lake_env(batch_size=400, seed=1)
    td = env.reset()
    td["action"] = torch.full((400,), 2)  # right: slips to down or up (stays) 1/3 each
    next_states = env.step(td)["next", "observation"]
    counts = torch.bincount(next_states, minlength=64)
    assert set(counts.nonzero().flatten().tolist()) == {0, 1, 8}
    assert (counts[[0, 1, 8]] > 90).all()  # 133 expected each, sd 9.4


# ------------------------------------------------------------------------------ chain


def test_chain_transitions() -> None:
    env = chain_env(50)
    transition, reward = env.transition, env.reward
    assert (env.num_states, env.num_actions) == (50, 2)
    assert transition[1, 1, 2] == 1  # right from s2 goes to s3
    assert transition[1, 0, 0] == 1 and reward[1, 0, 0] == CHAIN_SMALL_REWARD
    assert transition[0, 0, 0] == 1 and reward[0, 0, 0] == CHAIN_SMALL_REWARD  # s1 stays
    assert transition[48, 1, 49] == 1 and reward[48, 1, 49] == CHAIN_LARGE_REWARD
    assert transition[49, 1, 49] == 1 and reward[49, 1, 49] == CHAIN_LARGE_REWARD  # sN stays
    assert reward[10, 1, 11] == 0 and reward[10, 0, 9] == 0
    assert env.initial[1] == 1 and not env.terminal.any()


def test_chain_rollout_to_the_end() -> None:
    length = 50
    env = chain_env(length, seed=0)
    rollout = _rollout(env, [CHAIN_RIGHT] * 60)
    assert len(rollout) == length + 9  # Osband et al.'s episode length N + 9, then truncated
    assert rollout["next", "truncated"][-1] and not rollout["next", "terminated"].any()
    assert not rollout["next", "done"][:-1].any()
    moves = (length - 1) - 1  # from s2 (index 1) to sN (index N - 1)
    rewards = rollout["next", "reward"].flatten()
    first_large = int((rewards == CHAIN_LARGE_REWARD).nonzero()[0])
    assert first_large == moves - 1  # the 48th step, row 47 of the rollout
    assert rollout["next", "observation"][first_large] == length - 1
    assert (rewards[:first_large] == 0).all() and (rewards[first_large:] == 1).all()


def test_reset_restarts_the_step_counter() -> None:
    env = chain_env(5, max_steps=3, seed=0)
    rollout = _rollout(env, [CHAIN_LEFT] * 10, break_when_any_done=False)
    assert rollout["next", "truncated"].flatten().nonzero().flatten().tolist() == [2, 5, 8]
    assert rollout["observation"][[3, 6, 9]].tolist() == [1, 1, 1]  # back in s2 after resets


def test_chain_value_iteration_closed_form() -> None:
    length, gamma = 5, 0.9
    env = chain_env(length)
    q = value_iteration(env.transition, env.reward, env.terminal, gamma)
    # Going right is optimal everywhere: V(sN) = 1 / (1 - gamma) (reward 1 forever) and
    # V(s_i) = gamma^(N - 2 - i) / (1 - gamma) for i <= N - 2 (index i, reward 1 from sN on).
    value = [gamma ** (length - 2 - i) / (1 - gamma) for i in range(length - 1)]
    value.append(1 / (1 - gamma))
    for i in range(length - 1):
        assert q[i, CHAIN_RIGHT].item() == pytest.approx(value[i], abs=1e-8)
    assert q[length - 1, CHAIN_RIGHT].item() == pytest.approx(value[-1], abs=1e-8)
    # Q(s_i, left) = r(s_{i-1}) + gamma V(s_{i-1}), with s1 staying in s1
    into_s1 = CHAIN_SMALL_REWARD + gamma * value[0]
    assert q[0, CHAIN_LEFT].item() == pytest.approx(into_s1, abs=1e-8)
    assert q[1, CHAIN_LEFT].item() == pytest.approx(into_s1, abs=1e-8)
    assert q[3, CHAIN_LEFT].item() == pytest.approx(gamma * value[2], abs=1e-8)


# ------------------------------------------------------------------------------ taxi


def _taxi_shortest_steps(transition: torch.Tensor, start: int, target: int) -> int:
    """Steps of a shortest path from ``start`` to ``target`` in a deterministic model."""
    distance = {start: 0}
    queue = deque([start])
    while queue:
        state = queue.popleft()
        for next_state in (transition[state] > 0).any(0).nonzero().flatten().tolist():
            if next_state not in distance:
                distance[next_state] = distance[state] + 1
                queue.append(next_state)
    return distance[target]


def test_taxi_sizes_and_encoding() -> None:
    env = taxi_env()
    assert (env.num_states, env.num_actions) == (264, 4)
    assert taxi_state(0, 0, NO_FLAGS) == 0
    assert taxi_state(0, 2, NO_FLAGS) == 8  # second free cell
    assert taxi_state(0, 0, (True, False, True)) == 0b101
    assert taxi_state(5, 5, ALL_FLAGS) == 263  # last free cell, all flags
    assert env.initial[taxi_state(0, 0, NO_FLAGS)] == 1
    goal_states = [taxi_state(*GOAL, (bool(b & 1), bool(b & 2), bool(b & 4))) for b in range(8)]
    assert env.terminal.nonzero().flatten().tolist() == goal_states
    with pytest.raises(ValueError, match="not a free cell"):
        taxi_state(0, 1, NO_FLAGS)
    with pytest.raises(ValueError, match="not a free cell"):
        taxi_state(6, 0, NO_FLAGS)


def test_taxi_collects_all_flags() -> None:
    env = taxi_env(slip=0.0, seed=0)
    # to flag 0 at (0, 2), flag 2 at (5, 0), flag 1 at (4, 6), then the goal at (0, 6)
    route = _taxi_route("DDRRUU" + "DDDDLLD" + "URRRRRR" + "LLUURRUU")
    rollout = _rollout(env, route)
    assert len(rollout) == len(route)
    assert rollout["next", "terminated"][-1] and not rollout["next", "done"][:-1].any()
    assert rollout["next", "reward"].sum() == TAXI_GOAL_REWARDS[3] == 15
    observations = rollout["next", "observation"].tolist()
    assert observations[5] == taxi_state(0, 2, (True, False, False))
    assert observations[12] == taxi_state(5, 0, (True, False, True))
    assert observations[19] == taxi_state(4, 6, ALL_FLAGS)
    assert observations[-1] == taxi_state(*GOAL, ALL_FLAGS)
    start = taxi_state(0, 0, NO_FLAGS)
    target = taxi_state(*GOAL, ALL_FLAGS)
    assert _taxi_shortest_steps(env.transition, start, target) == len(route) == 28


def test_taxi_goal_without_flags() -> None:
    env = taxi_env(slip=0.0, seed=0)
    route = _taxi_route("DDRRRRRUUR")
    rollout = _rollout(env, route)
    assert rollout["next", "terminated"][-1] and not rollout["next", "done"][:-1].any()
    assert rollout["next", "reward"].sum() == 0
    assert rollout["next", "observation"][-1] == taxi_state(*GOAL, NO_FLAGS)
    start, target = taxi_state(0, 0, NO_FLAGS), taxi_state(*GOAL, NO_FLAGS)
    assert _taxi_shortest_steps(env.transition, start, target) == len(route)


def test_taxi_goal_rewards() -> None:
    env = taxi_env(slip=0.0)
    reward = env.reward
    for bits in range(8):
        flags = (bool(bits & 1), bool(bits & 2), bool(bits & 4))
        above = taxi_state(1, 6, flags)
        assert reward[above, UP, taxi_state(*GOAL, flags)] == TAXI_GOAL_REWARDS[sum(flags)]
    goal_columns = env.terminal
    assert (reward[:, :, ~goal_columns] == 0).all()


def test_taxi_walls_block() -> None:
    transition = taxi_env(slip=0.0).transition
    start = taxi_state(0, 0, NO_FLAGS)
    assert transition[start, RIGHT, start] == 1  # wall at (0, 1)
    assert transition[start, UP, start] == 1  # off the grid
    assert transition[start, LEFT, start] == 1
    below_wall = taxi_state(2, 1, NO_FLAGS)
    assert transition[below_wall, DOWN, below_wall] == 1  # wall at (3, 1)
    assert transition[below_wall, UP, below_wall] == 1  # wall at (1, 1)
    assert transition[below_wall, RIGHT, taxi_state(2, 2, NO_FLAGS)] == 1


def test_taxi_slip_probabilities() -> None:
    slip = 0.1
    env = taxi_env(slip=slip)
    transition = env.transition
    assert torch.allclose(transition.sum(-1), torch.ones(264, 4, dtype=torch.float64))
    middle = taxi_state(2, 3, NO_FLAGS)
    up = transition[middle, UP]
    assert up[taxi_state(1, 3, NO_FLAGS)].item() == pytest.approx(1 - slip)
    assert up[taxi_state(2, 2, NO_FLAGS)].item() == pytest.approx(slip / 2)
    assert up[taxi_state(2, 4, NO_FLAGS)].item() == pytest.approx(slip / 2)
    assert (up > 0).sum() == 3
    start = taxi_state(0, 0, NO_FLAGS)  # up, right (wall) and left (edge) all stay put
    assert transition[start, UP, start].item() == pytest.approx(1.0)
    right = transition[start, RIGHT]
    assert right[start].item() == pytest.approx(1 - slip / 2)  # right and up stay
    assert right[taxi_state(1, 0, NO_FLAGS)].item() == pytest.approx(slip / 2)


def test_taxi_is_reproducible_per_seed() -> None:
    actions = torch.randint(4, (300,), generator=torch.Generator().manual_seed(0)).tolist()

    def trajectory(env: FiniteMDPEnv) -> tuple[list[int], list[float]]:
        rollout = _rollout(env, actions, break_when_any_done=False)
        return rollout["next", "observation"].tolist(), rollout["next", "reward"].flatten().tolist()

    first = trajectory(taxi_env(slip=0.1, max_steps=50, seed=3))
    assert first == trajectory(taxi_env(slip=0.1, max_steps=50, seed=3))
    reseeded = taxi_env(slip=0.1, max_steps=50, seed=7)
    reseeded.set_seed(3)
    assert trajectory(reseeded) == first
    assert trajectory(taxi_env(slip=0.1, max_steps=50, seed=4))[0] != first[0]


# ------------------------------------------------------------------------------ frozen lake


@pytest.mark.parametrize("map_name", ["4x4", "8x8"])
@pytest.mark.parametrize("slippery", [True, False])
def test_frozen_lake_tables_match_gymnasium(map_name: str, slippery: bool) -> None:
    env = frozen_lake_env(map_name=map_name, slippery=slippery)
    lake: Any = gymnasium.make("FrozenLake-v1", map_name=map_name,
                               is_slippery=slippery).unwrapped  # its tables P, desc, ...
    transition, reward, terminal = env.transition, env.reward, env.terminal
    expected = torch.zeros_like(transition)
    for s in range(lake.observation_space.n):
        for a in range(lake.action_space.n):
            for prob, s_next, r, terminated in lake.P[s][a]:
                expected[s, a, s_next] += prob
                assert reward[s, a, s_next] == r
                assert terminal[s_next] == terminated
    assert torch.equal(transition, expected)
    assert (reward[transition == 0] == 0).all()
    letters = lake.desc.flatten().tolist()
    assert terminal.tolist() == [letter in (b"H", b"G") for letter in letters]
    assert torch.equal(env.initial, torch.as_tensor(lake.initial_state_distrib))
    # reward 1 exactly on entering the goal
    is_goal = torch.tensor([letter == b"G" for letter in letters])
    entering_goal = (transition > 0) & is_goal & ~terminal[:, None, None]
    assert torch.equal(reward != 0, entering_goal) and (reward[entering_goal] == 1).all()


def test_frozen_lake_deterministic_path() -> None:
    env = frozen_lake_env(map_name="4x4", slippery=False, seed=0)
    gym_down, gym_right = 1, 2
    route = [gym_down, gym_down, gym_right, gym_right, gym_down, gym_right]
    rollout = _rollout(env, route)
    assert rollout["next", "observation"].tolist() == [4, 8, 9, 10, 14, 15]
    assert rollout["next", "reward"].flatten().tolist() == [0, 0, 0, 0, 0, 1]
    assert rollout["next", "terminated"][-1]


def test_toy_text_conflicts_raise() -> None:
    two_rewards = {0: {0: [(0.5, 0, 0.0, False), (0.5, 0, 1.0, False)]}}
    with pytest.raises(ValueError, match="two rewards for next state 0"):
        _tables_from_toy_text(two_rewards, 1, 1)
    two_flags = {0: {0: [(0.5, 1, 0.0, False)]}, 1: {0: [(1.0, 1, 0.0, True)]}}
    with pytest.raises(ValueError, match="disagree on terminated"):
        _tables_from_toy_text(two_flags, 2, 1)


# ------------------------------------------------------------------------------ errors


def _bad_tables(problem: str) -> dict[str, Any]:
    """Arguments of FiniteMDPEnv with one ``problem``."""
    transition, reward, terminal = _two_state_tables(terminal_1=False)
    kwargs: dict[str, Any] = {
        "transition": transition,
        "reward": reward,
        "terminal": terminal,
        "initial": torch.tensor([1.0, 0.0]),
    }
    if problem == "row sum":
        transition[0, 1] = torch.tensor([0.0, 0.5])
    elif problem == "negative":
        transition[1, 1] = torch.tensor([1.5, -0.5])
    elif problem == "transition shape":
        kwargs["transition"] = transition[:, :, :1]
    elif problem == "reward shape":
        kwargs["reward"] = reward[:, :1]
    elif problem == "terminal shape":
        kwargs["terminal"] = torch.tensor([False, False, False])
    elif problem == "terminal dtype":
        kwargs["terminal"] = torch.tensor([0.0, 0.0])
    elif problem == "initial on terminal":
        kwargs["terminal"] = torch.tensor([True, False])
    elif problem == "initial sum":
        kwargs["initial"] = torch.tensor([0.5, 0.2])
    elif problem == "initial negative":
        kwargs["initial"] = torch.tensor([1.5, -0.5])
    elif problem == "initial shape":
        kwargs["initial"] = torch.tensor([1.0])
    return kwargs


BAD_TABLE_CASES = [
    ("row sum", r"transition\[0, 1\] \(state 0, action 1\) sums to 0.5, not 1"),
    ("negative", r"transition\[1, 1, 1\] = -0.5 is a negative probability"),
    ("transition shape", r"transition must have shape \[S, A, S\]"),
    ("reward shape", "reward must have the shape of transition"),
    ("terminal shape", r"terminal must be a bool tensor of shape \(2,\)"),
    ("terminal dtype", "terminal must be a bool tensor"),
    ("initial on terminal", r"initial puts mass on the terminal state\(s\) \[0\]"),
    ("initial sum", "initial sums to 0.7"),
    ("initial negative", "initial must be finite and non-negative"),
    ("initial shape", r"initial must have shape \(2,\)"),
]


@pytest.mark.parametrize(
    ("problem", "message"), BAD_TABLE_CASES, ids=[problem for problem, _ in BAD_TABLE_CASES]
)
def test_bad_tables_raise(problem: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        FiniteMDPEnv(**_bad_tables(problem))


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: chain_env(5, max_steps=0), "max_steps must be None or an int >= 1"),
        (lambda: chain_env(2), "length must be >= 3"),
        (lambda: taxi_env(slip=1.5), r"slip must be in \[0, 1\]"),
        (lambda: frozen_lake_env(map_name="5x5"), "map_name must be one of"),
    ],
    ids=["max-steps", "chain-length", "slip", "map-name"],
)
def test_bad_arguments_raise(make: Callable[[], FiniteMDPEnv], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make()


def test_stepping_an_ended_episode_raises() -> None:
    env = chain_env(3, max_steps=1, seed=0)
    td = env.reset().set("action", torch.tensor(CHAIN_RIGHT))
    with pytest.raises(ValueError, match=r"action must be in \[0, 2\)"):
        env.step(td.clone().set("action", torch.tensor(2)))
    td = env.step(td)
    assert td["next", "truncated"]
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(td)
    with pytest.raises(RuntimeError, match="call reset"):
        chain_env(3).rand_step()


# ------------------------------------------------------------------------------ value iteration


def test_value_iteration_two_states() -> None:
    # gamma = 0.8. The optimal policy goes 0 -> 1 and mixes in 1 (checked below), so
    #   V(0) = 6 + 0.8 V(1),   V(1) = 0.5 * 0.8 V(0) + 0.5 * (2 + 0.8 V(1)),
    # that is 0.28 V(1) = 3.4: V(1) = 85/7, V(0) = 110/7. Then
    #   Q(0, stay) = 1 + 0.8 V(0) = 95/7 < V(0),   Q(1, stay) = 2 + 0.8 V(1) = 82/7 < V(1).
    q = value_iteration(*_two_state_tables(terminal_1=False), gamma=0.8)
    expected = torch.tensor([[95.0, 110.0], [82.0, 85.0]], dtype=torch.float64) / 7
    torch.testing.assert_close(q, expected, atol=1e-8, rtol=0)


def test_value_iteration_does_not_bootstrap_from_terminal_states() -> None:
    # With state 1 terminal, going there is worth its reward 6 alone; staying in 0 is worth
    # 1 + 0.8 * 6 = 5.8; the terminal state's row is 0.
    q = value_iteration(*_two_state_tables(terminal_1=True), gamma=0.8)
    expected = torch.tensor([[5.8, 6.0], [0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(q, expected, atol=1e-8, rtol=0)


def test_value_iteration_errors() -> None:
    tables = _two_state_tables(terminal_1=False)
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\]"):
        value_iteration(*tables, gamma=1.5)
    with pytest.raises(RuntimeError, match="did not converge"):
        value_iteration(*tables, gamma=1.0, max_iter=100)
