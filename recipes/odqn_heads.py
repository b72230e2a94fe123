"""How does each head of a trained BDQN or ODQN ensemble play, and how far does Q_E steer it?

Algorithm 3 learns from episodes that each follow one ordinary head ``Q_i``, in ODQN with
probability ``chi`` optimistically (``argmax_a Q_i + Q_E``); the run itself is evaluated by
the heads' majority vote, so its metrics do not show how the episodes it learns from play.
This recipe rebuilds a run of ``recipes.odqn_acrobot`` or ``recipes.odqn_cartpole_sparse``
from its folder (``--run-dir``; without one it first trains ``recipes.odqn_acrobot`` with
this preset and seed into ``OUT/ensemble``) at its last checkpoint and plays ``episodes``
greedy episodes from the run's own evaluation start states with

- ``vote``: the majority vote (with ``episodes`` equal to the run's ``eval_episodes`` this is
  its last logged ``eval/return_mean`` again);
- ``head``: each ordinary head alone, ``argmax_a Q_i`` (a behaviour episode with ``psi = 0``);
- ``optimistic`` (ODQN): each ordinary head with ``Q_E`` added (``psi = 1``).

``eval/optimistic_step_share`` is the share of behaviour steps that optimistic episodes would
take if the training episodes were as long as these: ``chi L_o / (chi L_o + (1 - chi) L_h)``
with ``L_o``, ``L_h`` the mean lengths of the optimistic and the plain head episodes. The
training run's own ``train/optimistic_step_share`` (in its ``metrics.csv``) measures the share
of its behaviour steps directly.

On the states of the run's replay memory it measures how far apart a head's action values
are, how far the heads agree and how far ``Q_E`` moves them: ``buffer/q_mean``, the ordinary
heads' mean action value; ``buffer/action_gap``, their best minus second-best action value
(mean over states and heads); ``buffer/vote_share``, the share of the ordinary heads that vote
for the majority's action (mean over states); ``buffer/q_e_mean`` and
``buffer/q_e_action_range`` (``max_a Q_E - min_a Q_E``); ``buffer/actions_changed_by_q_e``,
the fraction of (state, head) pairs whose greedy action ``Q_E`` changes.

Outputs: ``heads.csv`` (one row per policy: ``policy``, ``head`` (-1 for the vote),
``return_mean``, ``length_mean``), ``metrics.csv`` (one row at the run's step: the
``eval/...`` means, min and max over heads, the ``buffer/...`` statistics and ODQN's
``train/eta``) and ``heads.png``. It writes no checkpoint of its own: there is no
``--resume``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch
from tensordict.nn import TensorDictSequential
from torch import nn

from modules.ensembles import HeadPolicy
from pipeline.config import RecipeConfig, Run, apply_preset, param, parse_cli, require
from pipeline.errors import run_cli
from pipeline.evaluation import evaluate_episodes
from pipeline.logging import CSVLogger
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from recipes import _ensemble_dqn, odqn_acrobot
from recipes._ensemble_dqn import (
    EVAL_MAX_STEPS,
    EVAL_SEED_OFFSET,
    RestoredRun,
    restore_run,
)

RECIPE = "recipes.odqn_heads"
LABELS = {"head": "head alone: argmax Q_i", "optimistic": "with Q_E: argmax Q_i + Q_E"}


@dataclass(frozen=True)
class ODQNHeadsConfig(RecipeConfig):
    """The run to inspect (``seed`` is the seed of the run trained without one)."""

    run_dir: str | None = param(None, "Folder of a recipes.odqn_acrobot or "
                                      "recipes.odqn_cartpole_sparse run (BDQN or ODQN) to "
                                      "inspect; None: train recipes.odqn_acrobot with this "
                                      "preset and seed into OUT/ensemble first.")
    episodes: int = param(10, "Greedy episodes per policy, from the run's evaluation start "
                              "states.")

    def validate(self) -> None:
        require(self.episodes >= 1, f"episodes must be >= 1, got {self.episodes}")


PRESETS: dict[str, dict] = {
    "smoke": dict(episodes=1),
    "default": {},
    "paper": {},
}


def steering(action_value: torch.Tensor, *, exploration_head: bool) -> dict[str, float]:
    """Action-value statistics of an ensemble on a batch of states, ``[N, M, A]`` with
    ``A >= 2`` (head 0 is ``Q_E`` when ``exploration_head``); see the module docstring."""
    first = 1 if exploration_head else 0
    ordinary = action_value[:, first:]  # [N, K, A]
    best_two = ordinary.topk(2, dim=-1).values  # [N, K, 2]
    votes = nn.functional.one_hot(ordinary.argmax(-1), ordinary.shape[-1]).sum(-2)  # [N, A]
    stats = {"buffer/q_mean": ordinary.mean(),
             "buffer/action_gap": (best_two[..., 0] - best_two[..., 1]).mean(),
             "buffer/vote_share": (votes.amax(-1) / ordinary.shape[1]).double().mean()}
    if exploration_head:
        q_e = action_value[:, 0]  # [N, A]
        changed = (ordinary + q_e[:, None]).argmax(-1) != ordinary.argmax(-1)  # [N, K]
        stats |= {"buffer/q_e_mean": q_e.mean(),
                  "buffer/q_e_action_range": (q_e.amax(-1) - q_e.amin(-1)).mean(),
                  "buffer/actions_changed_by_q_e": changed.double().mean()}
    return {name: float(value) for name, value in stats.items()}


def optimistic_step_share(chi: float, optimistic_length: float, head_length: float) -> float:
    """``chi L_o / (chi L_o + (1 - chi) L_h)``: the share of steps that optimistic episodes
    take when a ``chi`` share of the episodes is optimistic."""
    optimistic = chi * optimistic_length
    return optimistic / (optimistic + (1 - chi) * head_length)


def play_heads(restored: RestoredRun, episodes: int) -> pd.DataFrame:
    """The table of ``heads.csv``: the vote, each ordinary head, and (ODQN) each with Q_E."""
    config = restored.config
    optimistic = config.algo == "odqn"
    policies = [("vote", -1, restored.greedy)]
    for head in range(1 if optimistic else 0, config.num_heads):
        policies.append(("head", head, TensorDictSequential(restored.value, HeadPolicy(head))))
        if optimistic:
            policies.append(("optimistic", head, TensorDictSequential(
                restored.value, HeadPolicy(head, optimistic=True))))
    rows = []
    for name, head, policy in policies:
        played = evaluate_episodes(restored.env, policy, episodes=episodes,
                                   max_steps=EVAL_MAX_STEPS, seed=config.seed + EVAL_SEED_OFFSET)
        rows.append(dict(policy=name, head=head, return_mean=played.returns.mean().item(),
                         length_mean=played.lengths.double().mean().item()))
    return pd.DataFrame(rows)


def summary(table: pd.DataFrame, restored: RestoredRun) -> dict[str, float]:
    """The ``eval/...`` figures of ``metrics.csv``, ``train/eta`` and the ``buffer/...``
    statistics."""
    row: dict[str, float] = {}
    for name, group in table.groupby("policy", sort=False):
        row[f"eval/{name}/return_mean"] = group.return_mean.mean()
        if name != "vote":
            row[f"eval/{name}/return_min"] = group.return_mean.min()
            row[f"eval/{name}/return_max"] = group.return_mean.max()
        row[f"eval/{name}/length_mean"] = group.length_mean.mean()
    optimistic = restored.config.algo == "odqn"
    if optimistic:
        row["eval/optimistic_step_share"] = optimistic_step_share(
            restored.config.chi, row["eval/optimistic/length_mean"],
            row["eval/head/length_mean"])
        row["train/eta"] = float(restored.loss.eta)
    observations = restored.buffer[:].get("observation")  # [N, obs]
    with torch.no_grad():
        action_value = restored.value.module(observations)  # [N, M, A]
    return row | steering(action_value, exploration_head=optimistic)


def train(config: ODQNHeadsConfig, run: Run) -> tuple[pd.DataFrame, dict[str, float]]:
    """Rebuild (or first train) the run, play its heads; write the tables and the plot."""
    out = prepare_run_dir(run, RECIPE)
    start = time.perf_counter()
    run_dir = Path(config.run_dir) if config.run_dir is not None else out / "ensemble"
    if config.run_dir is None:
        trained = apply_preset(odqn_acrobot.ODQNAcrobotConfig, odqn_acrobot.PRESETS,
                               run.preset, seed=config.seed)
        _ensemble_dqn.train(trained, Run(config=trained, preset=run.preset, out=run_dir,
                                         resume=False, overwrite=run.overwrite,
                                         progress=run.progress), odqn_acrobot.RECIPE)
    restored = restore_run(run_dir)
    table = play_heads(restored, config.episodes)
    table.to_csv(out / "heads.csv", index=False)
    row = summary(table, restored) | {"time/elapsed_s": time.perf_counter() - start}
    with CSVLogger(out / METRICS_FILE) as logger:
        logger.log(restored.step, row)
    _plot(table, out / "heads.png", restored)
    return table, row


def _plot(table: pd.DataFrame, path: Path, restored: RestoredRun) -> None:
    from matplotlib.figure import Figure  # imported here: matplotlib is slow to import

    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    groups = list(table[table.policy != "vote"].groupby("policy", sort=False))
    width = 0.8 / len(groups)
    for index, (name, group) in enumerate(groups):
        ax.bar(group["head"] + (index - (len(groups) - 1) / 2) * width, group.return_mean,
               width=width, label=LABELS[name])
    vote = table.loc[table.policy == "vote", "return_mean"].iloc[0]
    ax.axhline(vote, color="black", linewidth=1, linestyle="--", label="majority vote")
    ax.set_xlabel("head")
    ax.set_ylabel("mean return")
    config = restored.config
    ax.set_title(f"{config.algo.upper()} on {config.env}, seed {config.seed}, after "
                 f"{restored.step} decisions")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.savefig(path, dpi=110)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(ODQNHeadsConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/odqn_heads", resumable=False)
    table, row = train(run.config, run)
    for name in table.policy.unique():
        spread = (f" (heads from {row[f'eval/{name}/return_min']:.2f} to "
                  f"{row[f'eval/{name}/return_max']:.2f})" if name != "vote" else "")
        print(f"{name:>10}: mean return {row[f'eval/{name}/return_mean']:8.2f}{spread}, "
              f"{row[f'eval/{name}/length_mean']:.1f} steps")
    print(", ".join(f"{key} {value:.3f}" for key, value in row.items()
                    if key.startswith(("buffer/", "train/")) or key.endswith("share")))
    print(f"outputs in {run.out}")
    return table


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
