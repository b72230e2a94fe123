"""Tabular environments for the optimistic Q-learning experiments (thesis section 7.3).

A finite MDP is given by tables over ``S`` states and ``A`` actions: transition probabilities
``P[s, a, s']``, rewards ``R[s, a, s']`` of the transition ``s, a -> s'``, a terminal flag per
state and an initial-state distribution. :class:`FiniteMDPEnv` samples such an MDP as a
TorchRL env (unbatched, or a batch of independent copies, e.g. one per seed of a tabular
experiment) whose observation is the state index, and :func:`value_iteration` solves the
discounted MDP exactly, so that learned Q-functions can be compared with the optimum.

Factories for the thesis' tasks:

- :func:`chain_env`: the N-chain of Osband et al. (deep exploration with bootstrapped DQN),
- :func:`taxi_env`: the maze with flags ("taxi") of Dearden, Friedman and Russell (1998):
  their 6 x 7 grid of 33 free cells (264 states with the flags collected), where thesis
  section 7.3 and issue 5 say 8 x 8 (the thesis gives no layout of its own),
- :func:`frozen_lake_env`: Gymnasium's ``FrozenLake-v1``, converted to tables.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = [
    "CHAIN_LARGE_REWARD",
    "CHAIN_SMALL_REWARD",
    "TAXI_GOAL_REWARDS",
    "TAXI_LAYOUT",
    "FiniteMDPEnv",
    "chain_env",
    "frozen_lake_env",
    "taxi_env",
    "taxi_state",
    "value_iteration",
]

#: Tolerance on the sums of probability vectors.
PROBABILITY_TOLERANCE = 1e-6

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


class FiniteMDPEnv(EnvBase):
    """A finite MDP given by tables, as a TorchRL env, unbatched or a batch of copies.

    Keys: ``"observation"`` is the current state index (int64 ``[*B]``), ``"action"`` an action
    index (int64 ``[*B]``), ``"reward"`` the reward ``R[s, a, s']`` of the step (float32
    ``[*B, 1]``), ``"done"``, ``"terminated"`` and ``"truncated"`` bool ``[*B, 1]``, where
    ``B`` is ``[]`` (unbatched) or ``[batch_size]`` independent copies stepped in one call
    (each with its own state, step count and episodes; a reset with ``"_reset"`` restarts only
    the copies it marks, as TorchRL's ``step_and_maybe_reset`` and ``rollout`` do). Entering a
    terminal state ends the episode with ``terminated``; otherwise, after ``max_steps`` steps
    the episode ends with ``truncated`` (never both: ``truncated`` marks a time limit cutting
    a non-terminal state, where a learner should still bootstrap).

    The env is stateful: the current states and the numbers of steps since the last reset are
    attributes, restarted by ``reset``; ``step`` reads only ``"action"`` from its input.
    Stepping a copy whose episode has ended (or before the first reset) raises
    ``RuntimeError``. Initial and next states are drawn from a ``torch.Generator`` owned by
    the env, seeded by ``set_seed`` (or ``seed``), so a seed and an action sequence fix the
    trajectories.

    Args:
        transition: ``[S, A, S]`` probabilities ``P[s, a, s']``, each row summing to 1.
        reward: ``[S, A, S]`` rewards ``R[s, a, s']`` of the transition ``s, a -> s'``.
        terminal: bool ``[S]``; entering such a state ends the episode.
        initial: ``[S]`` initial-state distribution, with no mass on terminal states.
        max_steps: steps after which an episode is truncated; ``None`` for no limit.
        seed: seed of the env's generator; ``None`` seeds it non-deterministically.
        batch_size: ``None`` for an unbatched env, ``R`` for ``R`` independent copies.

    Raises:
        ValueError: if a table has the wrong shape, dtype or values, ``max_steps`` < 1 or
            ``batch_size`` < 1.
    """

    def __init__(
        self,
        transition: Tensor,
        reward: Tensor,
        terminal: Tensor,
        initial: Tensor,
        *,
        max_steps: int | None = None,
        seed: int | None = None,
        batch_size: int | None = None,
    ) -> None:
        if batch_size is not None and not (isinstance(batch_size, int) and batch_size >= 1):
            raise ValueError(f"batch_size must be None or an int >= 1, got {batch_size!r}")
        shape = torch.Size([]) if batch_size is None else torch.Size([batch_size])
        super().__init__(device="cpu", batch_size=shape)
        self._transition, self._reward, self._terminal = _validate_tables(
            transition, reward, terminal
        )
        self._initial = _validate_initial(initial, self._terminal)
        self._transition_cdf = _cumulative(self._transition)  # [S, A, S]
        self._initial_cdf = _cumulative(self._initial)  # [S]
        if max_steps is not None and not (isinstance(max_steps, int) and max_steps >= 1):
            raise ValueError(f"max_steps must be None or an int >= 1, got {max_steps!r}")
        self.max_steps = max_steps
        self._generator = torch.Generator()
        self._state = torch.zeros(shape, dtype=torch.int64)  # [*B]
        self._steps = torch.zeros(shape, dtype=torch.int64)  # [*B]
        self._episode_over = torch.ones(shape, dtype=torch.bool)  # [*B]
        self._make_specs()
        self.set_seed(seed)

    @property
    def num_states(self) -> int:
        """The number of states ``S``."""
        return self._transition.shape[0]

    @property
    def num_actions(self) -> int:
        """The number of actions ``A``."""
        return self._transition.shape[1]

    @property
    def transition(self) -> Tensor:
        """A copy of the probabilities ``P[s, a, s']``, float64 ``[S, A, S]``."""
        return self._transition.clone()

    @property
    def reward(self) -> Tensor:
        """A copy of the rewards ``R[s, a, s']``, float64 ``[S, A, S]``."""
        return self._reward.clone()

    @property
    def terminal(self) -> Tensor:
        """A copy of the terminal flags, bool ``[S]``."""
        return self._terminal.clone()

    @property
    def initial(self) -> Tensor:
        """A copy of the initial-state distribution, float64 ``[S]``."""
        return self._initial.clone()

    def _make_specs(self) -> None:
        shape = self.batch_size
        self.observation_spec = Composite(
            observation=Categorical(n=self.num_states, shape=shape, dtype=torch.int64),
            shape=shape,
        )
        self.action_spec = Categorical(n=self.num_actions, shape=shape)
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=torch.float32)
        self.done_spec = Composite(
            {
                key: Categorical(2, shape=(*shape, 1), dtype=torch.bool)
                for key in ("done", "terminated", "truncated")
            },
            shape=shape,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(seed)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        restart = torch.ones(self.batch_size, dtype=torch.bool)  # [*B]
        if tensordict is not None and "_reset" in tensordict.keys():
            restart = tensordict.get("_reset").reshape(self.batch_size)
        count = int(restart.sum())
        if count:
            drawn = self._draw(self._initial_cdf.expand(count, -1))
            self._state = self._state.masked_scatter(restart, drawn)
            self._steps = self._steps.masked_fill(restart, 0)
            self._episode_over = self._episode_over & ~restart
        no_end = torch.zeros(self.batch_size, dtype=torch.bool)
        return self._output(terminated=no_end, truncated=no_end)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._episode_over.any():
            raise RuntimeError("the episode has ended (or never started); call reset() first")
        action = tensordict.get("action").reshape(self.batch_size).long()  # [*B]
        if ((action < 0) | (action >= self.num_actions)).any():
            raise ValueError(f"action must be in [0, {self.num_actions}), got "
                             f"{action.tolist()}")
        state = self._state
        rows = self._transition_cdf[state.reshape(-1), action.reshape(-1)]  # [N, S]
        self._state = self._draw(rows).reshape(self.batch_size)
        self._steps = self._steps + 1
        terminated = self._terminal[self._state]  # [*B]
        truncated = ~terminated
        if self.max_steps is None:
            truncated = torch.zeros_like(terminated)
        else:
            truncated = truncated & (self._steps >= self.max_steps)
        self._episode_over = terminated | truncated
        out = self._output(terminated=terminated, truncated=truncated)
        reward = self._reward[state, action, self._state]  # [*B]
        out.set("reward", reward.to(torch.float32).unsqueeze(-1))
        return out

    def _draw(self, cdf: Tensor) -> Tensor:
        """One state per row of the cumulative distributions ``cdf [N, S]``: ``[N]`` int64.

        Inverse-CDF sampling (``torch.multinomial`` costs ~10x more per call on small rows);
        ``right=True`` never returns a state of probability 0.
        """
        uniform = torch.rand(cdf.shape[0], 1, generator=self._generator, dtype=torch.float64)
        return torch.searchsorted(cdf.contiguous(), uniform, right=True).squeeze(-1)

    def _output(self, *, terminated: Tensor, truncated: Tensor) -> TensorDictBase:
        """The current states (int64 ``[*B]``) and the done flags (bool ``[*B, 1]``)."""
        return TensorDict(
            {
                "observation": self._state.clone(),
                "done": (terminated | truncated).unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1),
            },
            batch_size=self.batch_size,
        )


def value_iteration(
    transition: Tensor,
    reward: Tensor,
    terminal: Tensor,
    gamma: float,
    tol: float = 1e-10,
    max_iter: int = 100000,
) -> Tensor:
    r"""The optimal Q-function of the discounted MDP, by value iteration.

    Iterates :math:`Q(s, a) = \sum_{s'} P(s' \mid s, a)\,\big(R(s, a, s') + \gamma\,
    [s' \text{ not terminal}]\,\max_{a'} Q(s', a')\big)` until successive iterates differ by
    at most ``tol`` (in max norm). A terminal next state has value 0 (no bootstrapping), and
    the rows of terminal states are 0, as no action is taken there.

    Args:
        transition: ``[S, A, S]`` probabilities ``P[s, a, s']``.
        reward: ``[S, A, S]`` rewards ``R[s, a, s']``.
        terminal: bool ``[S]``.
        gamma: discount factor in ``[0, 1]``.
        tol: stopping threshold on the change between iterates.
        max_iter: the most iterations to run.

    Returns:
        ``q``, float64 ``[S, A]``.

    Raises:
        ValueError: on bad tables, ``gamma`` outside ``[0, 1]``, ``tol`` <= 0 or
            ``max_iter`` < 1.
        RuntimeError: if the iterates have not converged after ``max_iter`` iterations
            (possible with ``gamma = 1``).
    """
    transition, reward, terminal = _validate_tables(transition, reward, terminal)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    expected_reward = (transition * reward).sum(-1)  # [S, A]
    alive = (~terminal).to(torch.float64)  # [S]
    q = torch.zeros_like(expected_reward)  # [S, A]
    for _ in range(max_iter):
        value = q.max(dim=1).values * alive  # [S]
        new_q = expected_reward + gamma * transition @ value  # [S, A]
        new_q[terminal] = 0.0
        if (new_q - q).abs().max() <= tol:
            return new_q
        q = new_q
    raise RuntimeError(f"value iteration did not converge to tol={tol} in {max_iter} iterations")


def _validate_tables(
    transition: Tensor, reward: Tensor, terminal: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """``transition`` and ``reward`` as float64 ``[S, A, S]`` and ``terminal`` as bool ``[S]``
    (copies), after checking shapes and values; raises ``ValueError`` naming the problem."""
    transition = torch.as_tensor(transition).to(torch.float64, copy=True)
    reward = torch.as_tensor(reward).to(torch.float64, copy=True)
    terminal = torch.as_tensor(terminal).clone()
    shape = tuple(transition.shape)
    if len(shape) != 3 or shape[0] != shape[2] or 0 in shape:
        raise ValueError(f"transition must have shape [S, A, S] with S, A >= 1, got {shape}")
    if tuple(reward.shape) != shape:
        raise ValueError(
            f"reward must have the shape of transition, {shape}, got {tuple(reward.shape)}"
        )
    if tuple(terminal.shape) != shape[:1] or terminal.dtype != torch.bool:
        raise ValueError(
            f"terminal must be a bool tensor of shape ({shape[0]},), got "
            f"{terminal.dtype} of shape {tuple(terminal.shape)}"
        )
    for name, table in (("transition", transition), ("reward", reward)):
        bad = (~torch.isfinite(table)).nonzero()
        if len(bad):
            s, a, s_next = bad[0].tolist()
            raise ValueError(f"{name}[{s}, {a}, {s_next}] is not finite")
    negative = (transition < 0).nonzero()
    if len(negative):
        s, a, s_next = negative[0].tolist()
        raise ValueError(
            f"transition[{s}, {a}, {s_next}] = {transition[s, a, s_next].item()} is a "
            "negative probability"
        )
    sums = transition.sum(-1)  # [S, A]
    wrong = ((sums - 1.0).abs() > PROBABILITY_TOLERANCE).nonzero()
    if len(wrong):
        s, a = wrong[0].tolist()
        raise ValueError(
            f"transition[{s}, {a}] (state {s}, action {a}) sums to {sums[s, a].item()}, not 1"
        )
    return transition, reward, terminal


def _cumulative(probabilities: Tensor) -> Tensor:
    """Cumulative sums over the last axis, scaled so that each row ends at exactly 1."""
    cdf = probabilities.cumsum(-1)
    return cdf / cdf[..., -1:]


def _validate_initial(initial: Tensor, terminal: Tensor) -> Tensor:
    """``initial`` as a float64 ``[S]`` copy, after checking that it is a probability vector
    over the ``S`` states of ``terminal`` with no mass on terminal states."""
    initial = torch.as_tensor(initial).to(torch.float64, copy=True)
    if tuple(initial.shape) != tuple(terminal.shape):
        raise ValueError(
            f"initial must have shape ({terminal.shape[0]},), got {tuple(initial.shape)}"
        )
    if not torch.isfinite(initial).all() or (initial < 0).any():
        raise ValueError(f"initial must be finite and non-negative, got {initial.tolist()}")
    if abs(initial.sum().item() - 1.0) > PROBABILITY_TOLERANCE:
        raise ValueError(f"initial sums to {initial.sum().item()}, not 1")
    on_terminal = ((initial > 0) & terminal).nonzero()
    if len(on_terminal):
        raise ValueError(
            f"initial puts mass on the terminal state(s) {on_terminal.flatten().tolist()}"
        )
    return initial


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
    from gymnasium.envs.toy_text.frozen_lake import MAPS

    if map_name not in MAPS:
        raise ValueError(f"map_name must be one of {sorted(MAPS)}, got {map_name!r}")
    gym_env = gymnasium.make("FrozenLake-v1", map_name=map_name, is_slippery=slippery)
    try:
        lake = gym_env.unwrapped
        tables = _tables_from_toy_text(lake.P, lake.observation_space.n, lake.action_space.n)
        initial = torch.as_tensor(lake.initial_state_distrib, dtype=torch.float64)
    finally:
        gym_env.close()
    return FiniteMDPEnv(*tables, initial, max_steps=max_steps, seed=seed,
                        batch_size=batch_size)
