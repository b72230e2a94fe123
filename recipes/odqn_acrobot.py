"""DQN, bootstrapped DQN and optimistic DQN on Acrobot (thesis section 7.3, Table D.4).

``gym:Acrobot-v1`` (Gymnasium: 6-D observation of cosines, sines and velocities, 3 torques,
reward -1 per step until the tip swings above the bar, at most 500 steps; the thesis's Acrobot
had a 4-D state and 2 actions (appendix D.6), another implementation, so its returns compare
only roughly with these; ``--env acrobot_two_torques`` is Gymnasium's Acrobot seen that way:
the state (theta1, theta2, theta1_dot, theta2_dot) and the torques -1 and +1, see
``pipeline/acrobot.py``). Settings of Table D.4: 10 heads of one hidden layer of 100 ReLU units
(for ODQN Q_E and 9 ordinary heads: section 7.2.2 updates M - 1 of the M approximators as BDQN
and the remaining one as Q_E), squared-error loss, Adam 1e-3, batch 32, replay memory 5000,
target network copied every 600 updates, bootstrap masks p = 0.5, no epsilon for the ensembles,
250k steps (evaluated every 2500, as Table D.4's 3000 does not divide them); ODQN with chi
0.25, iota_max 1 and eta starting at 1 (the thesis gives no initial value). Not in Table D.4:
the gradient norm of all heads together is clipped at 10 (``--max-grad-norm None`` turns it
off); with these settings it binds on most updates after the first 20k of them. One algorithm
per run (``--algo dqn|bdqn|odqn``); compare over seeds with::

    python -m pipeline.sweep recipes.odqn_acrobot --seeds 0 1 2 --vary algo=dqn,bdqn,odqn \\
        --out runs/odqn_acrobot

See ``recipes/_ensemble_dqn.py`` for what each algorithm does; ``--help`` lists every option.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd

from pipeline import acrobot  # noqa: F401  (registers --env acrobot_two_torques)
from pipeline.errors import run_cli
from recipes._ensemble_dqn import EnsembleDQNConfig, run_recipe

RECIPE = "recipes.odqn_acrobot"


@dataclass(frozen=True)
class ODQNAcrobotConfig(EnsembleDQNConfig):
    """Table D.4's Acrobot settings (the shared defaults)."""


PRESETS: dict[str, dict] = {
    "smoke": dict(num_frames=600, init_random_frames=200, buffer_size=600, hidden=16,
                  num_heads=3, target_update_interval=50, eval_every=300, eval_episodes=1),
    "default": {},
    "paper": {},
}


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    return run_recipe(ODQNAcrobotConfig, PRESETS, argv, recipe=RECIPE, description=__doc__,
                      default_out="runs/odqn_acrobot")


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
