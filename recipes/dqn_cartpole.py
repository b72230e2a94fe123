"""DQN on dm_control cart-pole swing-up with discretised actions: the value-based baseline.

TorchRL's own pieces, wired by the shared pipeline: ``DQNLoss`` (double DQN, Huber loss,
target network copied every ``target_update_interval`` updates), a ``Collector`` with an
epsilon-greedy ``QValueActor``, and a uniform ``TensorDictReplayBuffer``. The continuous force
of ``dmc:cartpole/swingup`` is discretised into ``num_actions`` evenly spaced values, and each
action is repeated ``frame_skip`` physics steps (dm_control sums the rewards, so the return is
still out of 1000). Every ``eval_every`` frames the greedy policy is evaluated on
``eval_episodes`` episodes from fixed initial states and a checkpoint is written.

Run ``python -m recipes.dqn_cartpole --help`` for every option; ``--preset smoke`` runs in
well under a minute.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import pandas as pd
import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate

from modules.dqn import build_dqn
from pipeline.checkpoint import seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.envs import make_env
from pipeline.errors import run_cli
from pipeline.evaluation import evaluate_policy
from pipeline.logging import plot_learning_curves
from pipeline.online import require_schedule, train_online
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from pipeline.updates import gradient_step

RECIPE = "recipes.dqn_cartpole"
EVAL_SEED_OFFSET = 1_000_003
EVAL_MAX_STEPS = 10_000  # a cap only: dm_control ends its episodes after 1000 physics steps


@dataclass(frozen=True)
class DQNCartpoleConfig(RecipeConfig):
    env: str = param("dmc:cartpole/swingup", "Environment name (see pipeline.envs).")
    num_actions: int = param(5, "Evenly spaced force values, endpoints included.")
    frame_skip: int = param(4, "Physics steps per action (rewards are summed).")
    num_frames: int = param(50_000, "Environment decisions collected in total.")
    frames_per_batch: int = param(10, "Decisions per collector batch.")
    updates_per_batch: int = param(10, "Gradient updates after each collector batch.")
    init_random_frames: int = param(5_000, "Decisions taken uniformly at random first.")
    buffer_size: int = param(100_000, "Replay buffer capacity (transitions).")
    batch_size: int = param(256, "Transitions per gradient update.")
    hidden_sizes: tuple[int, ...] = param((256, 256), "Hidden layer widths of the Q-network.")
    lr: float = param(5e-4, "Adam learning rate.")
    gamma: float = param(0.99, "Discount factor.")
    double_dqn: bool = param(True, "Select the target action with the online network.")
    target_update_interval: int = param(500, "Gradient updates between target-network copies.")
    max_grad_norm: float = param(10.0, "Gradient-norm clipping threshold.")
    eps_init: float = param(1.0, "Initial epsilon of the epsilon-greedy behaviour policy.")
    eps_end: float = param(0.05, "Final epsilon.")
    eps_decay_frames: int = param(25_000, "Decisions over which epsilon decays linearly.")
    eval_every: int = param(5_000, "Decisions between evaluations and checkpoints.")
    eval_episodes: int = param(5, "Greedy evaluation episodes (fixed initial states).")

    def validate(self) -> None:
        require(self.num_actions >= 2, f"num_actions must be >= 2, got {self.num_actions}")
        for name in ("frame_skip", "num_frames", "frames_per_batch",
                     "updates_per_batch", "buffer_size", "batch_size", "target_update_interval",
                     "eps_decay_frames", "eval_every", "eval_episodes"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        require(self.init_random_frames >= 0, "init_random_frames must be >= 0")
        require(all(h >= 1 for h in self.hidden_sizes), "hidden_sizes must be positive")
        require(self.lr > 0, f"lr must be > 0, got {self.lr}")
        require(0 < self.gamma < 1, f"gamma must be in (0, 1), got {self.gamma}")
        require(self.max_grad_norm > 0, "max_grad_norm must be > 0")
        require(0 <= self.eps_end <= self.eps_init <= 1,
                f"need 0 <= eps_end <= eps_init <= 1, got {self.eps_end}, {self.eps_init}")
        require_schedule(self)


PRESETS: dict[str, dict] = {
    "smoke": dict(num_frames=2_000, init_random_frames=500, buffer_size=2_000, batch_size=32,
                  hidden_sizes=(64, 64), updates_per_batch=2, eps_decay_frames=1_000,
                  eval_every=1_000, eval_episodes=1, target_update_interval=100),
    "default": {},
    "paper": dict(num_frames=200_000, eps_decay_frames=100_000, eval_every=10_000,
                  eval_episodes=10),
}


def build_agent(config: DQNCartpoleConfig, env) -> tuple[DQNLoss, TensorDictSequential]:
    """The DQN loss (online and target Q-networks) and the epsilon-greedy behaviour policy."""
    loss, actor = build_dqn(env.observation_spec["observation"].shape[-1], env.action_spec,
                            config.hidden_sizes, gamma=config.gamma,
                            double_dqn=config.double_dqn, loss_function="smooth_l1")
    explore = EGreedyModule(env.action_spec, eps_init=config.eps_init, eps_end=config.eps_end,
                            annealing_num_steps=config.eps_decay_frames)
    return loss, TensorDictSequential(actor, explore)


def train(config: DQNCartpoleConfig, run: Run) -> pd.DataFrame:
    """Train, evaluate, log and checkpoint; return the metrics table."""
    out = prepare_run_dir(run, RECIPE)
    seed_everything(config.seed)
    env = make_env(config.env, seed=config.seed, discrete_actions=config.num_actions,
                   frame_skip=config.frame_skip)
    eval_env = make_env(config.env, discrete_actions=config.num_actions,
                        frame_skip=config.frame_skip)
    loss, policy = build_agent(config, env)
    explore = cast(EGreedyModule, policy[-1])
    target_updater = HardUpdate(loss, value_network_update_interval=1)
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size),
                                    batch_size=config.batch_size)
    update = gradient_step(loss, buffer.sample, [(optimizer, 1)], log_keys=("loss",),
                           max_grad_norm=config.max_grad_norm, after_step=target_updater.step,
                           after_step_every=config.target_update_interval)
    train_online(env, policy, buffer, update,
                 objects={"loss": loss, "policy": policy, "optimizer": optimizer,
                          "buffer": buffer},
                 num_frames=config.num_frames, frames_per_batch=config.frames_per_batch,
                 updates_per_batch=config.updates_per_batch,
                 init_random_frames=config.init_random_frames, eval_every=config.eval_every,
                 evaluate=lambda: evaluate_policy(eval_env, policy, episodes=config.eval_episodes,
                                                  max_steps=EVAL_MAX_STEPS,
                                                  seed=config.seed + EVAL_SEED_OFFSET),
                 seed=config.seed, out=out, run=run, desc="dqn_cartpole",
                 after_batch=explore.step,
                 row_extras=lambda: {"train/epsilon": float(explore.eps)})
    plot_learning_curves([[out / METRICS_FILE]], "eval/return_mean",
                         out_png=out / "learning_curve.png", labels=["DQN"],
                         title=f"DQN on {config.env}")
    return pd.read_csv(out / METRICS_FILE)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(DQNCartpoleConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/dqn_cartpole")
    metrics = train(run.config, run)
    final = metrics["eval/return_mean"].iloc[-1]
    print(f"final greedy return {final:.1f} (best {metrics['eval/return_mean'].max():.1f}) "
          f"after {int(metrics['step'].iloc[-1])} frames in "
          f"{metrics['time/elapsed_s'].iloc[-1]:.0f} s; outputs in {run.out}")
    return metrics


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
