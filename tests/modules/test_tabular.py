"""Tabular agents of modules/tabular.py: exact updates, Theorem 9, acting, voting, errors."""

from __future__ import annotations

import math

import pytest
import torch

from modules.tabular import (
    ImplicitOptimisticQLearning,
    OptimisticQLearning,
    QLearning,
    bootstrapped_q_learning,
    implicit_optimistic_q_learning,
    majority_vote,
    optimistic_init_q_learning,
    optimistic_q_learning,
    q_learning,
)


def t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def one(value: int) -> torch.Tensor:
    return torch.tensor([value])


def test_q_learning_update_hand_computed() -> None:
    tables = t([[[[0.0, 1.0], [2.0, -1.0]]]])  # [R=1, M=1, S=2, A=2]
    agent = QLearning(tables, lr=0.5, gamma=0.9, generator=torch.Generator().manual_seed(0))
    agent.update(one(0), one(1), t([1.0]), one(1), torch.tensor([False]))
    # Q(0, 1) = 0.5 * 1 + 0.5 * (1 + 0.9 * max(2, -1)) = 1.9
    assert agent.tables[0, 0, 0, 1].item() == pytest.approx(1.9, abs=1e-15)
    agent.update(one(1), one(0), t([3.0]), one(0), torch.tensor([True]))
    # terminated: no bootstrap, Q(1, 0) = 0.5 * 2 + 0.5 * 3
    assert agent.tables[0, 0, 1, 0].item() == pytest.approx(2.5, abs=1e-15)
    assert agent.tables[0, 0, 0, 0].item() == 0.0 and agent.tables[0, 0, 1, 1].item() == -1.0


def test_bootstrapped_tables_each_follow_their_own_target() -> None:
    tables = t([[[[0.0, 0.0], [1.0, 5.0]], [[0.0, 0.0], [4.0, 2.0]]]])  # [1, M=2, 2, 2]
    agent = QLearning(tables, lr=1.0, gamma=0.5, generator=torch.Generator().manual_seed(0))
    agent.update(one(0), one(0), t([1.0]), one(1), torch.tensor([False]))
    assert agent.tables[0, :, 0, 0].tolist() == [1.0 + 0.5 * 5.0, 1.0 + 0.5 * 4.0]


def _oql_tables() -> torch.Tensor:
    """``[1, M=3, S=2, A=2]``: Q_E (table 0) and ordinary heads 1, 2 whose maxima at state 1
    differ (1 and 4), so the mean over the heads (eq. 7.9) is not their max."""
    q_e = [[0.8, 0.0], [0.5, 0.0]]
    head_1 = [[1.0, 2.0], [0.0, 1.0]]  # max at state 1: 1
    head_2 = [[3.0, -1.0], [4.0, 2.0]]  # max at state 1: 4
    return t([[q_e, head_1, head_2]])


def test_oql_update_hand_computed() -> None:
    tables = _oql_tables()
    agent = OptimisticQLearning(tables.clone(), eta=1.0, lr=0.5, gamma=0.5,
                                generator=torch.Generator().manual_seed(0))
    agent.update(one(0), one(0), t([2.0]), one(1), torch.tensor([False]))
    # ordinary target r + gamma mean_k max_a Q~_k(1, a) = 2 + 0.5 * (1 + 4) / 2 = 3.25
    # (the max over the heads would give 2 + 0.5 * 4 = 4)
    assert agent.tables[0, 1, 0, 0].item() == pytest.approx(0.5 * 1.0 + 0.5 * 3.25, abs=1e-15)
    assert agent.tables[0, 2, 0, 0].item() == pytest.approx(0.5 * 3.0 + 0.5 * 3.25, abs=1e-15)
    # Q_E target (Definition 14, j = 1, without r_t): w = (max(0 + 0.5, 1 + 0),
    # max(4 + 0.5, 2 + 0)) = (1, 4.5), v = (1, 4): (1 / eta) log mean_j exp(eta gamma w_j)
    # - gamma mean_j v_j = log((e^0.5 + e^2.25) / 2) - 0.5 * 2.5 = 0.46708
    q_e_target = math.log((math.exp(0.5) + math.exp(2.25)) / 2) - 1.25
    assert agent.tables[0, 0, 0, 0].item() == pytest.approx(0.5 * 0.8 + 0.5 * q_e_target,
                                                            abs=1e-14)
    untouched = torch.ones(2, 2, dtype=torch.bool)
    untouched[0, 0] = False
    assert torch.equal(agent.tables[0][:, untouched], tables[0][:, untouched])


def test_oql_with_own_ordinary_targets_hand_computed() -> None:
    agent = OptimisticQLearning(_oql_tables(), eta=1.0, lr=0.5, gamma=0.5,
                                ordinary_target="own",
                                generator=torch.Generator().manual_seed(0))
    agent.update(one(0), one(0), t([2.0]), one(1), torch.tensor([False]))
    # each ordinary head on r + gamma max_a Q~_k(1, a): 2 + 0.5 * 1 = 2.5 and 2 + 0.5 * 4 = 4;
    # Q_E's target is the shared one of test_oql_update_hand_computed
    q_e_target = math.log((math.exp(0.5) + math.exp(2.25)) / 2) - 1.25
    torch.testing.assert_close(agent.tables[0, :, 0, 0],
                               t([0.5 * 0.8 + 0.5 * q_e_target, 0.5 * 1.0 + 0.5 * 2.5,
                                  0.5 * 3.0 + 0.5 * 4.0]), rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="ordinary_target must be 'shared' or 'own'"):
        OptimisticQLearning(_oql_tables(), ordinary_target="mean",
                            generator=torch.Generator().manual_seed(0))


def test_oql_terminal_transition_bootstraps_neither_target() -> None:
    # run 0 terminates, run 1 does not; both runs hold the same tables and transition
    tables = _oql_tables().expand(2, -1, -1, -1).clone()
    agent = OptimisticQLearning(tables.clone(), eta=1.0, lr=0.5, gamma=0.5,
                                generator=torch.Generator().manual_seed(0))
    agent.update(torch.tensor([0, 0]), torch.tensor([0, 0]), t([2.0, 2.0]),
                 torch.tensor([1, 1]), torch.tensor([True, False]))
    # terminated: the discount is 0, so the ordinary target is r = 2 and Q_E's target is
    # 0 * (mean w - mean v) + U(0 * w) = 0 (with gamma = 0.5 it would be 0.46708, above)
    assert agent.tables[0, :, 0, 0].tolist() == [0.5 * 0.8 + 0.5 * 0.0,
                                                 0.5 * 1.0 + 0.5 * 2.0, 0.5 * 3.0 + 0.5 * 2.0]
    q_e_target = math.log((math.exp(0.5) + math.exp(2.25)) / 2) - 1.25  # as above
    torch.testing.assert_close(agent.tables[1, :, 0, 0],
                               t([0.5 * 0.8 + 0.5 * q_e_target, 0.5 + 0.5 * 3.25,
                                  1.5 + 0.5 * 3.25]), rtol=0, atol=1e-14)


def test_implicit_oql_update_hand_computed() -> None:
    tables = _oql_tables()  # read as three tables, none of them Q_E: maxima at state 1 0.5, 1, 4
    agent = ImplicitOptimisticQLearning(tables.clone(), eta=2.0, lr=0.5, gamma=0.5,
                                        generator=torch.Generator().manual_seed(0))
    agent.update(one(0), one(0), t([2.0]), one(1), torch.tensor([False]))
    # every table on r + (1 / eta) log mean_j exp(eta gamma v_j), eta gamma v = (0.5, 1, 4)
    target = 2.0 + 0.5 * math.log((math.exp(0.5) + math.exp(1.0) + math.exp(4.0)) / 3)
    torch.testing.assert_close(agent.tables[0, :, 0, 0],
                               0.5 * tables[0, :, 0, 0] + 0.5 * target, rtol=0, atol=1e-14)
    # above the ensemble-mean target 2 + 0.5 * 5.5 / 3 (the bonus U >= 0), below the max 4
    assert 2.0 + 0.5 * 5.5 / 3 < target < 2.0 + 0.5 * 4.0
    agent.update(one(1), one(1), t([1.0]), one(0), torch.tensor([True]))
    torch.testing.assert_close(agent.tables[0, :, 1, 1], 0.5 * tables[0, :, 1, 1] + 0.5,
                               rtol=0, atol=1e-14)  # terminated: the target is r = 1


def test_implicit_oql_with_identical_tables_is_q_learning() -> None:
    single = 2.0 * torch.randn(1, 1, 5, 2, generator=torch.Generator().manual_seed(4),
                               dtype=torch.float64)
    implicit = ImplicitOptimisticQLearning(single.expand(1, 4, 5, 2).clone(), eta=10.0,
                                           generator=torch.Generator().manual_seed(0))
    ql = QLearning(single.clone(), generator=torch.Generator().manual_seed(0))
    for state, action, reward, next_state in [(0, 1, 1.0, 2), (2, 0, 0.0, 4), (4, 1, 2.0, 0)]:
        for agent in (implicit, ql):
            agent.update(one(state), one(action), t([reward]), one(next_state),
                         torch.tensor([False]))
    for table in range(4):
        torch.testing.assert_close(implicit.tables[:, table], ql.tables[:, 0], rtol=0,
                                   atol=1e-14)


def _explicit_oql_with_random_q_e(order: int) -> OptimisticQLearning:
    agent = optimistic_q_learning(6, 3, num_tables=8, runs=4, seed=order, lr=0.3)
    agent.tables[:, 0] = torch.rand(4, 6, 3, generator=torch.Generator().manual_seed(9))
    return agent


def _implicit_oql(order: int) -> ImplicitOptimisticQLearning:
    return implicit_optimistic_q_learning(6, 3, num_tables=8, runs=4, seed=order, lr=0.3)


@pytest.mark.parametrize("order", [2, 3])
@pytest.mark.parametrize("make_agent", [_explicit_oql_with_random_q_e, _implicit_oql])
def test_theorem_9_central_moments_scale_by_one_minus_alpha_to_the_n(make_agent,
                                                                    order: int) -> None:
    """Explicit OQL's ordinary heads (tables 1..M-1) and all of implicit OQL's tables."""
    agent = make_agent(order)
    heads = slice(agent.first_head, None)

    def moment() -> torch.Tensor:  # [R] n-th central moment of cell (2, 1) over the heads
        cell = agent.tables[:, heads, 2, 1]  # [R, M']
        return ((cell - cell.mean(-1, keepdim=True)) ** order).mean(-1)

    before = moment()
    for step in range(3):
        agent.update(torch.full((4,), 2), torch.ones(4, dtype=torch.long),
                     t([0.0, 1.0, -1.0, 0.5]), torch.tensor([0, 3, 2, 5]),
                     torch.tensor([False, False, True, False]))
        torch.testing.assert_close(moment(), before * 0.7 ** (order * (step + 1)),
                                   rtol=1e-9, atol=1e-14)


def test_oql_with_identical_heads_and_zero_q_e_is_q_learning() -> None:
    generator = torch.Generator().manual_seed(3)
    single = 2.0 * torch.randn(1, 1, 5, 2, generator=generator, dtype=torch.float64)
    tables = torch.cat([torch.zeros_like(single), single.expand(1, 4, 5, 2)], dim=1)
    oql = OptimisticQLearning(tables, eta=10.0, generator=torch.Generator().manual_seed(0))
    ql = QLearning(single.clone(), generator=torch.Generator().manual_seed(0))
    for state, action, reward, next_state in [(0, 1, 1.0, 2), (2, 0, 0.0, 4), (4, 1, 2.0, 0)]:
        for agent in (oql, ql):
            agent.update(one(state), one(action), t([reward]), one(next_state),
                         torch.tensor([False]))
    assert torch.equal(oql.tables[:, 0], torch.zeros(1, 5, 2))
    for head in range(1, 5):
        torch.testing.assert_close(oql.tables[:, head], ql.tables[:, 0], rtol=0, atol=1e-14)


def test_runs_are_independent_and_match_single_runs() -> None:
    batched = bootstrapped_q_learning(4, 2, num_tables=3, runs=3, seed=5)
    singles = [QLearning(batched.tables[r:r + 1].clone(),
                         generator=torch.Generator().manual_seed(0)) for r in range(3)]
    transitions = [(0, 1, 1.0, 2), (3, 0, -1.0, 1), (2, 1, 0.5, 3)]  # (s, a, r, s') per run
    states, actions, rewards, next_states = zip(*transitions, strict=True)
    batched.update(torch.tensor(states), torch.tensor(actions), t(rewards),
                   torch.tensor(next_states), torch.zeros(3, dtype=torch.bool))
    for run, (state, action, reward, next_state) in enumerate(transitions):
        singles[run].update(one(state), one(action), t([reward]), one(next_state),
                            torch.tensor([False]))
        torch.testing.assert_close(batched.tables[run], singles[run].tables[0], rtol=0, atol=0)


def test_acting_greedy_epsilon_and_random_ties() -> None:
    agent = q_learning(3, 4, runs=2, seed=0, epsilon=0.0)
    agent.tables[:] = t([0.0, 5.0, 1.0, 2.0])
    assert agent.act(torch.tensor([0, 2])).tolist() == [1, 1]
    tied = optimistic_init_q_learning(2, 4, init_value=1.0, runs=4000, seed=1, epsilon=0.0)
    counts = torch.bincount(tied.act(torch.zeros(4000, dtype=torch.long)), minlength=4)
    assert (counts > 850).all() and (counts < 1150).all()  # uniform: 1000 +- 4.7 sd
    explorer = q_learning(2, 4, runs=4000, seed=2, epsilon=1.0)
    explorer.tables[:] = t([0.0, 9.0, 0.0, 0.0])
    counts = torch.bincount(explorer.act(torch.zeros(4000, dtype=torch.long)), minlength=4)
    assert (counts > 850).all() and (counts < 1150).all()


def test_heads_act_per_episode_and_oql_acts_optimistically() -> None:
    agent = optimistic_q_learning(1, 3, num_tables=3, runs=1, seed=0, epsilon=0.0)
    agent.tables[0, 0, 0] = t([0.0, 0.0, 10.0])  # Q_E favours action 2
    agent.tables[0, 1, 0] = t([1.0, 0.0, 0.0])
    agent.tables[0, 2, 0] = t([0.0, 1.0, 0.0])
    seen_heads = set()
    for _ in range(20):
        agent.begin_episode()
        seen_heads.add(agent.head.item())
        assert agent.act(torch.tensor([0])).item() == 2
    assert seen_heads == {1, 2}  # Q_E never acts alone


def test_q_e_init_sets_only_the_exploration_table() -> None:
    default = optimistic_q_learning(5, 3, num_tables=4, runs=2, seed=7)
    lifted = optimistic_q_learning(5, 3, num_tables=4, runs=2, seed=7, q_e_init=2.5)
    assert (default.tables[:, 0] == 0).all() and (lifted.tables[:, 0] == 2.5).all()
    assert torch.equal(default.tables[:, 1:], lifted.tables[:, 1:])  # the same ordinary draws


@pytest.mark.parametrize("factory", [bootstrapped_q_learning, optimistic_q_learning,
                                     implicit_optimistic_q_learning])
def test_head_draw_run_keeps_each_runs_first_head(factory) -> None:
    per_run = factory(1, 2, num_tables=10, runs=16, seed=3, head_draw="run")
    per_episode = factory(1, 2, num_tables=10, runs=16, seed=3)
    first = per_run.head.clone()
    assert torch.equal(first, per_episode.head)  # the same first draw
    episode_heads = [first]
    for _ in range(10):
        per_run.begin_episode()
        per_episode.begin_episode()
        episode_heads.append(per_episode.head.clone())
        assert torch.equal(per_run.head, first)
    assert (torch.stack(episode_heads) != first).any(0).all()  # every run switched heads
    with pytest.raises(ValueError, match="head_draw must be 'episode' or 'run'"):
        factory(1, 2, num_tables=3, head_draw="step")


def test_majority_vote_of_the_ordinary_heads() -> None:
    q = t([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 3.0, 0.0]]])  # heads vote 0, 1, 1
    assert majority_vote(q, torch.Generator().manual_seed(0)).tolist() == [1]
    # 32 runs, all with the same tables: 32 independent tie draws per call
    agent = optimistic_q_learning(1, 3, num_tables=4, runs=32, seed=0)
    agent.tables[:, 1, 0] = t([1.0, 0.0, 0.0])  # votes 0
    agent.tables[:, 2, 0] = t([2.0, 0.0, 1.0])  # votes 0
    agent.tables[:, 3, 0] = t([0.0, 3.0, 0.0])  # votes 1
    agent.tables[:, 0, 0] = t([0.0, 100.0, 0.0])  # Q_E, not a voter: it would vote 1
    # without Q_E: action 0 wins 2 votes to 1 (no tie, every draw gives 0). Q_E voting
    # would tie actions 0 and 1 at 2 votes, drawn at random (each of the 5 * 32 draws is 1
    # with probability 1/2); the heads voting with Q~_k + Q_E would all pick action 1
    for _ in range(5):
        assert agent.greedy_action(torch.zeros(32, dtype=torch.long)).tolist() == [0] * 32


def test_greedy_evaluation_leaves_the_learning_draws_alone() -> None:
    # every entry tied: each greedy action is a draw, from eval_generator only
    agent = bootstrapped_q_learning(3, 4, num_tables=3, runs=8, seed=0)
    agent.tables.zero_()
    learning_state = agent.generator.get_state()
    actions = [agent.greedy_action(torch.zeros(8, dtype=torch.long)) for _ in range(20)]
    assert torch.equal(agent.generator.get_state(), learning_state)
    assert len({tuple(a.tolist()) for a in actions}) > 1  # the ties were drawn at random
    twin = bootstrapped_q_learning(3, 4, num_tables=3, runs=8, seed=0)
    twin.tables.zero_()
    assert all(torch.equal(twin.greedy_action(torch.zeros(8, dtype=torch.long)), a)
               for a in actions)


def test_errors_name_the_problem() -> None:
    with pytest.raises(ValueError, match="tables must be"):
        QLearning(torch.zeros(2, 3), generator=torch.Generator())
    with pytest.raises(ValueError, match="lr must be in"):
        q_learning(2, 2, lr=0.0)
    with pytest.raises(ValueError, match="gamma must be in"):
        q_learning(2, 2, gamma=1.0)
    with pytest.raises(ValueError, match="needs more than 1 tables"):
        optimistic_q_learning(2, 2, num_tables=1)
    agent = q_learning(3, 2, runs=2)
    with pytest.raises(ValueError, match=r"state must have shape \[2\]"):
        agent.update(one(0), one(0), t([0.0]), one(1), torch.tensor([False]))


@pytest.mark.parametrize("field, value, message", [
    ("action", -1, r"action must be in \[0, 2\), got \[-1\]"),
    ("action", 2, r"action must be in \[0, 2\), got \[2\]"),
    ("state", 3, r"state must be in \[0, 3\), got \[3\]"),
    ("next_state", -3, r"next_state must be in \[0, 3\), got \[-3\]"),
])
def test_indices_outside_the_tables_are_refused_and_nothing_changes(field, value,
                                                                    message) -> None:
    """A negative index would wrap around to another cell instead of failing."""
    agent = q_learning(3, 2)
    before = agent.tables.clone()
    transition = dict(state=one(0), action=one(1), reward=t([1.0]), next_state=one(0),
                      terminated=torch.tensor([False])) | {field: one(value)}
    with pytest.raises(ValueError, match=message):
        agent.update(**transition)
    assert torch.equal(agent.tables, before)
    with pytest.raises(ValueError, match=r"state must be in \[0, 3\)"):
        agent.act(one(-1))
    with pytest.raises(ValueError, match=r"state must be in \[0, 3\)"):
        agent.greedy_action(one(5))
    with pytest.raises(ValueError, match="state must be integers"):
        agent.act(t([0.0]))
