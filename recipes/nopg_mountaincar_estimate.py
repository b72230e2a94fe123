"""Does NOPG's return estimate rank mountain-car policies as the environment does?

NOPG climbs its own estimate ``J(pi) = eps_0^T (I - P_pi)^-1 r`` of the demonstrations' kernel
model (thesis eq. 5.6-5.10), so it can at best reach the policy that this estimate rates
highest. This recipe trains NOPG as ``recipes.nopg_mountaincar`` does (same preset, ``seed``,
``demonstrations`` and ``policy``), on Gymnasium's reward, from a random policy and with no
action cost (``--training-reward environment --clone-steps 0 --action-cost 0`` there), so that
the estimate is of the return NOPG is judged by and the policy NOPG reaches owes nothing to
cloned actions. It trains
into ``OUT/nopg``, then scores with the same estimator, on the same demonstrations and initial
states, NOPG's greedy policy and the energy-pumping controllers ``a = tanh(g v)`` (push along
the velocity; from rest, left) for each gain ``g`` of ``gains``, at every pair of bandwidth
factors of ``state_factors`` (applied to position and velocity) and ``action_factors`` (Table
B.6: 1 and 50). Next to each estimate: the policy's mean return over ``eval_episodes`` episodes
of ``gym:MountainCarContinuous-v0`` from the NOPG run's evaluation states, undiscounted (the
return NOPG is judged by) and discounted by NOPG's gamma (the return the estimate estimates,
from the evaluation states rather than mu_0's samples).

A controller that does better in the environment than NOPG's policy but is rated below it
shows that NOPG's shortfall is in the estimate (what a kernel model of a few demonstrations
can tell apart), not in the optimiser: more updates or restarts cannot close it.

Why it misranks shows in how long each policy takes to reach the goal. A reward of 1 per
step is worth ``(1 - gamma^T) / (1 - gamma)`` over an episode of ``T`` steps; the kernel
model's counterpart is the mass of its discounted state visitation ``sum_i mu_i``. The table
puts the two side by side (``env_discounted_steps``, ``model_discounted_steps``), with the
episode length equivalent to the model's figure (``model_equivalent_steps``, inf when the
model's chain never reaches the goal) next to the mean length in the environment
(``env_steps``).

Outputs: ``metrics.csv`` (one row: ``eval/<policy>/return_mean`` and
``estimate/<policy>/state<h>_action<h>``), ``estimates.csv`` (one row per policy and
setting, with ``better_in_env`` and ``rated_above_nopg``: does it beat NOPG's policy in the
environment, and in NOPG's estimate; ``better_discounted_in_env``: is its discounted
return higher; and the step counts above) and ``estimates.png`` (each setting's estimate
minus its estimate of NOPG's policy, against the return in the environment). The run takes
minutes and writes no checkpoint of its own: there is no ``--resume``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pandas as pd
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from pipeline.config import RecipeConfig, Run, apply_preset, param, parse_cli, require
from pipeline.datasets import HUMAN_DEMOS_EPISODES
from pipeline.envs import make_env
from pipeline.errors import run_cli
from pipeline.evaluation import evaluate_episodes
from pipeline.logging import CSVLogger
from pipeline.mountaincar import ENV_NAME, EPISODE_STEPS
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from recipes import nopg_mountaincar
from recipes.nopg_mountaincar import (
    NOPGMountainCarConfig,
    make_loss,
    seed_demonstrations,
    with_training_reward,
)

RECIPE = "recipes.nopg_mountaincar_estimate"
NOPG = "nopg"


@dataclass(frozen=True)
class NOPGEstimateConfig(RecipeConfig):
    demonstrations: int = param(2, "Demonstrations NOPG trains on (drawn with the seed).")
    policy: Literal["deterministic", "stochastic"] = param("deterministic",
                                                          "NOPG-D or NOPG-S.")
    gains: tuple[float, ...] = param((1000.0, 30.0), "Gains g of the energy-pumping "
                                                     "controllers a = tanh(g v).")
    state_factors: tuple[float, ...] = param((0.5, 1.0, 2.0), "Factors of the cross-validated "
                                             "state bandwidths the estimate is taken at.")
    action_factors: tuple[float, ...] = param((9.0, 50.0, 150.0), "Factors of the "
                                              "cross-validated action bandwidth.")
    eval_episodes: int = param(20, "Episodes per policy in the environment.")

    def validate(self) -> None:
        require(1 <= self.demonstrations <= HUMAN_DEMOS_EPISODES,
                f"demonstrations must be in 1-{HUMAN_DEMOS_EPISODES}, got "
                f"{self.demonstrations}")
        for name in ("gains", "state_factors", "action_factors"):
            values = getattr(self, name)
            require(len(values) >= 1 and min(values) > 0,
                    f"{name} needs at least one value, all > 0; got {values}")
        require(self.eval_episodes >= 1, f"eval_episodes must be >= 1, got {self.eval_episodes}")


PRESETS: dict[str, dict] = {
    "smoke": dict(gains=(30.0,), state_factors=(1.0,), action_factors=(50.0,),
                  eval_episodes=2),
    "default": {},
    "paper": {},
}


class PumpingController(torch.nn.Module):
    """``a = tanh(gain v)`` from a mountain-car observation ``[B, 2]`` (position, velocity):
    push along the velocity to pump energy into the swing; at rest, push left."""

    def __init__(self, gain: float) -> None:
        super().__init__()
        self.gain = gain

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        velocity = observation[..., 1:2]  # [B, 1]
        return torch.where(velocity == 0, -1.0, torch.tanh(self.gain * velocity))


def nopg_config(config: NOPGEstimateConfig, preset: str) -> NOPGMountainCarConfig:
    """The ``recipes.nopg_mountaincar`` config of the NOPG run this check scores."""
    return apply_preset(NOPGMountainCarConfig, nopg_mountaincar.PRESETS, preset,
                        seed=config.seed, demonstrations=config.demonstrations,
                        policy=config.policy, training_reward="environment", clone_steps=0,
                        action_cost=0.0)


def estimate(base: NOPGMountainCarConfig, policy: TensorDictModule, data: TensorDict,
             state_factor: float, action_factor: float) -> tuple[float, float]:
    """NOPG's return estimate of ``policy`` on ``data`` with the factors replaced, and the
    model's discounted steps ``sum_i mu_i`` (see :func:`discounted_steps`)."""
    config = dataclasses.replace(base, state_factor=(state_factor, state_factor),
                                 action_factor=action_factor)
    with torch.no_grad():
        out = make_loss(config, policy)(data)
    return out["return_estimate"].item(), out["mu"].sum().item()


def discounted_steps(lengths: torch.Tensor, gamma: float) -> float:
    """Mean of ``sum_{t<T} gamma^t = (1 - gamma^T) / (1 - gamma)`` over episode lengths ``T``.

    The kernel model's counterpart is the mass of its discounted state visitation,
    ``sum_i mu_i = eps_0^T (I - P)^-1 1``: both are what a reward of 1 per step is worth.
    """
    return ((1 - gamma ** lengths.to(torch.float64)) / (1 - gamma)).mean().item()


def equivalent_steps(discounted: float, gamma: float) -> float:
    """The episode length ``T`` whose ``(1 - gamma^T) / (1 - gamma)`` is ``discounted``
    (inf when it reaches ``1 / (1 - gamma)``: the model never terminates)."""
    remaining = 1 - (1 - gamma) * discounted
    return math.log(remaining) / math.log(gamma) if remaining > 0 else math.inf


def train(config: NOPGEstimateConfig, run: Run) -> pd.DataFrame:
    """Train NOPG, score it and the controllers; write the tables and the plot."""
    out = prepare_run_dir(run, RECIPE)
    start = time.perf_counter()
    base = nopg_config(config, run.preset)
    nopg_run = Run(config=base, preset=run.preset, out=out / "nopg", resume=False,
                   overwrite=run.overwrite, progress=run.progress)
    _, greedy = nopg_mountaincar.train(base, nopg_run)
    policies = {NOPG: greedy}
    for gain in config.gains:
        policies[f"pump_g{gain:g}"] = TensorDictModule(PumpingController(gain),
                                                       ["observation"], ["action"])
    data = with_training_reward(seed_demonstrations(base), base.training_reward)
    eval_env = make_env(ENV_NAME)
    rows = []
    for name, policy in policies.items():
        episodes = evaluate_episodes(eval_env, policy, episodes=config.eval_episodes,
                                     max_steps=EPISODE_STEPS, seed=base.seed, gamma=base.gamma)
        env_return = episodes.returns.mean().item()
        in_env = dict(env_discounted_return=episodes.discounted_returns.mean().item(),
                      env_steps=episodes.lengths.double().mean().item(),
                      env_discounted_steps=discounted_steps(episodes.lengths, base.gamma))
        for state_factor, action_factor in itertools.product(config.state_factors,
                                                             config.action_factors):
            return_estimate, model_steps = estimate(base, policy, data, state_factor,
                                                    action_factor)
            rows.append(dict(policy=name, env_return=env_return, state_factor=state_factor,
                             action_factor=action_factor, return_estimate=return_estimate,
                             **in_env, model_discounted_steps=model_steps,
                             model_equivalent_steps=equivalent_steps(model_steps, base.gamma)))
    table = pd.DataFrame(rows)
    setting = ["state_factor", "action_factor"]
    reference = table.loc[table.policy == NOPG, [*setting, "env_return",
                                                 "env_discounted_return", "return_estimate"]]
    table = table.merge(reference, on=setting, suffixes=("", "_nopg"))
    table["estimate_minus_nopg"] = table.return_estimate - table.return_estimate_nopg
    table["rated_above_nopg"] = table.estimate_minus_nopg > 0
    table["better_in_env"] = table.env_return > table.env_return_nopg
    table["better_discounted_in_env"] = (table.env_discounted_return
                                         > table.env_discounted_return_nopg)
    table = table.drop(columns=["env_return_nopg", "env_discounted_return_nopg",
                                "return_estimate_nopg"])
    table.to_csv(out / "estimates.csv", index=False)
    row = {f"eval/{name}/return_mean": group.env_return.iloc[0]
           for name, group in table.groupby("policy", sort=False)}
    row |= {f"estimate/{r.policy}/state{r.state_factor:g}_action{r.action_factor:g}":
            r.return_estimate for r in table.itertuples()}
    row["time/elapsed_s"] = time.perf_counter() - start
    with CSVLogger(out / METRICS_FILE) as logger:
        logger.log(base.updates, row)
    _plot(table, out / "estimates.png", base)
    return table


def _plot(table: pd.DataFrame, path: Path, base: NOPGMountainCarConfig) -> None:
    from matplotlib.figure import Figure  # imported here: matplotlib is slow to import

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    for (state_factor, action_factor), group in table.groupby(["state_factor",
                                                                "action_factor"]):
        group = group.sort_values("env_return")
        ax.plot(group.env_return, group.estimate_minus_nopg, marker="o",
                label=f"state x{state_factor:g}, action x{action_factor:g}")
    for name, group in table.groupby("policy"):
        ax.annotate(name, (group.env_return.iloc[0], group.estimate_minus_nopg.max()),
                    textcoords="offset points", xytext=(0, 6), ha="center", fontsize=8)
    ax.axhline(0.0, color="grey", linewidth=0.8)
    ax.set_yscale("symlog", linthresh=0.1)  # the settings' estimates differ in scale
    ax.set_xlabel("mean return in the environment")
    ax.set_ylabel("NOPG estimate minus its estimate of NOPG's policy (symlog)")
    ax.set_title(f"NOPG's estimate against the environment: seed {base.seed}, "
                 f"{base.demonstrations} demonstration(s)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(NOPGEstimateConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/nopg_mountaincar_estimate", resumable=False)
    table = train(run.config, run)
    trained_at = nopg_config(run.config, run.preset)  # the factors NOPG trained with
    at = table[(table.state_factor == trained_at.state_factor[0])
               & (table.action_factor == trained_at.action_factor)]
    for r in (at if len(at) else table).itertuples():
        print(f"{r.policy:>12}: return {r.env_return:7.2f} (discounted "
              f"{r.env_discounted_return:6.2f}) in {r.env_steps:5.1f} steps in the "
              f"environment, NOPG estimate {r.return_estimate:8.3f} in "
              f"{r.model_equivalent_steps:7.1f} equivalent steps (state x{r.state_factor:g}, "
              f"action x{r.action_factor:g})")
    for column, what in (("better_in_env", "return"), ("better_discounted_in_env",
                                                       "discounted return")):
        better = table[(table.policy != NOPG) & table[column]]
        print(f"{int((~better.rated_above_nopg).sum())} of {len(better)} (controller, "
              f"setting) pairs with a higher {what} than NOPG's policy in the environment "
              f"are rated below it")
    print(f"outputs in {run.out}")
    return table


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
