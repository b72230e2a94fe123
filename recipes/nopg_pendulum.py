"""NOPG-D / NOPG-S on the swing-up pendulum from a fixed dataset (thesis section 5.3.4).

The policy (one hidden layer of 50 ReLU units, action ``2 tanh(f(s))``; NOPG-S adds
``sigma = sigmoid(g(s))``) is optimised with Adam on the NOPG objective of one offline dataset
of Gymnasium's ``Pendulum-v1``, without any interaction, then evaluated on 500-step episodes
from the bottom (theta = pi, theta_dot = 0). Datasets (``pipeline.pendulum``):

- ``grid``: the uniform grid of Table B.2, ``dataset_size = 2 k^2`` (k values of theta and of
  theta_dot, torques {-2, 2}); its bandwidths are ``grid_bandwidth_scale`` times the grid
  spacing in each dimension (cos theta, sin theta, theta_dot, torque);
- ``random``: the random agent (two-Gaussian torques, episodes starting upright); bandwidths
  by cross-validation times ``state_factor`` / ``action_factor`` (Table B.4).

Outputs: ``metrics.csv`` (``eval/return_mean`` every ``eval_every`` updates, NOPG's own
``train/return_estimate``), ``learning_curve.png`` and ``phase_portrait.png``: NOPG's value
estimate V(s) and state-visitation estimate over (theta, theta_dot) before and after the
optimisation (figure 5.5). Return against dataset size over seeds, with the sweep::

    python -m pipeline.sweep recipes.nopg_pendulum --seeds 0 1 2 3 4 \\
        --vary dataset_size=200,450,800,1800,3200 --out runs/nopg_pendulum_sizes
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import pandas as pd
import torch
from tensordict import TensorDict

from modules.kernels import cross_validated_bandwidth
from modules.nopg import Bandwidths, NOPGLoss
from modules.policies import nopg_actor
from pipeline.checkpoint import seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.envs import make_env
from pipeline.errors import run_cli
from pipeline.evaluation import evaluate_policy
from pipeline.logging import plot_learning_curves
from pipeline.pendulum import (
    BOTTOM_OBSERVATION,
    ENV_NAME,
    pendulum_random_agent,
    pendulum_uniform_grid,
)
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from recipes._nopg import check_nopg_fields, optimise_policy, policy_label

RECIPE = "recipes.nopg_pendulum"
EVAL_STEPS = 500
MAX_TORQUE = 2.0


@dataclass(frozen=True)
class NOPGPendulumConfig(RecipeConfig):
    dataset: Literal["grid", "random"] = param("grid", "Uniform grid or random-agent data.")
    dataset_size: int = param(450, "Transitions; 2 k^2 for the grid (450 = 15 x 15 x 2).")
    policy: Literal["deterministic", "stochastic"] = param("deterministic",
                                                          "NOPG-D or NOPG-S.")
    gamma: float = param(0.97, "Discount factor (Table B.3).")
    updates: int = param(1500, "Policy updates (Table B.3).")
    lr: float = param(1e-2, "Adam learning rate.")
    hidden: int = param(50, "ReLU units of the policy's hidden layer.")
    grid_bandwidth_scale: float = param(0.5, "Grid data: bandwidths as multiples of the "
                                             "grid spacing in every dimension.")
    state_factor: tuple[float, ...] = param((1.0, 1.0, 1.0), "Random data: factors of the "
                                            "cross-validated state bandwidths (Table B.4).")
    action_factor: float = param(25.0, "Random data: factor of the cross-validated action "
                                       "bandwidth (Table B.4).")
    backend: Literal["dense", "sparse"] = param("dense", "NOPG backend.")
    num_neighbours: int = param(50, "Neighbours per query of the sparse backend.")
    policy_samples: int = param(15, "Monte-Carlo actions per state for NOPG-S (Table B.3).")
    eval_every: int = param(250, "Updates between evaluations and checkpoints.")

    def validate(self) -> None:
        check_nopg_fields(self, state_dims=3)
        require(self.grid_bandwidth_scale > 0,
                f"grid_bandwidth_scale must be > 0, got {self.grid_bandwidth_scale}")
        require(self.dataset_size >= 2, f"dataset_size must be >= 2, got {self.dataset_size}")
        if self.dataset == "grid":
            # k >= 3 angles: with 2 the grid's two angles coincide and its spacing is 0
            k = math.isqrt(self.dataset_size // 2)
            require(self.dataset_size == 2 * k * k and k >= 3,
                    f"a grid dataset has 2 k^2 transitions with k >= 3 (18, 32, ..., 200, 450, "
                    f"800, ...), got {self.dataset_size}")


PRESETS: dict[str, dict] = {
    "smoke": dict(dataset_size=50, updates=20, eval_every=10),
    "default": {},
    "paper": {},
}


def make_dataset(config: NOPGPendulumConfig) -> tuple[TensorDict, Bandwidths]:
    """The offline dataset and the kernel bandwidths chosen for it."""
    if config.dataset == "grid":
        k = math.isqrt(config.dataset_size // 2)
        data = pendulum_uniform_grid(k, k)
        angle_step = 2 * math.pi / (k - 1)
        chord = 2 * math.sin(angle_step / 2)  # spacing of (cos, sin) between grid angles
        scale = config.grid_bandwidth_scale
        state = torch.tensor([chord, chord, 16.0 / (k - 1)], dtype=torch.float64) * scale
        action = torch.tensor([2 * MAX_TORQUE], dtype=torch.float64) * scale
        return data, Bandwidths(state=state, action=action, next_state=state)
    data = pendulum_random_agent(config.dataset_size, seed=config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    state = cross_validated_bandwidth(data["observation"], generator=generator)
    state = state * torch.tensor(config.state_factor, dtype=torch.float64)
    action = cross_validated_bandwidth(data["action"], generator=generator) * config.action_factor
    return data, Bandwidths(state=state, action=action, next_state=state)


def train(config: NOPGPendulumConfig, run: Run) -> pd.DataFrame:
    """Optimise the policy on the dataset, evaluate, log and checkpoint; return the metrics."""
    out = prepare_run_dir(run, RECIPE)
    seed_everything(config.seed)
    data, bandwidths = make_dataset(config)
    actor, greedy = nopg_actor(3, 1, hidden=config.hidden, max_action=MAX_TORQUE,
                               stochastic=config.policy == "stochastic")
    loss = NOPGLoss(actor, gamma=config.gamma, initial_states=torch.tensor([BOTTOM_OBSERVATION]),
                    bandwidths=bandwidths, backend=config.backend,
                    num_neighbours=config.num_neighbours, policy_samples=config.policy_samples,
                    seed=config.seed)
    eval_env = make_env(ENV_NAME, max_episode_steps=EVAL_STEPS)
    initial = _portrait_values(loss, data)  # a resumed run's actor still has its initial weights
    optimise_policy(config, loss, actor, data,
                    evaluate=lambda: evaluate_policy(eval_env, greedy, episodes=1,
                                                     max_steps=EVAL_STEPS, seed=config.seed),
                    out=out, run=run, desc="nopg_pendulum")
    label = policy_label(config)
    plot_learning_curves([[out / METRICS_FILE]], "eval/return_mean",
                         out_png=out / "learning_curve.png", labels=[label],
                         title=f"{label} on pendulum, {config.dataset} data, "
                               f"n={config.dataset_size}")
    _plot_phase_portraits(initial, _portrait_values(loss, data), out / "phase_portrait.png")
    return pd.read_csv(out / METRICS_FILE)


def _portrait_values(loss: NOPGLoss, data: TensorDict, resolution: int = 60) -> dict:
    """V(s) and the state-visitation estimate on a (theta, theta_dot) grid, for figure 5.5."""
    theta = torch.linspace(-math.pi, math.pi, resolution)
    theta_dot = torch.linspace(-8.0, 8.0, resolution)
    th, thd = torch.meshgrid(theta, theta_dot, indexing="xy")  # [R, R], rows: theta_dot
    states = torch.stack([th.cos(), th.sin(), thd], dim=-1).reshape(-1, 3)  # [R^2, 3]
    with torch.no_grad():
        result = loss(data)
        value = loss.value(states, result["q"]).reshape(resolution, resolution)
        visits = loss.state_visitation(states, result["mu"]).reshape(resolution, resolution)
    return {"theta": theta, "theta_dot": theta_dot, "value": value, "visits": visits}


def _plot_phase_portraits(before: dict, after: dict, path) -> None:
    from matplotlib.figure import Figure

    panels = [("before", before), ("after", after)]
    fig = Figure(figsize=(9, 3.8 * len(panels)), layout="constrained")
    axes = fig.subplots(len(panels), 2, squeeze=False)
    extent = (-math.pi, math.pi, -8.0, 8.0)
    for row, (label, values) in enumerate(panels):
        for col, (name, key) in enumerate([("value V(s)", "value"),
                                           ("state visitation", "visits")]):
            ax = axes[row][col]
            image = ax.imshow(values[key].numpy(), origin="lower", extent=extent,
                              aspect="auto", cmap="viridis")
            ax.set_title(f"{name}, {label} optimisation")
            ax.set_xlabel("theta")
            ax.set_ylabel("theta_dot")
            fig.colorbar(image, ax=ax)
    fig.savefig(path, dpi=110)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(NOPGPendulumConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/nopg_pendulum")
    metrics = train(run.config, run)
    print(f"500-step return from the bottom: {metrics['eval/return_mean'].iloc[-1]:.1f} after "
          f"{int(metrics['step'].iloc[-1])} updates ({metrics['time/update_s'].iloc[-1]:.4f} s "
          f"per update); outputs in {run.out}")
    return metrics


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
