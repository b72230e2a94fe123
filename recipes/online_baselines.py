"""Online TD3 and SAC on NOPG's tasks: the online baselines of NOPG's cart-pole and mountain car.

NOPG learns cart-pole balance from at most 3000 random transitions (``recipes.nopg_cartpole``)
and the mountain car from two human demonstrations (``recipes.nopg_mountaincar``), with no
further interaction; this recipe gives the online methods' greedy return against the number
of environment steps they collected, so the two can be read off the same x-axis. TorchRL's
own pieces, wired by the shared pipeline: ``TD3Loss`` or ``SACLoss`` (twin Q-networks and
their targets, updated with ``SoftUpdate``), a ``Collector`` and a uniform
``TensorDictReplayBuffer``. Tasks (``task``): ``cartpole``, ``dmc:cartpole/balance`` (force
in [-1, 1], 1000-step episodes, return at most 1000), and ``mountaincar``,
``gym:MountainCarContinuous-v0`` (force in [-1, 1], 100 at the goal less 0.1 a^2 per step,
episodes end at the goal or after 999 steps).

Settings: the first ``init_random_frames`` steps take uniformly random actions, then every
batch of ``frames_per_batch`` steps is followed by ``updates_per_batch`` gradient updates (one
per step by default). The policy is NOPG's: one hidden layer of ``hidden`` ReLU units and a
force ``tanh(f(s))``; TD3 explores with noise on it (``exploration``: Gaussian noise of std
``exploration_noise``, or TorchRL's Ornstein-Uhlenbeck process ``x += ou_theta (0 - x) ou_dt +
exploration_noise sqrt(ou_dt) W``, restarted every episode and correlated over about
``1 / (ou_theta ou_dt)`` steps: forces that keep their sign long enough to build the mountain
car's swing) and steps its actor, and with it the target networks, every ``policy_delay`` critic
updates (target-policy smoothing at TorchRL's defaults); SAC's actor is the same network with
a second head for the scale of a tanh-squashed Gaussian whose mean action ``tanh(loc)`` is
evaluated, and learns its entropy weight alpha (TorchRL's defaults: alpha 1 at first, target
entropy -1). The critics are MLPs of ``critic_hidden`` ReLU units on (observation, action). Every
``eval_every`` steps the greedy policy is evaluated on ``eval_episodes`` episodes from fixed
initial states and a checkpoint is written (``--resume`` continues from it). The collector
starts a new episode at every evaluation: on cart-pole a multiple of 1000 for ``eval_every``
keeps these segments aligned with the episodes, on the mountain car an episode still running
there is cut (its transitions stay in the buffer, without a terminal flag).

Outputs: ``metrics.csv`` (per evaluation: ``eval/return_mean``, ``eval/return_std``, the
training losses, SAC's alpha and the finished training episodes' return since the last row,
updates, time) and ``learning_curve.png``. Both methods over seeds, with the sweep::

    python -m pipeline.sweep recipes.online_baselines --seeds 0 1 2 --vary algo=td3,sac \\
        --vary task=cartpole,mountaincar --out runs/online_baselines

and TD3 on the mountain car with correlated noise (``--exploration ou --exploration-noise 0.5
--ou-dt 0.1``).

Run ``python -m recipes.online_baselines --help`` for every option; ``--preset smoke`` runs in
well under a minute.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, cast

import pandas as pd
import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    NormalParamExtractor,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, InitTracker
from torchrl.modules import (
    MLP,
    AdditiveGaussianModule,
    OrnsteinUhlenbeckProcessModule,
    ProbabilisticActor,
    ValueOperator,
)
from torchrl.modules.distributions import TanhNormal
from torchrl.objectives import LossModule, SACLoss, SoftUpdate, TD3Loss

from modules.policies import TanhPolicy
from pipeline.checkpoint import seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.envs import make_env
from pipeline.errors import run_cli
from pipeline.evaluation import evaluate_policy
from pipeline.logging import plot_learning_curves
from pipeline.online import require_schedule, train_online
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from pipeline.tasks import TASK_ENVS

RECIPE = "recipes.online_baselines"
EVAL_SEED_OFFSET = 1_000_003
MAX_ACTION = 1.0  # both tasks' force bounds are [-1, 1]
LABELS = {"td3": "TD3", "sac": "SAC"}


@dataclass(frozen=True)
class OnlineBaselinesConfig(RecipeConfig):
    algo: Literal["td3", "sac"] = param("td3", "TD3 (TorchRL's TD3Loss) or SAC (SACLoss).")
    task: Literal["cartpole", "mountaincar"] = param("cartpole", "dmc:cartpole/balance or "
                                                     "gym:MountainCarContinuous-v0.")
    num_frames: int = param(50_000, "Environment steps collected in total.")
    frames_per_batch: int = param(10, "Steps per collector batch.")
    updates_per_batch: int = param(10, "Gradient updates after each collector batch.")
    init_random_frames: int = param(5_000, "Steps taken with uniformly random actions first.")
    buffer_size: int = param(100_000, "Replay buffer capacity (transitions).")
    batch_size: int = param(256, "Transitions per gradient update.")
    lr: float = param(3e-4, "Adam learning rate of the actor, the critics and SAC's alpha.")
    hidden: int = param(50, "ReLU units of the policy's hidden layer (NOPG's policy).")
    critic_hidden: tuple[int, ...] = param((256, 256), "Hidden layer widths of each critic.")
    loss_function: Literal["l2", "smooth_l1"] = param(
        "l2", "Critic regression loss (the TD3 and SAC papers' l2; TorchRL's default is "
              "smooth_l1).")
    gamma: float = param(0.99, "Discount factor.")
    tau: float = param(0.005, "Polyak factor of the target networks, moved after every "
                              "update (TD3: after every actor update).")
    exploration: Literal["gaussian", "ou"] = param(
        "gaussian", "TD3: noise on the collected actions, independent Gaussian or a "
                    "time-correlated Ornstein-Uhlenbeck process (restarted every episode).")
    exploration_noise: float = param(0.1, "TD3: std of the Gaussian noise, or the OU process's "
                                          "sigma (actions clipped to [-1, 1]).")
    ou_theta: float = param(0.15, "TD3 with OU noise: the pull of the noise back to 0 "
                                  "(TorchRL's default).")
    ou_dt: float = param(0.01, "TD3 with OU noise: its time step; the noise decorrelates over "
                               "about 1 / (ou_theta ou_dt) steps (TorchRL's default).")
    policy_delay: int = param(2, "TD3: critic updates per actor update.")
    eval_every: int = param(5_000, "Steps between evaluations and checkpoints.")
    eval_episodes: int = param(5, "Greedy evaluation episodes (fixed initial states).")

    def validate(self) -> None:
        for name in ("num_frames", "frames_per_batch", "updates_per_batch", "buffer_size",
                     "batch_size", "hidden", "policy_delay", "eval_every", "eval_episodes"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        require(len(self.critic_hidden) >= 1 and min(self.critic_hidden) >= 1,
                f"critic_hidden needs positive widths, got {self.critic_hidden}")
        require(self.init_random_frames >= 0, "init_random_frames must be >= 0")
        require(self.init_random_frames % self.frames_per_batch == 0,
                f"init_random_frames ({self.init_random_frames}) must be a multiple of "
                f"frames_per_batch ({self.frames_per_batch})")
        require(self.lr > 0, f"lr must be > 0, got {self.lr}")
        require(0 < self.gamma < 1, f"gamma must be in (0, 1), got {self.gamma}")
        require(0 < self.tau <= 1, f"tau must be in (0, 1], got {self.tau}")
        require(self.exploration_noise >= 0, "exploration_noise must be >= 0")
        require(self.ou_theta > 0 and self.ou_dt > 0, "ou_theta and ou_dt must be > 0")
        require(self.algo == "td3" or self.exploration == "gaussian",
                "exploration='ou' is TD3's: SAC explores by sampling its own policy")
        require_schedule(self)


PRESETS: dict[str, dict] = {
    "smoke": dict(num_frames=2_000, init_random_frames=500, buffer_size=2_000, batch_size=64,
                  critic_hidden=(64, 64), updates_per_batch=2, eval_every=1_000,
                  eval_episodes=1),
    "default": {},
    "paper": dict(num_frames=100_000),
}

Update = Callable[[TensorDictBase, int], dict[str, float]]


@dataclass
class Agent:
    """The loss (actor, twin critics, targets), the collector's behaviour policy, the greedy
    policy that is evaluated, the optimisers, and one gradient update of them all."""

    loss: LossModule
    policy: TensorDictModuleBase
    greedy: TensorDictModuleBase
    optimizers: Mapping[str, torch.optim.Optimizer]
    update: Update  # (sample [batch_size], update number from 1) -> the losses' values
    target_every: int  # the target networks move on the updates whose number it divides


def build_agent(config: OnlineBaselinesConfig, env: EnvBase) -> Agent:
    """TD3 or SAC with NOPG's policy network and ``critic_hidden`` critics."""
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    critic = ValueOperator(MLP(in_features=obs_dim + act_dim, out_features=1,
                               num_cells=list(config.critic_hidden),
                               activation_class=torch.nn.ReLU),
                           in_keys=["observation", "action"])
    build = _build_td3 if config.algo == "td3" else _build_sac
    return build(config, env, critic, obs_dim, act_dim)


def _build_td3(config: OnlineBaselinesConfig, env: EnvBase, critic: ValueOperator, obs_dim: int,
               act_dim: int) -> Agent:
    actor = TensorDictModule(TanhPolicy(obs_dim, act_dim, config.hidden, MAX_ACTION,
                                        stochastic=False), ["observation"], ["action"])
    loss = TD3Loss(actor, critic, action_spec=env.action_spec,
                   loss_function=config.loss_function)
    loss.make_value_estimator(gamma=config.gamma)
    optimizers = {"actor": _adam(loss.actor_network_params, config),
                  "critic": _adam(loss.qvalue_network_params, config)}
    # Constant noise (no annealing); actions projected on the spec.
    noise = (AdditiveGaussianModule(env.action_spec, sigma_init=config.exploration_noise,
                                    sigma_end=config.exploration_noise)
             if config.exploration == "gaussian" else
             OrnsteinUhlenbeckProcessModule(env.action_spec, eps_init=1.0, eps_end=1.0,
                                            sigma=config.exploration_noise,
                                            theta=config.ou_theta, dt=config.ou_dt))

    def update(sample: TensorDictBase, number: int) -> dict[str, float]:
        loss_qvalue, _ = loss.value_loss(sample)
        _step(optimizers["critic"], loss_qvalue)
        values = {"loss_qvalue": loss_qvalue.item()}
        if number % config.policy_delay == 0:
            loss_actor, _ = loss.actor_loss(sample)
            _step(optimizers["actor"], loss_actor)
            values["loss_actor"] = loss_actor.item()
        return values

    return Agent(loss, TensorDictSequential(actor, noise), actor, optimizers, update,
                 target_every=config.policy_delay)


def _build_sac(config: OnlineBaselinesConfig, env: EnvBase, critic: ValueOperator, obs_dim: int,
               act_dim: int) -> Agent:
    net = torch.nn.Sequential(torch.nn.Linear(obs_dim, config.hidden), torch.nn.ReLU(),
                              torch.nn.Linear(config.hidden, 2 * act_dim),
                              NormalParamExtractor())  # [B, 2 act_dim] -> loc, scale [B, act_dim]
    actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]),
                               in_keys=["loc", "scale"], out_keys=["action"],
                               spec=env.action_spec, distribution_class=TanhNormal,
                               distribution_kwargs={"low": -MAX_ACTION, "high": MAX_ACTION})
    loss = SACLoss(actor, critic, action_spec=env.action_spec,
                   loss_function=config.loss_function)
    loss.make_value_estimator(gamma=config.gamma)
    optimizers = {"actor": _adam(loss.actor_network_params, config),
                  "critic": _adam(loss.qvalue_network_params, config),
                  "alpha": torch.optim.Adam([loss.log_alpha], lr=config.lr)}

    def update(sample: TensorDictBase, number: int) -> dict[str, float]:
        # Each loss reaches only its own parameters (the actor's sees detached critics, the
        # critics' targets are computed without gradients), so one backward serves all three.
        losses = loss(sample)
        for optimizer in optimizers.values():
            optimizer.zero_grad()
        (losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]).backward()
        for optimizer in optimizers.values():
            optimizer.step()
        return {"loss_actor": losses["loss_actor"].item(),
                "loss_qvalue": losses["loss_qvalue"].item(), "alpha": losses["alpha"].item()}

    return Agent(loss, actor, actor, optimizers, update, target_every=1)


def _adam(params: TensorDictBase, config: OnlineBaselinesConfig) -> torch.optim.Adam:
    leaves = cast(Iterable[torch.Tensor], params.values(True, True))  # every leaf a tensor
    return torch.optim.Adam(leaves, lr=config.lr)


def _step(optimizer: torch.optim.Optimizer, loss_value: torch.Tensor) -> None:
    optimizer.zero_grad()
    loss_value.backward()
    optimizer.step()


def training_env(config: OnlineBaselinesConfig) -> EnvBase:
    """The task's env for the collector, seeded; with the ``is_init`` flag that restarts the
    OU noise at every episode's first step when TD3 explores with it."""
    env = make_env(TASK_ENVS[config.task][0], seed=config.seed)
    if config.exploration == "ou":
        env.append_transform(InitTracker())
    return env


def train(config: OnlineBaselinesConfig, run: Run) -> pd.DataFrame:
    """Train, evaluate, log and checkpoint; return the metrics table."""
    out = prepare_run_dir(run, RECIPE)
    seed_everything(config.seed)
    env_name, episode_steps = TASK_ENVS[config.task]
    env = training_env(config)
    eval_env = make_env(env_name)
    agent = build_agent(config, env)
    target_updater = SoftUpdate(agent.loss, tau=config.tau)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size),
                                    batch_size=config.batch_size)

    def update(number: int) -> dict[str, float]:
        values = agent.update(buffer.sample(), number)
        if number % agent.target_every == 0:
            target_updater.step()
        return values

    train_online(env, agent.policy, buffer, update,
                 objects={"loss": agent.loss, "policy": agent.policy, "buffer": buffer,
                          **{f"optimizer_{name}": opt for name, opt in agent.optimizers.items()}},
                 num_frames=config.num_frames, frames_per_batch=config.frames_per_batch,
                 updates_per_batch=config.updates_per_batch,
                 init_random_frames=config.init_random_frames, eval_every=config.eval_every,
                 evaluate=lambda: evaluate_policy(eval_env, agent.greedy,
                                                  episodes=config.eval_episodes,
                                                  max_steps=episode_steps,
                                                  seed=config.seed + EVAL_SEED_OFFSET),
                 seed=config.seed, out=out, run=run, desc=f"{config.algo}_{config.task}")
    label = LABELS[config.algo]
    plot_learning_curves([[out / METRICS_FILE]], "eval/return_mean",
                         out_png=out / "learning_curve.png", labels=[label],
                         title=f"{label} on {env_name}")
    return pd.read_csv(out / METRICS_FILE)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(OnlineBaselinesConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/online_baselines")
    metrics = train(run.config, run)
    final = metrics["eval/return_mean"].iloc[-1]
    print(f"{LABELS[run.config.algo]} on {run.config.task}: final greedy return {final:.1f} "
          f"(best {metrics['eval/return_mean'].max():.1f}) after "
          f"{int(metrics['step'].iloc[-1])} environment steps in "
          f"{metrics['time/elapsed_s'].iloc[-1]:.0f} s; outputs in {run.out}")
    return metrics


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
