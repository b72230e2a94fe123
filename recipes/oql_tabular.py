"""Tabular exploration (thesis section 7.3, figure 7.3): QL, OIQL, BQL and OQL on the 50-chain,
the Taxi maze and Frozen Lake 8x8.

Each algorithm learns ``seeds`` independent runs in lockstep (``modules.tabular`` keeps one
set of tables per run; ``pipeline.finite_mdp`` steps one copy of the task per run), with the
settings of Table D.1: step size 0.15, epsilon-greedy 0.01, tables from ``N(0, 2^2)`` (OIQL:
every entry at the task's largest reward), 10 tables for BQL and OQL, and OQL's ``eta = 10``
(section 7.3, thesis text line 1952; ``results/oql_eta_sweep.csv`` compares 0.3 to 100). Every
``eval_every`` steps each run's greedy policy (the majority vote of its ordinary tables) plays
``eval_episodes`` episodes on its own copy of the task. ``--oql-form implicit`` runs the
OQL of Definition 6 instead (every table on the OBE target, no ``Q_E``; an ablation).

Outputs in ``--out``:

- ``metrics.csv``: per evaluation step and algorithm, ``eval/<algo>/return_mean`` (over runs
  and episodes), ``train/<algo>/return_mean`` (the behaviour policy's episodes that ended in
  the interval), ``train/<algo>/found_max`` (fraction of runs that have observed the
  task's largest reward) and two measures of how the behaviour explores:
  ``train/<algo>/states_tried`` (states in which a run has taken an action, mean over runs;
  on the chain about the index k of the furthest state s_k reached) and
  ``train/<algo>/untried_pick_rate`` (of the steps in the interval taken in a state with an
  action the run has never taken there, the fraction that took one: 1/2 for a uniformly
  random choice between two actions of which one is untried);
- ``first_max_reward.csv``: per algorithm and run, the step at which the largest reward (chain
  1, taxi 15, frozen lake 1) was first observed, empty where it never was;
- ``eval_returns.csv``: every run's greedy return at every evaluation;
- ``learning_curves.png`` (greedy return, mean over runs with 95% t-interval),
  ``training_return.png`` (the behaviour policy's episodes; an algorithm none of whose
  episodes has ended by the last evaluation has no curve, and the figure is not written if
  none has one) and ``first_max_reward.png`` (box
  plot of the steps before the largest reward is first observed, runs that never saw it
  counted in the labels), as the two rows of figure 7.3; ``states_tried.png`` (the states
  each algorithm has acted in, against steps).

The greedy policy is frozen during an evaluation: where its tables still hold their initial
values (OIQL's ``R_max``, the others' random draws) it can repeat an untried move forever, so
its return can stay far below the behaviour policy's, whose epsilon and updates break such
loops.

The discount (not given in the thesis for the tabular runs) is 0.99. Episodes are cut after
``N + 9`` steps on the chain (Osband et al.), 200 on Frozen Lake (Gymnasium's limit) and
300 in the maze (the shortest route collecting all flags takes 28); the thesis gives no
episode length, and ``--episode-steps`` sets another. The runs take minutes and write no
checkpoint: ``metrics.csv`` is written row by row, and there is no ``--resume``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from modules.tabular import (
    OQL_ETA,
    TabularAgent,
    bootstrapped_q_learning,
    implicit_optimistic_q_learning,
    optimistic_init_q_learning,
    optimistic_q_learning,
    q_learning,
)
from pipeline.checkpoint import seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.errors import run_cli
from pipeline.finite_mdp import FiniteMDPEnv
from pipeline.logging import CSVLogger, plot_learning_curves, progress
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from pipeline.tabular_tasks import chain_env, frozen_lake_env, taxi_env

RECIPE = "recipes.oql_tabular"
ALGOS = ("ql", "oiql", "bql", "oql")
LABELS = {"ql": "QL", "oiql": "OIQL", "bql": "BQL", "oql": "OQL"}
MAX_REWARD = {"chain": 1.0, "taxi": 15.0, "frozenlake": 1.0}  # also OIQL's R_max
EPISODE_STEPS = {"taxi": 300, "frozenlake": 200}  # chain: N + 9
EVAL_SEED_OFFSET = 1_000_003


@dataclass(frozen=True)
class OQLTabularConfig(RecipeConfig):
    env: Literal["chain", "taxi", "frozenlake"] = param("chain", "The task.")
    chain_length: int = param(50, "States of the chain (env chain).")
    algos: tuple[str, ...] = param(ALGOS, f"Algorithms, any of {ALGOS}.")
    seeds: int = param(64, "Independent runs per algorithm.")
    steps: int = param(100_000, "Environment steps per run.")
    gamma: float = param(0.99, "Discount factor.")
    lr: float = param(0.15, "Step size alpha (Table D.1).")
    epsilon: float = param(0.01, "Epsilon of the epsilon-greedy behaviour (Table D.1).")
    num_tables: int = param(10, "Tables of BQL and OQL (OQL: Q_E and 9 ordinary heads).")
    eta: float = param(OQL_ETA, "OQL's optimism temperature.")
    head_draw: Literal["episode", "run"] = param(
        "episode", "BQL and OQL: draw the acting head at each episode's start (Algorithm 3) "
                   "or once per run (an ablation).")
    oql_form: Literal["explicit", "implicit"] = param(
        "explicit", "OQL's form: Q_E and ordinary heads (Definition 14, the thesis's "
                    "experiments), or every table on the OBE target (Definition 6; an "
                    "ablation).")
    ordinary_target: Literal["shared", "own"] = param(
        "shared", "OQL's ordinary heads: the shared ensemble target of eq. 7.9, or each its "
                  "own max as in eq. 7.13 (an ablation).")
    q_e_init: float = param(0.0, "OQL: the initial value of every entry of Q_E (the thesis's "
                                 "0; another value is an ablation).")
    episode_steps: int | None = param(
        None, "Steps after which an episode is cut (None: the task's, N + 9 on the chain, 300 "
              "in the maze, 200 on Frozen Lake; another value is an ablation).")
    eval_every: int = param(1_000, "Steps between greedy evaluations.")
    eval_episodes: int = param(1, "Greedy episodes per run and evaluation.")

    def validate(self) -> None:
        unknown = sorted(set(self.algos) - set(ALGOS))
        require(not unknown, f"unknown algos {unknown}; known: {list(ALGOS)}")
        require(len(set(self.algos)) == len(self.algos) >= 1,
                f"algos must be distinct and not empty, got {self.algos}")
        require(self.chain_length >= 3, f"chain_length must be >= 3, got {self.chain_length}")
        for name in ("seeds", "eval_every", "eval_episodes"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        require(self.steps >= 1, f"steps must be >= 1, got {self.steps}")
        require(self.episode_steps is None or self.episode_steps >= 1,
                f"episode_steps must be None or >= 1, got {self.episode_steps}")
        require(self.steps % self.eval_every == 0,
                f"steps ({self.steps}) must be a multiple of eval_every ({self.eval_every})")
        require(0 <= self.gamma < 1, f"gamma must be in [0, 1), got {self.gamma}")
        require(0 < self.lr <= 1, f"lr must be in (0, 1], got {self.lr}")
        require(0 <= self.epsilon <= 1, f"epsilon must be in [0, 1], got {self.epsilon}")
        require(self.num_tables >= 2, f"num_tables must be >= 2, got {self.num_tables}")
        require(self.eta > 0, f"eta must be > 0, got {self.eta}")
        require(self.oql_form == "explicit"
                or (self.ordinary_target == "shared" and self.q_e_init == 0.0),
                "ordinary_target and q_e_init belong to the explicit form of OQL; "
                "oql_form 'implicit' has neither Q_E nor ordinary heads")


PRESETS: dict[str, dict] = {
    "smoke": dict(chain_length=10, seeds=4, steps=400, eval_every=200),
    "default": {},
    "paper": {},
}


def make_task(config: OQLTabularConfig, *, batch_size: int, seed: int) -> FiniteMDPEnv:
    """``batch_size`` copies of the configured task, seeded with ``seed``."""
    if config.env == "chain":
        return chain_env(config.chain_length, max_steps=config.episode_steps, seed=seed,
                         batch_size=batch_size)
    max_steps = config.episode_steps or EPISODE_STEPS[config.env]
    if config.env == "taxi":
        return taxi_env(max_steps=max_steps, seed=seed, batch_size=batch_size)
    return frozen_lake_env(max_steps=max_steps, seed=seed, batch_size=batch_size)


def make_agent(algo: str, config: OQLTabularConfig, env: FiniteMDPEnv,
               seed: int) -> TabularAgent:
    """The agent ``algo`` with ``config.seeds`` runs, Table D.1 settings."""
    sizes = (env.num_states, env.num_actions)
    common: dict[str, Any] = dict(runs=config.seeds, seed=seed, lr=config.lr,
                                  gamma=config.gamma, epsilon=config.epsilon)
    if algo == "ql":
        return q_learning(*sizes, **common)
    if algo == "oiql":
        return optimistic_init_q_learning(*sizes, init_value=MAX_REWARD[config.env], **common)
    if algo == "bql":
        return bootstrapped_q_learning(*sizes, num_tables=config.num_tables,
                                       head_draw=config.head_draw, **common)
    if config.oql_form == "implicit":
        return implicit_optimistic_q_learning(*sizes, num_tables=config.num_tables,
                                              eta=config.eta, head_draw=config.head_draw,
                                              **common)
    return optimistic_q_learning(*sizes, num_tables=config.num_tables, eta=config.eta,
                                 ordinary_target=config.ordinary_target,
                                 q_e_init=config.q_e_init, head_draw=config.head_draw, **common)


class Learner:
    """One algorithm's runs and their copies of the task, stepped together."""

    def __init__(self, agent: TabularAgent, env: FiniteMDPEnv, max_reward: float) -> None:
        self.agent, self.env, self.max_reward = agent, env, max_reward
        self.td = env.reset()
        runs = agent.num_runs
        self.episode_return = torch.zeros(runs, dtype=torch.float64)  # [R] running
        self.finished: list[Tensor] = []  # returns of episodes ended since the last row
        self.first_max = torch.full((runs,), -1, dtype=torch.long)  # [R] step, -1: not yet
        self.runs = torch.arange(runs)  # [R]
        self.tried = torch.zeros(runs, env.num_states, env.num_actions, dtype=torch.bool)
        self.untried_steps = 0  # steps since the last row in a state with an untried action
        self.untried_picks = 0  # of those, the steps that took an untried action

    def step(self, number: int) -> None:
        """Act, step every copy, learn from the transitions; ``number`` counts from 1."""
        state = self.td["observation"]  # [R]
        self.td["action"] = self.agent.act(state)
        stepped, self.td = self.env.step_and_maybe_reset(self.td)
        self._count_tried(state, stepped["action"])
        after = stepped["next"]
        reward = after["reward"].squeeze(-1).to(torch.float64)  # [R]
        done = after["done"].squeeze(-1)  # [R]
        self.agent.update(state, stepped["action"], reward, after["observation"],
                          after["terminated"].squeeze(-1))
        self.agent.begin_episode(done)
        seen_max = (reward >= self.max_reward) & (self.first_max < 0)
        self.first_max = torch.where(seen_max, number, self.first_max)
        self.episode_return += reward
        if done.any():
            self.finished.append(self.episode_return[done].clone())
            self.episode_return = self.episode_return.masked_fill(done, 0.0)

    def _count_tried(self, state: Tensor, action: Tensor) -> None:
        tried_here = self.tried[self.runs, state]  # [R, A]
        has_untried = ~tried_here.all(-1)  # [R]
        picked_untried = ~tried_here[self.runs, action]  # [R]
        self.untried_steps += int(has_untried.sum())
        self.untried_picks += int(picked_untried.sum())
        self.tried[self.runs, state, action] = True

    def take_exploration(self) -> dict[str, float]:
        """``states_tried`` (mean over runs) and ``untried_pick_rate`` since the last call
        (NaN where no step was in a state with an untried action)."""
        rate = (self.untried_picks / self.untried_steps if self.untried_steps
                else float("nan"))
        self.untried_steps = self.untried_picks = 0
        states = self.tried.any(-1).sum(-1).double().mean().item()
        return {"states_tried": states, "untried_pick_rate": rate}

    def take_finished(self) -> float:
        """Mean return of the behaviour episodes ended since the last call (NaN if none)."""
        returns = torch.cat(self.finished) if self.finished else torch.empty(0)
        self.finished = []
        return returns.mean().item() if returns.numel() else float("nan")


def evaluate(agent: TabularAgent, env: FiniteMDPEnv, episodes: int) -> Tensor:
    """``[R]`` mean return of each run's greedy policy over ``episodes`` episodes, one copy
    of the task per run (the copies that end first wait for the others)."""
    totals = torch.zeros(agent.num_runs, dtype=torch.float64)
    for _ in range(episodes):
        td = env.reset()
        running = torch.ones(agent.num_runs, dtype=torch.bool)
        while running.any():
            td["action"] = agent.greedy_action(td["observation"])
            stepped, td = env.step_and_maybe_reset(td)
            after = stepped["next"]
            totals += torch.where(running, after["reward"].squeeze(-1).double(), 0.0)
            running &= ~after["done"].squeeze(-1)
    return totals / episodes


def train(config: OQLTabularConfig, run: Run) -> pd.DataFrame:
    """Run every algorithm, log, plot; return the metrics table."""
    out = prepare_run_dir(run, RECIPE)
    seed_everything(config.seed)
    learners, eval_envs = {}, {}
    for algo in config.algos:
        # by the algorithm's place in ALGOS, not in --algos: a run of one algorithm alone
        # repeats its runs of the default four-algorithm command
        seed = config.seed + 1000 * ALGOS.index(algo)
        env = make_task(config, batch_size=config.seeds, seed=seed)
        learners[algo] = Learner(make_agent(algo, config, env, seed), env,
                                 MAX_REWARD[config.env])
        eval_envs[algo] = make_task(config, batch_size=config.seeds,
                                    seed=seed + EVAL_SEED_OFFSET)
    eval_rows: list[pd.DataFrame] = []
    start = time.perf_counter()
    with CSVLogger(out / METRICS_FILE) as logger:
        bar = progress(total=config.steps, enabled=run.progress, desc="oql_tabular")
        for number in range(1, config.steps + 1):
            for learner in learners.values():
                learner.step(number)
            bar.update(1)
            if number % config.eval_every:
                continue
            row = {}
            for algo, learner in learners.items():
                returns = evaluate(learner.agent, eval_envs[algo], config.eval_episodes)
                eval_rows.append(pd.DataFrame({"algo": algo, "run": range(config.seeds),
                                               "step": number, "return": returns.numpy()}))
                row[f"eval/{algo}/return_mean"] = returns.mean().item()
                row[f"train/{algo}/return_mean"] = learner.take_finished()
                row[f"train/{algo}/found_max"] = (learner.first_max >= 0).double().mean().item()
                for name, value in learner.take_exploration().items():
                    row[f"train/{algo}/{name}"] = value
            row["time/elapsed_s"] = time.perf_counter() - start
            logger.log(number, row)
        bar.close()
    returns = pd.concat(eval_rows, ignore_index=True)
    returns.to_csv(out / "eval_returns.csv", index=False)
    first_max = pd.concat([pd.DataFrame({"algo": algo, "run": range(config.seeds),
                                         "step": _steps_or_nan(learner.first_max)})
                           for algo, learner in learners.items()], ignore_index=True)
    first_max.to_csv(out / "first_max_reward.csv", index=False)
    title = _task_title(config)
    plot_learning_curves(
        [[group[["step", "return"]] for _, group in returns[returns.algo == algo].groupby("run")]
         for algo in config.algos],
        "return", out_png=out / "learning_curves.png",
        labels=[LABELS[algo] for algo in config.algos],
        title=f"Greedy return on {title}, mean of {config.seeds} runs")
    metrics = pd.read_csv(out / METRICS_FILE)
    for column, label, png, plot_title in (
            ("return_mean", "return", "training_return.png",
             f"Behaviour-policy return on {title}, mean over the episodes of {config.seeds} runs"),
            ("states_tried", "states", "states_tried.png",
             f"States acted in on {title}, mean of {config.seeds} runs")):
        # a run shorter than an episode has no training return yet: such an algorithm has no
        # curve there, and the figure is left out if none has
        plotted = [algo for algo in config.algos
                   if metrics[f"train/{algo}/{column}"].notna().any()]
        if plotted:
            plot_learning_curves(
                [[metrics[["step", f"train/{algo}/{column}"]].set_axis(["step", label], axis=1)]
                 for algo in plotted],
                label, out_png=out / png, labels=[LABELS[algo] for algo in plotted],
                title=plot_title)
    plot_first_max(first_max, config, out / "first_max_reward.png", title)
    return metrics


def plot_first_max(first_max: pd.DataFrame, config: OQLTabularConfig, out_png: Path,
                   title: str) -> None:
    """Box plot per algorithm of the steps before the largest reward is first observed."""
    from matplotlib.figure import Figure  # imported here: matplotlib is slow to import

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    data, labels = [], []
    for algo in config.algos:
        steps = first_max.loc[first_max.algo == algo, "step"]
        found = steps.dropna().to_numpy()
        data.append(found if len(found) else np.array([np.nan]))
        labels.append(f"{LABELS[algo]}\n{len(found)}/{len(steps)} found")
    ax.boxplot(data, tick_labels=labels)
    ax.set_ylabel("steps before the largest reward is first observed")
    ax.set_ylim(0, config.steps)
    ax.set_title(f"{title}: first largest reward within {config.steps} steps")
    ax.grid(alpha=0.3)
    fig.savefig(out_png, format="png", dpi=120)


def _steps_or_nan(first_max: Tensor) -> np.ndarray:
    steps = first_max.numpy().astype(np.float64)
    steps[steps < 0] = np.nan
    return steps


def _task_title(config: OQLTabularConfig) -> str:
    return {"chain": f"the {config.chain_length}-chain", "taxi": "the Taxi maze",
            "frozenlake": "Frozen Lake 8x8"}[config.env]


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(OQLTabularConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/oql_tabular", resumable=False)
    metrics = train(run.config, run)
    first_max = pd.read_csv(run.out / "first_max_reward.csv")
    last = metrics.iloc[-1]
    for algo in run.config.algos:
        steps = first_max.loc[first_max.algo == algo, "step"]
        found = (f" (median step of those {steps.median():.0f})" if steps.notna().any()
                 else "")
        print(f"{LABELS[algo]:>4}: greedy return {last[f'eval/{algo}/return_mean']:.3f}, "
              f"largest reward found by {steps.notna().sum()}/{len(steps)} runs{found}")
    print(f"{int(last['step'])} steps per run on {_task_title(run.config)} in "
          f"{last['time/elapsed_s']:.0f} s; outputs in {run.out}")
    return metrics


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
