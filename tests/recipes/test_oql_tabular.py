"""recipes/oql_tabular.py: evaluation values, outputs, determinism, learning, config errors."""

from __future__ import annotations

import math

import pandas as pd
import pytest
import torch

from modules.tabular import ImplicitOptimisticQLearning, OptimisticQLearning, q_learning
from pipeline.config import ConfigError
from pipeline.tabular_tasks import chain_env
from recipes import oql_tabular

RIGHT = 1


def run_recipe(tmp_path, *args: str) -> pd.DataFrame:
    return oql_tabular.main(["--out", str(tmp_path), "--no-progress", *args])


def test_greedy_evaluation_of_a_known_policy() -> None:
    # 5-chain, episodes of 5 + 9 = 14 steps from s2: three moves right reach s5 (reward 1),
    # then 11 more steps there: return 12. Moving left: s1 every step, 14 / 1000.
    env = chain_env(5, batch_size=2, seed=0)
    agent = q_learning(5, 2, runs=2, seed=0)
    agent.tables.zero_()
    agent.tables[0, 0, :, RIGHT] = 1.0
    agent.tables[1, 0, :, 1 - RIGHT] = 1.0
    returns = oql_tabular.evaluate(agent, env, episodes=2)
    torch.testing.assert_close(returns, torch.tensor([12.0, 14 / 1000], dtype=torch.float64))


def test_exploration_counts_of_known_policies() -> None:
    # 5-chain from s2, one episode of 14 steps. Run 0 always moves right: 4 untried moves
    # (s2..s5), then 10 steps in s5 whose left is untried: rate 4 / 14, 4 states acted in.
    # Run 1 always moves left: 2 untried moves (s2, s1), then 12 steps in s1 whose right is
    # untried: 2 / 14, 2 states. Together: 6 / 28 and 3 states on average.
    env = chain_env(5, batch_size=2, seed=0)
    agent = q_learning(5, 2, runs=2, seed=0, epsilon=0.0)
    agent.tables.zero_()
    agent.tables[0, 0, :, RIGHT] = 100.0
    agent.tables[1, 0, :, 1 - RIGHT] = 100.0
    learner = oql_tabular.Learner(agent, env, max_reward=1.0)
    for number in range(1, 15):
        learner.step(number)
    assert learner.take_exploration() == pytest.approx(
        {"states_tried": 3.0, "untried_pick_rate": 6 / 28})
    again = learner.take_exploration()
    assert again["states_tried"] == 3.0 and math.isnan(again["untried_pick_rate"])


def test_outputs_and_their_shapes(tmp_path) -> None:
    metrics = run_recipe(tmp_path, "--preset", "smoke")
    assert metrics["step"].tolist() == [200, 400]
    for algo in oql_tabular.ALGOS:
        for column in (f"eval/{algo}/return_mean", f"train/{algo}/return_mean",
                       f"train/{algo}/found_max", f"train/{algo}/states_tried",
                       f"train/{algo}/untried_pick_rate"):
            assert metrics[column].notna().all()
    returns = pd.read_csv(tmp_path / "eval_returns.csv")
    assert len(returns) == 4 * 2 * 4  # algos x evaluations x runs
    first_max = pd.read_csv(tmp_path / "first_max_reward.csv")
    assert list(first_max.columns) == ["algo", "run", "step"] and len(first_max) == 16
    found = first_max.groupby("algo")["step"].apply(lambda s: s.notna().mean())
    final = metrics.iloc[-1]
    for algo in oql_tabular.ALGOS:
        assert found[algo] == pytest.approx(final[f"train/{algo}/found_max"])
    assert (tmp_path / "learning_curves.png").is_file()
    assert (tmp_path / "first_max_reward.png").is_file()
    assert (tmp_path / "training_return.png").is_file()
    assert (tmp_path / "states_tried.png").is_file()


def test_a_run_shorter_than_an_episode_writes_its_outputs_without_a_training_curve(
        tmp_path, capsys) -> None:
    # the 50-chain's episodes last 59 steps: after 30 no behaviour episode has ended, and no
    # run has seen the reward of s50
    metrics = run_recipe(tmp_path, "--steps", "30", "--eval-every", "30", "--seeds", "2",
                         "--algos", "ql", "oql")
    summary = capsys.readouterr().out
    assert "QL: greedy return" in summary and "found by 0/2 runs\n" in summary
    assert "nan" not in summary
    assert metrics["train/ql/return_mean"].isna().all()
    assert metrics["eval/ql/return_mean"].notna().all()
    assert not (tmp_path / "training_return.png").exists()
    for name in ("learning_curves.png", "states_tried.png", "first_max_reward.png",
                 "first_max_reward.csv", "eval_returns.csv"):
        assert (tmp_path / name).is_file(), name


def test_same_seed_same_metrics(tmp_path) -> None:
    first = run_recipe(tmp_path / "a", "--preset", "smoke", "--env", "taxi", "--steps", "400")
    second = run_recipe(tmp_path / "b", "--preset", "smoke", "--env", "taxi", "--steps", "400")
    columns = [c for c in first.columns if not c.startswith("time/")]
    pd.testing.assert_frame_equal(first[columns], second[columns])


def test_evaluating_more_often_does_not_change_the_learning(tmp_path) -> None:
    # training quantities that accumulate over the run, read at the step both runs log
    often = run_recipe(tmp_path / "a", "--preset", "smoke", "--env", "taxi", "--steps", "400",
                       "--eval-every", "100")
    rarely = run_recipe(tmp_path / "b", "--preset", "smoke", "--env", "taxi", "--steps", "400",
                        "--eval-every", "400")
    columns = [c for c in often.columns
               if c.endswith("/found_max") or c.endswith("/states_tried")]
    pd.testing.assert_frame_equal(often[often.step == 400][columns].reset_index(drop=True),
                                  rarely[columns])
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "a" / "first_max_reward.csv"),
                                  pd.read_csv(tmp_path / "b" / "first_max_reward.csv"))


def test_an_algorithm_run_alone_repeats_its_runs_among_the_others(tmp_path) -> None:
    together = run_recipe(tmp_path / "all", "--preset", "smoke", "--env", "taxi")
    alone = run_recipe(tmp_path / "oql", "--preset", "smoke", "--env", "taxi", "--algos", "oql")
    columns = [c for c in alone.columns if c.startswith(("eval/oql/", "train/oql/"))]
    pd.testing.assert_frame_equal(together[columns], alone[columns])
    first_max = pd.read_csv(tmp_path / "all" / "first_max_reward.csv")
    pd.testing.assert_frame_equal(first_max[first_max.algo == "oql"].reset_index(drop=True),
                                  pd.read_csv(tmp_path / "oql" / "first_max_reward.csv"))


def test_every_agent_learns_a_short_chain_and_oql_explores_it_better_than_ql(tmp_path) -> None:
    # 4-chain (start s2, reward 1 two moves right), 32 runs, 2000 steps. Finding the reward is
    # easy (a uniform random walk finds it in 3 of 4 episodes); what is tested is that every
    # agent's greedy policy learns to go there, and that every OQL run finds it. Going right
    # from s2 returns 12 (s4 reached at step 2 of 13), going left 13 / 1000. Measured, runs
    # that found it and greedy return (mean over runs): QL 26, 7.13; OIQL 32, 9.38; BQL 32,
    # 9.75; OQL 32, 8.81; after a single step the greedy policies return 1.69-2.41. The
    # ensemble, not the exploration head, makes OQL's difference from QL here: OQL with
    # eta = 1e-6 (no bonus) also finds it in 32 runs (greedy return 9.94).
    metrics = run_recipe(tmp_path, "--chain-length", "4", "--seeds", "32", "--steps", "2000",
                         "--eval-every", "2000", "--algos", "ql", "oiql", "bql", "oql")
    final = metrics.iloc[-1]
    for algo in ("ql", "oiql", "bql", "oql"):
        assert final[f"eval/{algo}/return_mean"] >= 0.5 * 12, algo
    for algo in ("oiql", "bql", "oql"):
        assert final[f"eval/{algo}/return_mean"] >= 0.7 * 12, algo
        assert final[f"train/{algo}/found_max"] == 1.0, algo
    assert final["train/oql/found_max"] > final["train/ql/found_max"]
    assert final["eval/oql/return_mean"] > final["eval/ql/return_mean"]


@pytest.mark.parametrize(("env", "episode_steps", "expected"), [
    ("chain", None, 59), ("chain", 100, 100), ("taxi", None, 300), ("taxi", 1000, 1000),
    ("frozenlake", None, 200), ("frozenlake", 7, 7)])
def test_episode_steps_sets_the_task_episode_length(env, episode_steps, expected) -> None:
    config = oql_tabular.OQLTabularConfig(env=env, episode_steps=episode_steps)
    assert oql_tabular.make_task(config, batch_size=2, seed=0).max_steps == expected


@pytest.mark.parametrize(("form", "agent_type"), [("explicit", OptimisticQLearning),
                                                  ("implicit", ImplicitOptimisticQLearning)])
def test_oql_form_picks_the_agent(form, agent_type) -> None:
    config = oql_tabular.OQLTabularConfig(oql_form=form, seeds=2, eta=3.0)
    env = oql_tabular.make_task(config, batch_size=2, seed=0)
    agent = oql_tabular.make_agent("oql", config, env, seed=0)
    assert type(agent) is agent_type
    assert isinstance(agent, OptimisticQLearning | ImplicitOptimisticQLearning)
    assert agent.eta == 3.0
    assert agent.tables.shape == (2, 10, env.num_states, env.num_actions)


def test_config_errors_name_the_problem(tmp_path, capsys) -> None:
    with pytest.raises(ConfigError, match="unknown algos"):
        oql_tabular.OQLTabularConfig(algos=("ql", "dqn"))
    with pytest.raises(ConfigError, match="multiple of eval_every"):
        oql_tabular.OQLTabularConfig(steps=1500, eval_every=1000)
    with pytest.raises(ConfigError, match="distinct"):
        oql_tabular.OQLTabularConfig(algos=("ql", "ql"))
    with pytest.raises(ConfigError, match="episode_steps must be None or >= 1"):
        oql_tabular.OQLTabularConfig(episode_steps=0)
    for explicit_only in (dict(ordinary_target="own"), dict(q_e_init=1.0)):
        with pytest.raises(ConfigError, match="belong to the explicit form of OQL"):
            oql_tabular.OQLTabularConfig(oql_form="implicit", **explicit_only)
    run_recipe(tmp_path, "--preset", "smoke")
    with pytest.raises(SystemExit) as exit_info:  # no checkpoint, so no --resume
        run_recipe(tmp_path, "--preset", "smoke", "--resume")
    assert exit_info.value.code == 2
    assert "unrecognized arguments: --resume" in capsys.readouterr().err
