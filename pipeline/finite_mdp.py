"""Finite MDPs as TorchRL environments, for the optimistic Q-learning experiments (thesis 7.3).

A finite MDP is given by tables over ``S`` states and ``A`` actions: transition probabilities
``P[s, a, s']``, rewards ``R[s, a, s']`` of the transition ``s, a -> s'``, a terminal flag per
state and an initial-state distribution. :class:`FiniteMDPEnv` samples such an MDP as a
TorchRL env (unbatched, or a batch of independent copies, e.g. one per seed of a tabular
experiment) whose observation is the state index, and :func:`value_iteration` solves the
discounted MDP exactly, so that learned Q-functions can be compared with the optimum. The
thesis's tasks (chain, Taxi maze, Frozen Lake) are built from tables in
:mod:`pipeline.tabular_tasks`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from pipeline.envs import episode_end_spec, seed_generator

__all__ = ["FiniteMDPEnv", "value_iteration"]

#: Tolerance on the sums of probability vectors.
PROBABILITY_TOLERANCE = 1e-6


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
        self.done_spec = episode_end_spec(tuple(shape))

    def _set_seed(self, seed: int | None) -> None:
        seed_generator(self._generator, seed)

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
