"""Tabular Q-learning agents of thesis section 7.3: QL, OIQL, BQL and OQL (Table D.1).

Every agent keeps ``tables [R, M, S, A]`` (float64): ``R`` independent runs learned in
lockstep (one per seed of an experiment; each run sees only its own transitions, so ``R = 1``
is the single agent), ``M`` tables of ``S`` states and ``A`` actions. One call of ``update``
or ``act`` takes one transition or state per run (tensors of shape ``[R]``).

- **QL** (Watkins and Dayan): ``M = 1``,
  ``Q <- (1 - alpha) Q + alpha (r + gamma max_a' Q(s', a'))``, tables drawn from ``N(0, 2^2)``.
- **OIQL**: QL with every entry initialised to ``R_max`` (15 in Taxi, 1 in Chain and Frozen
  Lake).
- **BQL** (Definition 13, the tabular bootstrapped DQN of Osband et al.; the printed update
  repeats OQL's, here each table has its own target): ``M = 10`` tables from ``N(0, 2^2)``,
  table ``m`` updated towards ``r + gamma max_a' Q_m(s', a')``; a table drawn per episode
  acts greedily.
- **OQL** (Definition 14, explicit exploration): table 0 is the exploration head ``Q_E``
  (initialised to 0), tables ``1..M-1`` the ordinary heads ``Q~_k`` (from ``N(0, 2^2)``).
  The ordinary heads all move towards the unbiased ensemble target
  ``r + gamma mean_k max_a' Q~_k(s', a')`` (eq. 7.9), ``Q_E`` towards
  :func:`modules.odqn.exploration_target` (eq. 7.11, no extrinsic reward) with a fixed
  ``eta`` (10, the thesis's for OQL: section 7.3, text line 1952). Per episode an ordinary head
  ``k`` is drawn and the optimistic policy ``argmax_a Q~_k(s, a) + Q_E(s, a)`` acts (the
  thesis's OQL always acts optimistically).
  Because the ordinary heads share their target, the ``n``-th central moment of an updated
  cell across them is multiplied by exactly ``(1 - alpha)^n`` (Theorem 9, eq. 7.12).
  ``ordinary_target="own"`` (an ablation) moves each ordinary head towards its own
  ``r + gamma max_a' Q~_k(s', a')`` instead, the form of the deep loss (eq. 7.13); Theorem 9
  then no longer holds. ``q_e_init`` (an ablation) starts every entry of ``Q_E`` at that
  value instead of 0.
- **Implicit OQL** (Definition 6, the form of section 7.2.2; an ablation, the experiments of
  Definition 14 use the explicit one to evaluate unbiased values): ``M = 10`` tables from
  ``N(0, 2^2)``, all moved towards the one OBE target
  :func:`modules.odqn.optimistic_target` ``r + (1/eta) log mean_j exp(eta gamma max_a'
  Q_j(s', a'))`` (eq. 7.4; the printed exponent lacks ``eta``); a table drawn per episode
  acts greedily, and the vote in evaluation is over all tables, each optimistic. Its tables
  share their target, so Theorem 9 holds for them too.

Behaviour is epsilon-greedy (``epsilon = 0.01``), step size ``alpha = 0.15`` (Table D.1);
ties between actions are broken uniformly at random. ``greedy_action`` (evaluation) takes
the majority vote of the ordinary heads (plain argmax for ``M = 1``). A ``terminated``
transition's target does not bootstrap. All randomness comes from the agent's two
``torch.Generator``: ``generator`` for learning and acting, ``eval_generator`` for the ties of
``greedy_action``, so a seed fixes every run and evaluating, however often, never changes
what the agent learns.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor

from modules.odqn import exploration_target, optimistic_target

__all__ = [
    "OQL_ETA",
    "ImplicitOptimisticQLearning",
    "OptimisticQLearning",
    "QLearning",
    "TabularAgent",
    "bootstrapped_q_learning",
    "implicit_optimistic_q_learning",
    "majority_vote",
    "optimistic_init_q_learning",
    "optimistic_q_learning",
    "q_learning",
]

INIT_STD = 2.0  # N(0, 2^2) initial tables (Table D.1)
OQL_ETA = 10.0  # OQL's optimism temperature (section 7.3; results/oql_eta_sweep.csv: 0.3 to 100)
EVAL_GENERATOR_OFFSET = 1_000_003  # the evaluation ties' seed, from the agent's seed


class TabularAgent(ABC):
    """Shared machinery: tables, epsilon-greedy acting with random tie-breaking, updates.

    Subclasses define :meth:`targets` (one target per table) and :meth:`behaviour_values`.
    The tables from ``first_head`` on are the ordinary heads: one of them, drawn at the start
    of each episode (``head [R]``), acts, and all of them vote in :meth:`greedy_action`, whose
    ties ``eval_generator`` draws (seeded with ``generator.initial_seed() +
    EVAL_GENERATOR_OFFSET``). ``head_draw="run"`` draws each run's acting head once, at
    construction, and keeps it (an ablation of the per-episode draw of Algorithm 3).
    """

    first_head: int = 0

    def __init__(self, tables: Tensor, *, lr: float = 0.15, gamma: float = 0.99,
                 epsilon: float = 0.01, head_draw: str = "episode",
                 generator: torch.Generator) -> None:
        if tables.dim() != 4:
            raise ValueError(f"tables must be [runs, tables, states, actions], got "
                             f"{tuple(tables.shape)}")
        if not 0 < lr <= 1:
            raise ValueError(f"lr must be in (0, 1], got {lr}")
        if not 0 <= gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        if not 0 <= epsilon <= 1:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if head_draw not in ("episode", "run"):
            raise ValueError(f"head_draw must be 'episode' or 'run', got {head_draw!r}")
        self.tables = tables.to(torch.float64)  # [R, M, S, A]
        self.lr, self.gamma, self.epsilon = lr, gamma, epsilon
        self.generator = generator
        self.eval_generator = torch.Generator().manual_seed(generator.initial_seed()
                                                            + EVAL_GENERATOR_OFFSET)
        self._runs = torch.arange(self.num_runs)
        if self.tables.shape[1] <= self.first_head:
            raise ValueError(f"{type(self).__name__} needs more than {self.first_head} tables, "
                             f"got {self.tables.shape[1]}")
        self.head = torch.full((self.num_runs,), self.first_head)  # [R] acting head
        self.head_draw = head_draw
        self._draw_heads(None)

    @property
    def num_runs(self) -> int:
        return self.tables.shape[0]

    @property
    def num_states(self) -> int:
        return self.tables.shape[-2]

    @property
    def num_actions(self) -> int:
        return self.tables.shape[-1]

    @staticmethod
    def _check_index(name: str, value: Tensor, size: int) -> None:
        """Raises ValueError unless ``value`` holds integers in ``[0, size)`` (a negative index
        would silently wrap around to another cell)."""
        if value.dtype.is_floating_point or value.dtype == torch.bool:
            raise ValueError(f"{name} must be integers, got {value.dtype}")
        if value.numel():
            low, high = torch.aminmax(value)  # one pass: this runs on every step
            if int(low) < 0 or int(high) >= size:
                raise ValueError(f"{name} must be in [0, {size}), got {value.tolist()}")

    def begin_episode(self, runs: Tensor | None = None) -> None:
        """Draw the acting head of the runs whose episode starts (bool ``[R]``; all if None);
        with ``head_draw="run"`` the heads drawn at construction are kept."""
        if self.head_draw == "episode":
            self._draw_heads(runs)

    def _draw_heads(self, runs: Tensor | None) -> None:
        drawn = self.first_head + torch.randint(self.tables.shape[1] - self.first_head,
                                                (self.num_runs,), generator=self.generator)
        self.head = drawn if runs is None else torch.where(runs, drawn, self.head)

    @abstractmethod
    def behaviour_values(self, state: Tensor) -> Tensor:
        """``[R, A]`` values the behaviour policy is greedy in, at ``state [R]``."""

    @abstractmethod
    def targets(self, reward: Tensor, next_q: Tensor, discount: Tensor) -> Tensor:
        """``[R, M]`` targets from ``reward [R]``, ``next_q [R, M, A]`` and ``discount [R]``
        (``gamma``, or 0 where the transition terminated)."""

    def act(self, state: Tensor) -> Tensor:
        """Epsilon-greedy actions ``[R]`` (int64) of the behaviour policy at ``state [R]``."""
        self._check_index("state", state, self.num_states)
        greedy = _argmax_random_ties(self.behaviour_values(state), self.generator)
        explore = torch.rand(self.num_runs, generator=self.generator) < self.epsilon
        uniform = torch.randint(self.num_actions, (self.num_runs,), generator=self.generator)
        return torch.where(explore, uniform, greedy)

    def greedy_action(self, state: Tensor) -> Tensor:
        """The evaluation policy's actions ``[R]``: majority vote of the voting tables, ties
        drawn from ``eval_generator`` (the learning draws are left alone)."""
        self._check_index("state", state, self.num_states)
        q = self.tables[self._runs, self.first_head:, state]  # [R, M', A]
        return majority_vote(q, self.eval_generator)

    def update(self, state: Tensor, action: Tensor, reward: Tensor, next_state: Tensor,
               terminated: Tensor) -> None:
        """One step ``Q <- (1 - alpha) Q + alpha target`` of every table at ``(s, a)`` per run.

        Args: ``[R]`` each; states and actions int64, ``terminated`` bool.
        """
        for name, value in (("state", state), ("action", action), ("reward", reward),
                            ("next_state", next_state), ("terminated", terminated)):
            if value.shape != (self.num_runs,):
                raise ValueError(f"{name} must have shape [{self.num_runs}] (one per run), "
                                 f"got {tuple(value.shape)}")
        self._check_index("state", state, self.num_states)
        self._check_index("next_state", next_state, self.num_states)
        self._check_index("action", action, self.num_actions)
        next_q = self.tables[self._runs, :, next_state]  # [R, M, A]
        discount = self.gamma * (~terminated.bool()).to(torch.float64)  # [R]
        target = self.targets(reward.to(torch.float64), next_q, discount)  # [R, M]
        cell = self.tables[self._runs, :, state, action]  # [R, M]
        self.tables[self._runs, :, state, action] = (1 - self.lr) * cell + self.lr * target


class QLearning(TabularAgent):
    """Q-learning on each of ``M`` tables with its own target; ``M > 1`` is BQL (a table per
    episode acts greedily), ``M = 1`` QL or OIQL."""

    def behaviour_values(self, state: Tensor) -> Tensor:
        return self.tables[self._runs, self.head, state]  # [R, A]

    def targets(self, reward: Tensor, next_q: Tensor, discount: Tensor) -> Tensor:
        return reward.unsqueeze(-1) + discount.unsqueeze(-1) * next_q.amax(-1)  # [R, M]


class ImplicitOptimisticQLearning(QLearning):
    """Implicit OQL (Definition 6): every table moves towards the one OBE target (eq. 7.4)."""

    def __init__(self, tables: Tensor, *, eta: float = OQL_ETA, **kwargs) -> None:
        super().__init__(tables, **kwargs)
        self.eta = eta

    def targets(self, reward: Tensor, next_q: Tensor, discount: Tensor) -> Tensor:
        target = optimistic_target(reward, next_q.amax(-1), discount, self.eta)  # [R]
        return target.unsqueeze(-1).expand(-1, next_q.shape[1])  # [R, M]


class OptimisticQLearning(TabularAgent):
    """OQL (Definition 14): table 0 is ``Q_E``, tables ``1..M-1`` the ordinary heads."""

    first_head = 1

    def __init__(self, tables: Tensor, *, eta: float = OQL_ETA,
                 ordinary_target: str = "shared", **kwargs) -> None:
        super().__init__(tables, **kwargs)
        if ordinary_target not in ("shared", "own"):
            raise ValueError(f"ordinary_target must be 'shared' or 'own', got "
                             f"{ordinary_target!r}")
        self.eta, self.ordinary_target = eta, ordinary_target

    def behaviour_values(self, state: Tensor) -> Tensor:
        q = self.tables[self._runs, :, state]  # [R, M, A]
        return q[self._runs, self.head] + q[:, 0]  # [R, A] Q~_k + Q_E

    def targets(self, reward: Tensor, next_q: Tensor, discount: Tensor) -> Tensor:
        ordinary, exploration = next_q[:, 1:], next_q[:, 0]  # [R, M-1, A], [R, A]
        bonus = exploration_target(ordinary, exploration, discount, self.eta)  # [R]
        if self.ordinary_target == "own":
            own = reward.unsqueeze(-1) + discount.unsqueeze(-1) * ordinary.amax(-1)  # [R, M-1]
            return torch.cat([bonus.unsqueeze(-1), own], dim=-1)
        unbiased = reward + discount * ordinary.amax(-1).mean(-1)  # [R] eq. 7.9
        return torch.cat([bonus.unsqueeze(-1),
                          unbiased.unsqueeze(-1).expand(-1, ordinary.shape[1])], dim=-1)


def q_learning(num_states: int, num_actions: int, *, runs: int = 1, seed: int = 0,
               **kwargs) -> QLearning:
    """QL: one table from ``N(0, 2^2)``."""
    generator = torch.Generator().manual_seed(seed)
    return QLearning(_normal_tables(runs, 1, num_states, num_actions, generator),
                     generator=generator, **kwargs)


def optimistic_init_q_learning(num_states: int, num_actions: int, *, init_value: float,
                               runs: int = 1, seed: int = 0, **kwargs) -> QLearning:
    """OIQL: one table with every entry ``init_value`` (the task's ``R_max``)."""
    generator = torch.Generator().manual_seed(seed)
    tables = torch.full((runs, 1, num_states, num_actions), float(init_value),
                        dtype=torch.float64)
    return QLearning(tables, generator=generator, **kwargs)


def bootstrapped_q_learning(num_states: int, num_actions: int, *, num_tables: int = 10,
                            runs: int = 1, seed: int = 0, **kwargs) -> QLearning:
    """BQL: ``num_tables`` tables from ``N(0, 2^2)``, each on its own target."""
    generator = torch.Generator().manual_seed(seed)
    return QLearning(_normal_tables(runs, num_tables, num_states, num_actions, generator),
                     generator=generator, **kwargs)


def optimistic_q_learning(num_states: int, num_actions: int, *, num_tables: int = 10,
                          eta: float = OQL_ETA, ordinary_target: str = "shared",
                          q_e_init: float = 0.0, runs: int = 1, seed: int = 0,
                          **kwargs) -> OptimisticQLearning:
    """OQL: ``Q_E`` (table 0) at ``q_e_init`` (the thesis's 0) and ``num_tables - 1`` ordinary
    heads from ``N(0, 2^2)``."""
    generator = torch.Generator().manual_seed(seed)
    tables = _normal_tables(runs, num_tables, num_states, num_actions, generator)
    tables[:, 0] = float(q_e_init)
    return OptimisticQLearning(tables, eta=eta, ordinary_target=ordinary_target,
                               generator=generator, **kwargs)


def implicit_optimistic_q_learning(num_states: int, num_actions: int, *,
                                   num_tables: int = 10, eta: float = OQL_ETA, runs: int = 1,
                                   seed: int = 0, **kwargs) -> ImplicitOptimisticQLearning:
    """Implicit OQL: ``num_tables`` tables from ``N(0, 2^2)`` on the shared OBE target."""
    generator = torch.Generator().manual_seed(seed)
    return ImplicitOptimisticQLearning(
        _normal_tables(runs, num_tables, num_states, num_actions, generator), eta=eta,
        generator=generator, **kwargs)


def majority_vote(q: Tensor, generator: torch.Generator) -> Tensor:
    """The action most heads rate best: ``q [R, M, A]`` -> ``[R]`` (ties at random)."""
    best = _argmax_random_ties(q, generator)  # [R, M]
    votes = torch.nn.functional.one_hot(best, q.shape[-1]).sum(-2)  # [R, A]
    return _argmax_random_ties(votes.to(torch.float64), generator)


def _argmax_random_ties(values: Tensor, generator: torch.Generator) -> Tensor:
    """Argmax over the last axis, drawn uniformly among equal maxima: ``[..., A] -> [...]``."""
    is_best = values == values.amax(-1, keepdim=True)  # [..., A]
    flat = is_best.reshape(-1, values.shape[-1]).to(torch.float64)
    return torch.multinomial(flat, 1, generator=generator).reshape(values.shape[:-1])


def _normal_tables(runs: int, num_tables: int, num_states: int, num_actions: int,
                   generator: torch.Generator) -> Tensor:
    if min(runs, num_tables, num_states, num_actions) < 1:
        raise ValueError(f"runs, tables, states and actions must be >= 1, got "
                         f"{(runs, num_tables, num_states, num_actions)}")
    return INIT_STD * torch.randn(runs, num_tables, num_states, num_actions,
                                  generator=generator, dtype=torch.float64)
