"""NOPG-D / NOPG-S on mountain car from human demonstrations (thesis section 5.3.4, fig. 5.9).

The policy (one hidden layer of 50 ReLU units, action ``tanh(f(s))``; NOPG-S adds
``sigma = sigmoid(g(s))``) is optimised with Adam on the NOPG objective of ``demonstrations``
human-demonstrated episodes drawn at random (with the seed) from the ten shipped with the
library (``pipeline/data/``), without any interaction with the environment. Settings of
Table B.6: gamma = 0.99, state bandwidth factors (1, 1) and action factor 50 on the
cross-validated bandwidths, mu_0 from 15 states of the environment's reset distribution,
1500 updates. As section 5.3.4 says, NOPG gives every step a reward of -1 until the goal
(``--training-reward time``; ``environment`` optimises Gymnasium's reward stored in the
demonstrations instead, ``goal`` that reward without its action cost). Two departures from the
thesis make the default: NOPG starts from the policy cloned from the demonstrations
(``--clone-steps 300``: 300 full-batch Adam steps on the squared error to their actions), and
every step also costs ``0.01 a^2`` at the policy's own action (``--action-cost 0.01``,
``NOPGLoss``'s ``action_cost``: the demonstrations' actions are -1, 0 or 1, so their rewards
cannot price the actions in between). ``--preset paper`` is the thesis's setting: a random
start and no action cost. Over all 45 pairs of 2 demonstrations
(``results/nopg_mountaincar_2demos_all_pairs.csv``) the default gives a median return of 92.40
in 165.0 steps, with 5 pairs that never reach the goal; without the action cost
(``--action-cost 0``) 89.05 in 114.4 steps with 3; ``--preset paper`` 88.05 in 123.9 steps
with 9; Gymnasium's reward from a random start (``--preset paper --training-reward
environment``) 87.74 in 131.25 steps with 11. The action cost was chosen on the pairs of
seeds 0-9 among 0.002, 0.005, 0.01 and 0.1 (``results/nopg_mountaincar_2demos_action_cost.csv``):
0.1, and Gymnasium's own reward with the policy's cost (``--training-reward goal
--action-cost 0.1``), leave the car standing on 8 of 10 pairs, because NOPG's estimate varies
little with the policy's pace. From one demonstration the cost does harm (median 12.8 against
87.5 without it, 5 seeds); from 5 and 10 its median is 0.2 above none
(``results/mountaincar_return_vs_demonstrations.csv``). Evaluation: the mean undiscounted return of
``eval_episodes`` greedy episodes of ``gym:MountainCarContinuous-v0`` from its own
initial-state distribution, against the demonstrator's (mean 82.4, best 90.9 over the ten
demonstrations), and the mean episode length: Gymnasium's return is 100 at the goal less
0.1 a^2 per step, so it rewards sparing the force, while under the reward of -1 per step the
return is minus the length, which rewards arriving early (the demonstrations take 208-499
steps, 358.9 on average). The policy reads raw observations, as in the thesis;
``--normalize-policy-input true`` standardises them (velocity's scale is about 1/14 of
position's), which raises NOPG's estimate on all 10 pairs of 2 demonstrations and lowers the
return on 6 (``results/nopg_mountaincar_2demos_probes.csv``, Gymnasium's reward from a random
start).

Outputs: ``metrics.csv`` (``eval/return_mean`` and ``eval/length_mean`` every ``eval_every``
updates, NOPG's own ``train/return_estimate``), ``learning_curve.png`` and ``phase_space.png``:
a demonstration and NOPG's greedy trajectory from the same initial state in (position,
velocity) (figure 5.9, right). Return against the number of demonstrations over random
subsets, with the sweep::

    python -m pipeline.sweep recipes.nopg_mountaincar --seeds 0 1 2 3 4 5 6 7 8 9 \\
        --vary demonstrations=1,2,5,10 --out runs/nopg_mountaincar_demos
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, cast

import gymnasium
import numpy as np
import pandas as pd
import torch
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from modules.nopg import NOPGLoss
from modules.policies import behaviour_cloning_loss, nopg_actor
from pipeline.checkpoint import seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.datasets import (
    HUMAN_DEMOS_EPISODES,
    demonstration_subset,
    mountaincar_human_demos,
)
from pipeline.envs import make_env
from pipeline.errors import run_cli
from pipeline.evaluation import evaluate_episodes
from pipeline.logging import plot_learning_curves
from pipeline.mountaincar import ENV_NAME, EPISODE_STEPS, GOAL_REWARD, GYM_ID
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from recipes._nopg import check_nopg_fields, optimise_policy, policy_label

RECIPE = "recipes.nopg_mountaincar"
DEMONSTRATOR_MEAN, DEMONSTRATOR_BEST = 82.4, 90.9  # returns of the ten demonstrations
DEMONSTRATOR_MEAN_STEPS, DEMONSTRATOR_FEWEST_STEPS = 358.9, 208  # their lengths


@dataclass(frozen=True)
class NOPGMountainCarConfig(RecipeConfig):
    demonstrations: int = param(2, "Human demonstrations drawn at random (with the seed) "
                                   "from the ten shipped.")
    policy: Literal["deterministic", "stochastic"] = param("deterministic",
                                                          "NOPG-D or NOPG-S.")
    training_reward: Literal["time", "environment", "goal"] = param(
        "time", "Reward NOPG optimises: 'time' is -1 per step until the goal (section "
                       "5.3.4), 'environment' Gymnasium's reward stored in the demonstrations, "
                       "'goal' that reward without its action cost (100 at the goal, else 0).")
    action_cost: float = param(
        0.01, "c >= 0: NOPG also charges c a^2 at the policy's own action every step "
              "(NOPGLoss's action_cost); 0 is the thesis's NOPG; 'goal' with 0.1 is "
              "Gymnasium's reward. From one demonstration use 0: over 5 seeds 0.01 gives a "
              "median return of 12.8 there, 0 gives 87.5.")
    gamma: float = param(0.99, "Discount factor (Table B.6).")
    updates: int = param(1500, "Policy updates (Table B.6).")
    lr: float = param(1e-2, "Adam learning rate.")
    hidden: int = param(50, "ReLU units of the policy's hidden layer.")
    normalize_policy_input: bool = param(
        False, "Standardise the policy's input by the demonstrations' mean and std (the "
               "thesis's policy reads raw observations; NOPG's kernels read them raw either way).")
    state_factor: tuple[float, ...] = param((1.0, 1.0), "Factors of the cross-validated "
                                            "(position, velocity) bandwidths (Table B.6).")
    action_factor: float = param(50.0, "Factor of the cross-validated action bandwidth "
                                       "(Table B.6).")
    initial_states: int = param(15, "States of the reset distribution forming mu_0.")
    clone_steps: int = param(300, "Full-batch Adam steps (at lr) of behaviour cloning on the "
                                  "demonstrations before NOPG: the policy's (mean) action "
                                  "regresses theirs; 0 starts from the random policy, as the "
                                  "thesis does.")
    backend: Literal["dense", "sparse"] = param("dense", "NOPG backend.")
    num_neighbours: int = param(50, "Neighbours per query of the sparse backend.")
    policy_samples: int = param(15, "Monte-Carlo actions per state for NOPG-S (Table B.6).")
    eval_episodes: int = param(20, "Greedy evaluation episodes.")
    eval_every: int = param(250, "Updates between evaluations and checkpoints.")

    def validate(self) -> None:
        require(1 <= self.demonstrations <= HUMAN_DEMOS_EPISODES,
                f"demonstrations must be in 1-{HUMAN_DEMOS_EPISODES}, got "
                f"{self.demonstrations}")
        check_nopg_fields(self, counts=("initial_states", "eval_episodes"), state_dims=2)
        require(self.clone_steps >= 0, f"clone_steps must be >= 0, got {self.clone_steps}")
        require(0 <= self.action_cost < float("inf"),
                f"action_cost must be finite and >= 0, got {self.action_cost}")


PRESETS: dict[str, dict] = {
    "smoke": dict(updates=20, eval_every=10, eval_episodes=2),
    "default": {},
    "paper": dict(clone_steps=0, action_cost=0.0),
}


def reset_states(count: int, seed: int) -> torch.Tensor:
    """``[count, 2]`` initial observations drawn by the environment's own reset."""
    env = gymnasium.make(GYM_ID)
    states = [env.reset(seed=seed + i)[0] for i in range(count)]
    env.close()
    return torch.as_tensor(np.stack(states), dtype=torch.float32)


def with_training_reward(demos: TensorDict, training_reward: str) -> TensorDict:
    """``demos`` with the reward NOPG optimises: a copy with -1 per step for ``"time"``, with
    100 at the goal and 0 elsewhere for ``"goal"``."""
    if training_reward == "environment":
        return demos
    data = demos.clone()
    reward = demos["next", "reward"]
    data["next", "reward"] = (-torch.ones_like(reward) if training_reward == "time"
                              else GOAL_REWARD * demos["next", "terminated"].to(reward.dtype))
    return data


def demonstration_returns(data: TensorDict) -> dict[int, float]:
    """Undiscounted return of each demonstration in ``data``."""
    episodes = data["episode"]
    return {int(e): float(data["next", "reward"][episodes == e].sum())
            for e in episodes.unique()}


def demonstration_lengths(data: TensorDict) -> dict[int, int]:
    """Steps of each demonstration in ``data`` (to the goal, or to the demonstrator's stop)."""
    episodes = data["episode"]
    return {int(e): int((episodes == e).sum()) for e in episodes.unique()}


def seed_demonstrations(config: NOPGMountainCarConfig) -> TensorDict:
    """The ``config.demonstrations`` demonstrations drawn with ``config.seed``."""
    return mountaincar_human_demos(demonstration_subset(config.demonstrations, config.seed))


def clone_demonstrations(policy: TensorDictModule, demos: TensorDict, *, steps: int,
                         lr: float) -> float:
    """``steps`` full-batch Adam steps on ``mean((policy(s) - a)^2)`` over the demonstrations'
    (s, a): behaviour cloning of ``policy`` (for NOPG-S, of its mean action).
    Returns the last step's loss (nan for 0 steps)."""
    loss = behaviour_cloning_loss(policy)
    optimizer = torch.optim.Adam(policy.parameters(), lr=lr)
    squared_error = torch.tensor(float("nan"))
    for _ in range(steps):
        optimizer.zero_grad()
        squared_error = loss(demos)["loss_bc"]
        squared_error.backward()
        optimizer.step()
    return squared_error.item()


def make_loss(config: NOPGMountainCarConfig, actor: TensorDictModule) -> NOPGLoss:
    """NOPG's objective for ``actor`` under ``config`` (bandwidths, mu_0, backend)."""
    return NOPGLoss(actor, gamma=config.gamma,
                    initial_states=reset_states(config.initial_states, config.seed),
                    state_factor=config.state_factor, action_factor=config.action_factor,
                    backend=config.backend, num_neighbours=config.num_neighbours,
                    policy_samples=config.policy_samples, action_cost=config.action_cost,
                    seed=config.seed)


def train(config: NOPGMountainCarConfig,
          run: Run) -> tuple[pd.DataFrame, TensorDictModule]:
    """Optimise the policy on the demonstrations, evaluate, log and checkpoint; return the
    metrics and the greedy policy."""
    out = prepare_run_dir(run, RECIPE)
    seed_everything(config.seed)
    demos = seed_demonstrations(config)
    data = with_training_reward(demos, config.training_reward)
    observation = demos["observation"]  # [n, 2]
    loc, scale = ((observation.mean(0), observation.std(0)) if config.normalize_policy_input
                  else (None, None))
    actor, greedy = nopg_actor(2, 1, hidden=config.hidden, max_action=1.0,
                               stochastic=config.policy == "stochastic",
                               observation_loc=loc, observation_scale=scale)
    clone_demonstrations(greedy, demos, steps=config.clone_steps, lr=config.lr)
    loss = make_loss(config, actor)
    eval_env = make_env(ENV_NAME)
    optimise_policy(config, loss, actor, data,
                    evaluate=lambda: evaluate_episodes(eval_env, greedy,
                                                       episodes=config.eval_episodes,
                                                       max_steps=EPISODE_STEPS,
                                                       seed=config.seed),
                    out=out, run=run, desc="nopg_mountaincar")
    label = policy_label(config)
    plot_learning_curves([[out / METRICS_FILE]], "eval/return_mean",
                         out_png=out / "learning_curve.png", labels=[label],
                         title=f"{label} on mountain car, {config.demonstrations} "
                               f"demonstration(s); demonstrator mean {DEMONSTRATOR_MEAN}")
    _plot_phase_space(demos, greedy, out / "phase_space.png", label)
    return pd.read_csv(out / METRICS_FILE), greedy


def greedy_trajectory(policy: TensorDictModule, initial: np.ndarray) -> np.ndarray:
    """``[T, 2]`` states of the greedy policy from the state ``initial`` until the goal or the
    time limit (Gymnasium's environment, its state set directly)."""
    env = gymnasium.make(GYM_ID)
    env.reset(seed=0)
    cast(Continuous_MountainCarEnv, env.unwrapped).state = np.asarray(initial, dtype=np.float64)
    states = [np.asarray(initial)]
    with torch.no_grad():
        for _ in range(EPISODE_STEPS):
            obs = torch.as_tensor(states[-1], dtype=torch.float32)[None]
            action = policy(TensorDict({"observation": obs}, [1]))["action"][0].numpy()
            state, _, terminated, truncated, _ = env.step(action)
            states.append(state)
            if terminated or truncated:
                break
    env.close()
    return np.stack(states)


def _plot_phase_space(data: TensorDict, policy: TensorDictModule, path, label: str) -> None:
    from matplotlib.figure import Figure

    first = data["episode"] == data["episode"][0]
    demo = torch.cat([data["observation"][first],
                      data["next", "observation"][first][-1:]]).numpy()  # [T + 1, 2]
    learned = greedy_trajectory(policy, demo[0])
    returns = demonstration_returns(data)
    fig = Figure(figsize=(6.5, 4.5), layout="constrained")
    ax = fig.subplots()
    ax.plot(demo[:, 0], demo[:, 1], label=f"demonstration {int(data['episode'][0])} "
                                          f"({len(demo) - 1} steps, return "
                                          f"{returns[int(data['episode'][0])]:.1f})")
    ax.plot(learned[:, 0], learned[:, 1], label=f"{label} ({len(learned) - 1} steps)")
    ax.axvline(0.45, color="grey", linestyle="--", linewidth=0.8, label="goal")
    ax.set_xlabel("position")
    ax.set_ylabel("velocity")
    ax.set_title("mountain car: a demonstration and NOPG from its first state")
    ax.legend(loc="upper left", fontsize=8)
    fig.savefig(path, dpi=110)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(NOPGMountainCarConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/nopg_mountaincar")
    metrics, _ = train(run.config, run)
    config = run.config
    demos = seed_demonstrations(config)
    lengths = demonstration_lengths(demos)
    used = ", ".join(f"{episode}: {value:.1f} in {lengths[episode]} steps"
                     for episode, value in demonstration_returns(demos).items())
    label = policy_label(config)
    last = metrics.iloc[-1]
    print(f"{label} from {config.demonstrations} demonstration(s) (returns {used}): mean return "
          f"{last['eval/return_mean']:.1f} over {config.eval_episodes} episodes, "
          f"{last['eval/length_mean']:.1f} steps on average, after {int(last['step'])} "
          f"updates; the demonstrator: mean {DEMONSTRATOR_MEAN} in {DEMONSTRATOR_MEAN_STEPS} "
          f"steps, best {DEMONSTRATOR_BEST}, fewest steps {DEMONSTRATOR_FEWEST_STEPS}. Outputs "
          f"in {run.out}")
    return metrics


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
