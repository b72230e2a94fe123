"""DQN, bootstrapped DQN and optimistic DQN on sparse cart-pole swing-up: a hard exploration
task for the ensembles of thesis chapter 7.

``dmc:cartpole/swingup_sparse``: the pole starts hanging down and the reward is 1 only while
it is upright and the cart centred, 0 otherwise, so a learner sees nothing until it has swung
the pole up. The continuous force is discretised into ``num_actions`` values, each held for
``frame_skip`` physics steps (returns stay out of 1000). Network and ensemble settings are
Table D.4's Acrobot ones (10 heads of 100 ReLU units, masks p = 0.5, chi = 0.25,
iota_max = 1) with a replay memory of 100k and 100k decisions. One algorithm per run; compare
over seeds with::

    python -m pipeline.sweep recipes.odqn_cartpole_sparse --seeds 0 1 2 \\
        --vary algo=dqn,bdqn,odqn --out runs/odqn_cartpole_sparse

See ``recipes/_ensemble_dqn.py`` for what each algorithm does; ``--help`` lists every option.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd

from pipeline.config import param
from pipeline.errors import run_cli
from recipes._ensemble_dqn import EnsembleDQNConfig, run_recipe

RECIPE = "recipes.odqn_cartpole_sparse"


@dataclass(frozen=True)
class ODQNCartpoleSparseConfig(EnsembleDQNConfig):
    env: str = param("dmc:cartpole/swingup_sparse", "Environment name (see pipeline.envs).")
    num_actions: int | None = param(5, "Evenly spaced force values, endpoints included.")
    frame_skip: int = param(4, "Physics steps per decision (rewards are summed).")
    num_frames: int = param(100_000, "Decisions collected in total.")
    buffer_size: int = param(100_000, "Replay memory.")
    eps_decay_frames: int = param(25_000, "DQN: decisions over which epsilon decays.")
    eval_every: int = param(5_000, "Decisions between evaluations.")


PRESETS: dict[str, dict] = {
    "smoke": dict(num_frames=500, init_random_frames=250, buffer_size=500, hidden=16,
                  num_heads=3, target_update_interval=50, eval_every=250, eval_episodes=1),
    "default": {},
    "paper": {},
}


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    return run_recipe(ODQNCartpoleSparseConfig, PRESETS, argv, recipe=RECIPE, description=__doc__,
                      default_out="runs/odqn_cartpole_sparse")


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
