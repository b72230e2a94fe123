"""The tabular tasks of thesis section 7.3, as :class:`~pipeline.finite_mdp.FiniteMDPEnv` tables.

- :func:`chain_env`: the N-chain of Osband et al. (deep exploration with bootstrapped DQN),
- :func:`taxi_env`: the maze with flags ("taxi") of Dearden, Friedman and Russell (1998):
  their 6 x 7 grid of 33 free cells (264 states with the flags collected), where thesis
  section 7.3 and issue 5 say 8 x 8 (the thesis gives no layout of its own),
- :func:`frozen_lake_env`: Gymnasium's ``FrozenLake-v1``, converted to tables.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import cast

import torch
from torch import Tensor

from pipeline.finite_mdp import FiniteMDPEnv

__all__ = [
    "CHAIN_LARGE_REWARD",
    "CHAIN_SMALL_REWARD",
    "TAXI_GOAL_REWARDS",
    "TAXI_LAYOUT",
    "chain_env",
    "frozen_lake_env",
    "taxi_env",
    "taxi_state",
]

#: Reward observed in the chain's first state ``s1`` (index 0).
CHAIN_SMALL_REWARD = 1.0 / 1000.0
#: Reward observed in the chain's last state ``sN`` (index N - 1).
CHAIN_LARGE_REWARD = 1.0

#: The maze of Dearden, Friedman and Russell (1998), rows top to bottom: ``S`` start,
#: ``G`` goal, ``F`` flag, ``#`` wall, ``.`` free.
TAXI_LAYOUT = """\
S#F.#.G
.#..#..
.......
##...##
......F
F.....#"""
#: Reward for entering the goal with 0, 1, 2 or 3 flags collected.
TAXI_GOAL_REWARDS = (0.0, 1.0, 3.0, 15.0)
#: Moves of the taxi actions 0..3 (up, right, down, left) as (row, column) steps.
TAXI_MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))


def chain_env(
    length: int = 50, *, max_steps: int | None = None, seed: int | None = None,
    batch_size: int | None = None,
) -> FiniteMDPEnv:
    """The N-chain of Osband et al. (thesis section 7.3), ``length`` = N states.

    States ``s1 .. sN`` are the indices ``0 .. N-1``. Action 0 moves left to ``s_{i-1}`` and
    action 1 right to ``s_{i+1}``, deterministically; moving outward at an end stays there.
    Episodes start in ``s2`` (index 1). The reward of a transition is that of the state it
    arrives in: :data:`CHAIN_SMALL_REWARD` (1/1000) in ``s1``, :data:`CHAIN_LARGE_REWARD` (1)
    in ``sN``, 0 elsewhere; so it is observed on entering or staying in ``s1`` or ``sN``.
    There are no terminal states.

    Args:
        length: N >= 3.
        max_steps: episode length; ``None`` gives Osband et al.'s N + 9.
        seed: seed of the env (the chain is deterministic; kept for a uniform interface).
        batch_size: ``None`` (unbatched) or the number of independent copies.

    Raises:
        ValueError: if ``length`` < 3.
    """
    if length < 3:
        raise ValueError(f"length must be >= 3, got {length}")
    states = torch.arange(length)
    transition = torch.zeros(length, 2, length, dtype=torch.float64)
    transition[states, 0, (states - 1).clamp(min=0)] = 1.0
    transition[states, 1, (states + 1).clamp(max=length - 1)] = 1.0
    arrival_reward = torch.zeros(length, dtype=torch.float64)  # [S], r(s')
    arrival_reward[0] = CHAIN_SMALL_REWARD
    arrival_reward[-1] = CHAIN_LARGE_REWARD
    initial = torch.zeros(length, dtype=torch.float64)
    initial[1] = 1.0
    return FiniteMDPEnv(
        transition,
        arrival_reward.expand(length, 2, length),
        torch.zeros(length, dtype=torch.bool),
        initial,
        max_steps=length + 9 if max_steps is None else max_steps,
        seed=seed,
        batch_size=batch_size,
    )


def _taxi_grid() -> list[str]:
    """The rows of :data:`TAXI_LAYOUT`."""
    return TAXI_LAYOUT.splitlines()


def _taxi_cells(grid: Sequence[str], kind: str) -> list[tuple[int, int]]:
    """The ``(row, col)`` of the cells of ``grid`` whose character is in ``kind``, row-major."""
    return [(r, c) for r, line in enumerate(grid) for c, char in enumerate(line) if char in kind]


def taxi_state(row: int, col: int, flags: tuple[bool, bool, bool]) -> int:
    """The index of a taxi state: ``cell_index * 8 + flag_bits``.

    ``cell_index`` numbers the 33 free cells of :data:`TAXI_LAYOUT` (every cell but walls)
    row by row, left to right; ``flag_bits`` has bit ``i`` set when flag ``i`` is collected,
    the flags ``F`` being numbered in the same row-major order: flag 0 at (0, 2), flag 1 at
    (4, 6), flag 2 at (5, 0).

    Raises:
        ValueError: if ``(row, col)`` is a wall or off the grid, or ``flags`` has not 3 entries.
    """
    cells = _taxi_cells(_taxi_grid(), "SGF.")
    if (row, col) not in cells:
        raise ValueError(f"({row}, {col}) is not a free cell of the taxi maze")
    if len(flags) != 3:
        raise ValueError(f"flags must have 3 entries, got {len(flags)}")
    return cells.index((row, col)) * 8 + sum(1 << i for i, flag in enumerate(flags) if flag)


def _taxi_move(grid: Sequence[str], row: int, col: int, move: int) -> tuple[int, int]:
    """The cell reached from ``(row, col)`` by ``move`` (0..3), staying put at walls and
    grid edges."""
    new_row, new_col = row + TAXI_MOVES[move][0], col + TAXI_MOVES[move][1]
    inside = 0 <= new_row < len(grid) and 0 <= new_col < len(grid[0])
    if not inside or grid[new_row][new_col] == "#":
        return row, col
    return new_row, new_col


def _taxi_outcomes(action: int, slip: float) -> list[tuple[int, float]]:
    """``(move, probability)`` of an action: intended with ``1 - slip``, each perpendicular
    move with ``slip / 2``."""
    outcomes = [(action, 1.0 - slip), ((action + 1) % 4, slip / 2), ((action + 3) % 4, slip / 2)]
    return [(move, prob) for move, prob in outcomes if prob > 0]


def taxi_env(
    *, slip: float = 0.1, max_steps: int | None = None, seed: int | None = None,
    batch_size: int | None = None,
) -> FiniteMDPEnv:
    """The maze ("taxi") of Dearden, Friedman and Russell (1998), thesis section 7.3.

    The grid is :data:`TAXI_LAYOUT`; a state is a free cell and the set of flags collected,
    264 states indexed by :func:`taxi_state`. Actions 0..3 are up, right, down, left. The
    agent moves in the intended direction with probability ``1 - slip`` and in each
    perpendicular direction with ``slip / 2``; a move into a wall or off the grid leaves it
    in place. Entering a flag's cell collects the flag. Entering the goal ends the episode
    (its 8 states are terminal) with reward :data:`TAXI_GOAL_REWARDS` ``[flags collected]``
    (0, 1, 3 or 15); every other reward is 0. Episodes start at ``S`` with no flag.

    Args:
        slip: probability of slipping sideways, in ``[0, 1]``.
        max_steps: steps after which an episode is truncated; ``None`` for no limit.
        seed: seed of the env.
        batch_size: ``None`` (unbatched) or the number of independent copies.

    Raises:
        ValueError: if ``slip`` is outside ``[0, 1]``.
    """
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be in [0, 1], got {slip}")
    grid = _taxi_grid()
    cells = _taxi_cells(grid, "SGF.")
    flags = _taxi_cells(grid, "F")
    (goal,) = _taxi_cells(grid, "G")
    (start,) = _taxi_cells(grid, "S")
    num_states = len(cells) * 8
    transition = torch.zeros(num_states, 4, num_states, dtype=torch.float64)
    reward = torch.zeros_like(transition)
    terminal = torch.zeros(num_states, dtype=torch.bool)
    for cell_index, (row, col) in enumerate(cells):
        for bits in range(8):
            state = cell_index * 8 + bits
            if (row, col) == goal:  # absorbing; never stepped from in an episode
                terminal[state] = True
                transition[state, :, state] = 1.0
                continue
            for action in range(4):
                for move, prob in _taxi_outcomes(action, slip):
                    cell = _taxi_move(grid, row, col, move)
                    new_bits = bits | (1 << flags.index(cell) if cell in flags else 0)
                    next_state = cells.index(cell) * 8 + new_bits
                    transition[state, action, next_state] += prob
                    if cell == goal:
                        reward[state, action, next_state] = TAXI_GOAL_REWARDS[new_bits.bit_count()]
    initial = torch.zeros(num_states, dtype=torch.float64)
    initial[taxi_state(*start, (False, False, False))] = 1.0
    return FiniteMDPEnv(transition, reward, terminal, initial, max_steps=max_steps, seed=seed,
                        batch_size=batch_size)


def _tables_from_toy_text(
    p: Mapping[int, Mapping[int, Sequence[tuple[float, int, float, bool]]]],
    num_states: int,
    num_actions: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Tables ``(transition, reward, terminal)`` (``[S, A, S]``, ``[S, A, S]``, ``[S]``) of a
    Gymnasium toy-text model ``p[s][a] = [(prob, next_state, reward, terminated), ...]``.

    Probabilities of repeated next states add up; a next state is terminal when the
    transitions into it are flagged ``terminated``. Zero-probability entries are ignored.

    Raises:
        ValueError: if entries into the same next state disagree on the reward (for one
            ``(s, a)``) or on ``terminated``, which tables cannot represent.
    """
    transition = torch.zeros(num_states, num_actions, num_states, dtype=torch.float64)
    reward = torch.zeros_like(transition)
    terminated_into: dict[int, bool] = {}
    for s in range(num_states):
        for a in range(num_actions):
            for prob, s_next, r, terminated in p[s][a]:
                if prob == 0:
                    continue
                if transition[s, a, s_next] > 0 and reward[s, a, s_next] != r:
                    raise ValueError(f"p[{s}][{a}] gives two rewards for next state {s_next}")
                if terminated_into.setdefault(s_next, bool(terminated)) != bool(terminated):
                    raise ValueError(f"transitions into state {s_next} disagree on terminated")
                transition[s, a, s_next] += prob
                reward[s, a, s_next] = r
    terminal = torch.zeros(num_states, dtype=torch.bool)
    for s_next, terminated in terminated_into.items():
        terminal[s_next] = terminated
    return transition, reward, terminal


def frozen_lake_env(
    *,
    map_name: str = "8x8",
    slippery: bool = True,
    max_steps: int | None = 200,
    seed: int | None = None,
    batch_size: int | None = None,
) -> FiniteMDPEnv:
    """Gymnasium's ``FrozenLake-v1`` as tables (its model ``P`` and initial distribution).

    Holes and the goal are terminal; the reward is 1 on entering the goal and 0 otherwise
    (Gymnasium's default reward schedule). Actions are Gymnasium's: 0..3 = left, down,
    right, up.

    Args:
        map_name: one of Gymnasium's maps, ``"4x4"`` or ``"8x8"``.
        slippery: Gymnasium's ``is_slippery``.
        max_steps: steps after which an episode is truncated (200, Gymnasium's limit for
            ``"8x8"``); ``None`` for no limit.
        seed: seed of the env.
        batch_size: ``None`` (unbatched) or the number of independent copies.

    Raises:
        ValueError: if ``map_name`` is not one of Gymnasium's maps.
    """
    import gymnasium  # imported here: only this factory needs it
    from gymnasium.envs.toy_text.frozen_lake import MAPS, FrozenLakeEnv

    if map_name not in MAPS:
        raise ValueError(f"map_name must be one of {sorted(MAPS)}, got {map_name!r}")
    gym_env = gymnasium.make("FrozenLake-v1", map_name=map_name, is_slippery=slippery)
    try:
        lake = cast(FrozenLakeEnv, gym_env.unwrapped)
        tables = _tables_from_toy_text(lake.P, len(lake.P), len(lake.P[0]))  # p[s][a]
        initial = torch.as_tensor(lake.initial_state_distrib, dtype=torch.float64)
    finally:
        gym_env.close()
    return FiniteMDPEnv(*tables, initial, max_steps=max_steps, seed=seed,
                        batch_size=batch_size)
