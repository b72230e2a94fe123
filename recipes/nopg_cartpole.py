"""NOPG-D / NOPG-S on dm_control cart-pole balance from random-agent data (thesis 5.3.4).

The dataset (``pipeline.cartpole.cartpole_random_agent``): a uniform random force from
near-upright starts, each episode cut once the pole leaves ``max_angle_deg`` (3 degrees in
the thesis); the cart starts anywhere in ``[-cart_range, cart_range]`` (0.5; dm_control's own
reset, ``cart_range=0``, puts it in ``[-0.1, 0.1]``). The policy (one hidden layer of 50 ReLU
units, force ``tanh(f(s))`` in dm_control's [-1, 1]; NOPG-S adds ``sigma = sigmoid(g(s))``)
is optimised with Adam on the NOPG objective of that dataset, without further interaction.
Evaluation: ``eval_episodes`` greedy 1000-step episodes of ``dmc:cartpole/balance``
(dm_control's return, at most 1000).

Settings: those of Table B.5 (gamma = 0.99, action factor 20, mu_0 from 15 reset states)
except three, each measured at 3000 transitions (NOPG-D; the ``paper`` preset restores all
three):

- state bandwidths 4 times the cross-validated ones (per-dimension cross-validation picks
  bandwidths fit for one dimension, too narrow for the product kernel over five): with the
  thesis's unit factors the median return over seeds 0-4 is 476.6, with 4 it is 556.1
  (dm_control's reset data, 2000 updates);
- data with the cart started in +-0.5, so that they show the reward fall off-centre: on
  dm_control's reset data the policy drifts out of the data's narrow cart band;
- 500 updates instead of 2000: the return falls with training while NOPG's own estimate
  keeps rising (the policy exploits the kernel model where the data are thin). At 2000
  updates the median over seeds 0-4 is 861.2 on the +-0.5 data (556.1 on dm_control's).

The default measures 990.0, 865.2, 975.8, 998.7, 991.2 on seeds 0-4 (median 990.0) and 998.7,
994.3, 999.2, 981.7, 667.6 on seeds 5-9 (median 994.3). The last two settings were chosen on
seeds 0-4 and then checked on seeds 5-9, at a time when mu_0 was drawn with the run's own
seed, so that the 5 evaluation episodes started from 5 of its 15 states (then: median 978.5
and 994.6; unit factors 505.8, factor 4 714.7, 669.7 at 2000 updates on the +-0.5 data). mu_0
now has a seed of its own (``pipeline.cartpole.reset_observations``), and so do the data's
dm_control resets (with ``cart_range=0`` they were the evaluation's start states); every
figure above is measured so, and each choice still holds. Choosing the update count needed
the environment's return on the selection seeds, so it is a hyper-parameter fixed in
advance, not an offline stopping rule.

Outputs: ``metrics.csv`` (``eval/return_mean`` every ``eval_every`` updates, NOPG's own
``train/return_estimate``) and ``learning_curve.png``. Return against dataset size over
seeds, with the sweep::

    python -m pipeline.sweep recipes.nopg_cartpole --seeds 0 1 2 3 4 \\
        --vary dataset_size=100,250,500,1000,3000,10000 --out runs/nopg_cartpole_sizes
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import pandas as pd

from modules.nopg import NOPGLoss
from modules.policies import nopg_actor
from pipeline.cartpole import (
    DATA_CART_RANGE,
    ENV_NAME,
    EPISODE_STEPS,
    cartpole_random_agent,
    reset_observations,
)
from pipeline.checkpoint import seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.envs import make_env
from pipeline.errors import run_cli
from pipeline.evaluation import evaluate_policy
from pipeline.logging import plot_learning_curves
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from recipes._nopg import check_nopg_fields, optimise_policy, policy_label

RECIPE = "recipes.nopg_cartpole"


@dataclass(frozen=True)
class NOPGCartPoleConfig(RecipeConfig):
    dataset_size: int = param(3000, "Random-agent transitions.")
    max_angle_deg: float = param(3.0, "Episodes of the data are cut past this pole angle.")
    cart_range: float = param(DATA_CART_RANGE, "Data episodes start with the cart uniform "
                              "in +-cart_range (0: dm_control's +-0.1).")
    policy: Literal["deterministic", "stochastic"] = param("deterministic",
                                                          "NOPG-D or NOPG-S.")
    gamma: float = param(0.99, "Discount factor (Table B.5).")
    updates: int = param(500, "Policy updates (Table B.5: 2000; see the docstring).")
    lr: float = param(1e-2, "Adam learning rate.")
    hidden: int = param(50, "ReLU units of the policy's hidden layer.")
    state_factor: tuple[float, ...] = param((4.0, 4.0, 4.0, 4.0, 4.0), "Factors of the "
                                            "cross-validated bandwidths of (cart x, cos, sin, "
                                            "cart velocity, angular velocity).")
    action_factor: float = param(20.0, "Factor of the cross-validated action bandwidth "
                                       "(Table B.5).")
    initial_states: int = param(15, "Reset states forming mu_0 (Table B.5).")
    backend: Literal["dense", "sparse"] = param("sparse", "NOPG backend.")
    num_neighbours: int = param(50, "Neighbours per query of the sparse backend.")
    policy_samples: int = param(10, "Monte-Carlo actions per state for NOPG-S (Table B.5).")
    eval_episodes: int = param(5, "Greedy 1000-step evaluation episodes.")
    eval_every: int = param(500, "Updates between evaluations and checkpoints.")

    def validate(self) -> None:
        require(self.dataset_size >= 2, f"dataset_size must be >= 2, got {self.dataset_size}")
        require(self.max_angle_deg > 0, f"max_angle_deg must be > 0, got {self.max_angle_deg}")
        check_nopg_fields(self, counts=("initial_states", "eval_episodes"), state_dims=5)


PRESETS: dict[str, dict] = {
    "smoke": dict(dataset_size=200, updates=20, eval_every=10, eval_episodes=1),
    "default": {},
    "paper": dict(cart_range=0.0, updates=2000, state_factor=(1.0, 1.0, 1.0, 1.0, 1.0)),
}


def train(config: NOPGCartPoleConfig, run: Run) -> pd.DataFrame:
    """Optimise the policy on the dataset, evaluate, log and checkpoint; return the metrics."""
    out = prepare_run_dir(run, RECIPE)
    seed_everything(config.seed)
    data = cartpole_random_agent(config.dataset_size, seed=config.seed,
                                 max_angle_deg=config.max_angle_deg,
                                 cart_range=config.cart_range)
    actor, greedy = nopg_actor(5, 1, hidden=config.hidden, max_action=1.0,
                               stochastic=config.policy == "stochastic")
    loss = NOPGLoss(actor, gamma=config.gamma,
                    initial_states=reset_observations(config.initial_states, config.seed),
                    state_factor=config.state_factor, action_factor=config.action_factor,
                    backend=config.backend, num_neighbours=config.num_neighbours,
                    policy_samples=config.policy_samples, seed=config.seed)
    eval_env = make_env(ENV_NAME)
    optimise_policy(config, loss, actor, data,
                    evaluate=lambda: evaluate_policy(eval_env, greedy,
                                                     episodes=config.eval_episodes,
                                                     max_steps=EPISODE_STEPS, seed=config.seed),
                    out=out, run=run, desc="nopg_cartpole")
    label = policy_label(config)
    plot_learning_curves([[out / METRICS_FILE]], "eval/return_mean",
                         out_png=out / "learning_curve.png", labels=[label],
                         title=f"{label} on cart-pole balance, {config.dataset_size} "
                               "random-agent transitions")
    return pd.read_csv(out / METRICS_FILE)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(NOPGCartPoleConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/nopg_cartpole")
    metrics = train(run.config, run)
    print(f"1000-step return on {ENV_NAME}: {metrics['eval/return_mean'].iloc[-1]:.1f} "
          f"(mean of {run.config.eval_episodes}) after {int(metrics['step'].iloc[-1])} updates "
          f"on {run.config.dataset_size} random transitions "
          f"({metrics['time/update_s'].iloc[-1]:.4f} s per update); outputs in {run.out}")
    return metrics


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
