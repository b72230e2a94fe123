"""Shared body of the ensemble-DQN recipes (recipes/odqn_acrobot.py, odqn_cartpole_sparse.py).

Not a recipe itself: the config base and the training function that DQN, bootstrapped DQN
and optimistic DQN share (thesis section 7.3, Algorithm 3, Table D.4), wired on the shared
online loop (``pipeline.online.train_online``):

- ``dqn``: TorchRL's ``DQNLoss`` (``modules.dqn.build_dqn``: one head, target network,
  epsilon-greedy decayed linearly);
- ``bdqn``: ``modules.bdqn.BDQNLoss`` on ``num_heads`` heads, a head drawn per episode;
- ``odqn``: ``modules.odqn.ODQNLoss``, head 0 the exploration head ``Q_E`` (output layer
  initialised near 0), ``num_heads - 1`` ordinary heads; per episode an ordinary head is drawn
  and acts optimistically (``argmax Q_i + Q_E``) with probability ``chi``; eta adapted at each
  target update from the KL violations (``iota_max``), or fixed with ``adaptive_eta=False``.
  Each row also logs the share of the steps since the last row taken optimistically
  (``train/optimistic_step_share``, 0 during the first ``init_random_frames``) and the mean
  return of the training episodes that ended since then, optimistic and not
  (``train/optimistic_episode_return``, ``train/head_episode_return``; an episode that ends
  within the random first steps counts as a plain one).

The ensembles are one ``modules.ensembles.EnsembleQNetwork`` (the heads in one batched call),
their replay buffer draws a Bernoulli(``mask_probability``) bootstrap mask per transition and
head on write (``pipeline.bootstrap.BootstrapMasks``), and their greedy evaluation is the
majority vote of the ordinary heads. Every ``eval_every`` steps the greedy policy plays
``eval_episodes`` episodes from fixed initial states, a row is logged and a checkpoint written
(``--resume`` continues from it). ``restore_run`` rebuilds a BDQN or ODQN run from its folder
for inspection (``recipes/odqn_heads.py``).
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pandas as pd
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, InitTracker
from torchrl.modules import EGreedyModule
from torchrl.objectives import HardUpdate

from modules.bdqn import BDQNLoss
from modules.dqn import build_dqn
from modules.ensembles import EnsembleExplorationPolicy, EnsembleQNetwork, MajorityVotePolicy
from modules.odqn import ODQNLoss
from pipeline.bootstrap import BootstrapMasks
from pipeline.checkpoint import CheckpointError, load_checkpoint, seed_everything
from pipeline.config import (
    ConfigError,
    RecipeConfig,
    Run,
    load_config,
    param,
    parse_cli,
    require,
)
from pipeline.envs import make_env
from pipeline.evaluation import evaluate_policy
from pipeline.logging import plot_learning_curves
from pipeline.online import require_schedule, train_online
from pipeline.run_dir import CHECKPOINT_FILE, METRICS_FILE, prepare_run_dir
from pipeline.updates import gradient_step

EVAL_SEED_OFFSET = 1_000_003
EVAL_MAX_STEPS = 10_000  # a cap only: the environments end their episodes earlier
LABELS = {"dqn": "DQN", "bdqn": "BDQN", "odqn": "ODQN"}
ENSEMBLE_RECIPES = ("recipes.odqn_acrobot", "recipes.odqn_cartpole_sparse")


@dataclass(frozen=True)
class EnsembleDQNConfig(RecipeConfig):
    """Fields shared by the ensemble-DQN recipes; defaults are Table D.4's Acrobot column."""

    algo: Literal["dqn", "bdqn", "odqn"] = param("odqn", "DQN, bootstrapped DQN or ODQN.")
    env: str = param("gym:Acrobot-v1", "Environment name (see pipeline.envs).")
    num_actions: int | None = param(None, "Discretise a continuous action into this many "
                                          "values (None: the env's own discrete actions).")
    frame_skip: int = param(1, "Environment steps per decision (rewards summed).")
    num_frames: int = param(250_000, "Decisions collected in total (Table D.4).")
    frames_per_batch: int = param(10, "Decisions per collector batch.")
    updates_per_batch: int = param(10, "Gradient updates after each batch (one per step).")
    init_random_frames: int = param(1_000, "Decisions taken uniformly at random first.")
    buffer_size: int = param(5_000, "Replay memory (Table D.4).")
    batch_size: int = param(32, "Transitions per update (Table D.4).")
    hidden: int = param(100, "ReLU units of each head's hidden layer (Table D.4).")
    num_heads: int = param(10, "Heads of BDQN and ODQN, Table D.4's 10 approximators (ODQN: "
                           "Q_E and 9 ordinary heads, section 7.2.2's M - 1 BDQN heads).")
    lr: float = param(1e-3, "Adam learning rate (Table D.4).")
    gamma: float = param(0.99, "Discount factor.")
    loss_function: Literal["l2", "smooth_l1"] = param("l2", "Squared error or Huber.")
    target_update_interval: int = param(600, "Updates between target-network copies "
                                             "(and eta adaptations).")
    mask_probability: float = param(0.5, "Bootstrap mask p (Table D.4).")
    chi: float = param(0.25, "ODQN: probability of an optimistic episode.")
    eta: float = param(1.0, "ODQN: initial (or fixed) optimism temperature.")
    iota_max: float = param(1.0, "ODQN: KL bound of the belief.")
    adaptive_eta: bool = param(True, "ODQN: adapt eta (eq. 7.15) or keep it fixed.")
    ensemble_epsilon: float = param(0.0, "BDQN/ODQN: epsilon-greedy on top of the heads "
                                         "(Table D.4: 0).")
    eps_init: float = param(1.0, "DQN: initial epsilon.")
    eps_end: float = param(0.05, "DQN: final epsilon.")
    eps_decay_frames: int = param(50_000, "DQN: decisions over which epsilon decays.")
    max_grad_norm: float | None = param(10.0, "Clip the gradient norm of all heads together "
                                              "at this value (None: no clipping, as in "
                                              "Table D.4, which lists none).")
    eval_every: int = param(2_500, "Decisions between evaluations (Table D.4: 3000, which "
                                   "does not divide its 250k steps).")
    eval_episodes: int = param(5, "Greedy evaluation episodes (fixed initial states).")

    def validate(self) -> None:
        for name in ("frame_skip", "num_frames", "frames_per_batch", "updates_per_batch",
                     "buffer_size", "batch_size", "hidden", "target_update_interval",
                     "eps_decay_frames", "eval_every", "eval_episodes"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        require(self.num_actions is None or self.num_actions >= 2,
                f"num_actions must be None or >= 2, got {self.num_actions}")
        require(self.num_heads >= (2 if self.algo == "odqn" else 1),
                f"num_heads must be >= 2 for odqn (Q_E and an ordinary head), got "
                f"{self.num_heads}")
        require(self.init_random_frames >= 0, "init_random_frames must be >= 0")
        require(self.lr > 0, f"lr must be > 0, got {self.lr}")
        require(self.max_grad_norm is None or self.max_grad_norm > 0,
                f"max_grad_norm must be None or > 0, got {self.max_grad_norm}")
        require(0 < self.gamma < 1, f"gamma must be in (0, 1), got {self.gamma}")
        require(0 < self.mask_probability <= 1,
                f"mask_probability must be in (0, 1], got {self.mask_probability}")
        require(0 <= self.chi <= 1, f"chi must be in [0, 1], got {self.chi}")
        require(self.eta > 0 and self.iota_max > 0, "eta and iota_max must be > 0")
        require(0 <= self.ensemble_epsilon <= 1, "ensemble_epsilon must be in [0, 1]")
        require(0 <= self.eps_end <= self.eps_init <= 1,
                f"need 0 <= eps_end <= eps_init <= 1, got {self.eps_end}, {self.eps_init}")
        require_schedule(self)


def make_ensemble_env(config: EnsembleDQNConfig, seed: int | None = None) -> EnvBase:
    """The configured env with one-hot actions and an ``is_init`` flag for the head draws."""
    env = make_env(config.env, seed=seed, discrete_actions=config.num_actions,
                   frame_skip=config.frame_skip)
    return env.append_transform(InitTracker())


def build_agent(config: EnsembleDQNConfig, env: EnvBase):
    """``(loss, behaviour policy, greedy policy, epsilon-greedy module)`` for ``config.algo``."""
    num_actions = env.action_spec.shape[-1]
    observation_dim = env.observation_spec["observation"].shape[-1]
    if config.algo == "dqn":
        loss, actor = build_dqn(observation_dim, env.action_spec, (config.hidden,),
                                gamma=config.gamma, loss_function=config.loss_function)
        explore = EGreedyModule(env.action_spec, eps_init=config.eps_init,
                                eps_end=config.eps_end,
                                annealing_num_steps=config.eps_decay_frames)
        return loss, TensorDictSequential(actor, explore), actor, explore
    optimistic = config.algo == "odqn"
    network = EnsembleQNetwork(observation_dim, num_actions, num_heads=config.num_heads,
                               hidden=(config.hidden,), exploration_head=optimistic)
    value = TensorDictModule(network, in_keys=["observation"], out_keys=["action_value"])
    if optimistic:
        loss = ODQNLoss(value, gamma=config.gamma, eta=config.eta, iota_max=config.iota_max,
                        adaptive_eta=config.adaptive_eta, loss_function=config.loss_function)
    else:
        loss = BDQNLoss(value, gamma=config.gamma, loss_function=config.loss_function)
    heads = EnsembleExplorationPolicy(exploration_head=optimistic, chi=config.chi,
                                      seed=config.seed)
    explore = EGreedyModule(env.action_spec, eps_init=config.ensemble_epsilon,
                            eps_end=config.ensemble_epsilon, annealing_num_steps=1)
    greedy = TensorDictSequential(value, MajorityVotePolicy(exploration_head=optimistic))
    return loss, TensorDictSequential(value, heads, explore), greedy, explore


def make_buffer(config: EnsembleDQNConfig) -> TensorDictReplayBuffer:
    """The replay memory; for the ensembles it draws the bootstrap masks on write."""
    masked_heads = {"dqn": 0, "bdqn": config.num_heads, "odqn": config.num_heads - 1}
    transform = (BootstrapMasks(masked_heads[config.algo], config.mask_probability,
                                seed=config.seed) if config.algo != "dqn" else None)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size),
                                  batch_size=config.batch_size, transform=transform)


def checkpointed(loss, policy, optimizer, buffer) -> dict:
    """What a run's ``checkpoint.pt`` holds, by name."""
    return {"loss": loss, "policy": policy, "optimizer": optimizer, "buffer": buffer}


@dataclass(frozen=True)
class RestoredRun:
    """A finished (or stopped) ensemble run, rebuilt from its folder."""

    config: EnsembleDQNConfig
    step: int  # decisions collected when the checkpoint was written
    loss: BDQNLoss | ODQNLoss
    value: TensorDictModule  # observation -> action_value [*B, M, A]
    greedy: TensorDictSequential  # the majority vote the run was evaluated with
    buffer: TensorDictReplayBuffer
    env: EnvBase  # the run's environment, unseeded, as its evaluation one


def restore_run(run_dir: Path) -> RestoredRun:
    """Rebuild the BDQN or ODQN run in ``run_dir`` from its ``config.json`` and
    ``checkpoint.pt``; a wrong folder raises :class:`pipeline.config.ConfigError`."""
    config_file, checkpoint = run_dir / "config.json", run_dir / CHECKPOINT_FILE
    for path in (config_file, checkpoint):
        if not path.is_file():
            raise ConfigError(f"{run_dir} holds no ensemble-DQN run: no {path.name}")
    recipe = json.loads(config_file.read_text()).get("recipe")
    if recipe not in ENSEMBLE_RECIPES:
        raise ConfigError(f"{run_dir} holds a run of {recipe}, not of "
                          f"{' or '.join(ENSEMBLE_RECIPES)}")
    importlib.import_module(recipe)  # registers the environments the recipe offers
    config = load_config(EnsembleDQNConfig, config_file)
    if config.algo == "dqn":
        raise ConfigError(f"{run_dir} holds a DQN run: one head, no ensemble to inspect")
    env = make_ensemble_env(config)
    loss, policy, greedy, _ = build_agent(config, env)
    buffer = make_buffer(config)
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)
    try:
        counters = load_checkpoint(checkpoint, checkpointed(loss, policy, optimizer, buffer))
    except CheckpointError as error:
        raise ConfigError(str(error)) from error
    return RestoredRun(config=config, step=int(counters["frames"]), loss=loss, value=greedy[0],
                       greedy=greedy, buffer=buffer, env=env)


def behaviour_stats(batch: TensorDictBase) -> dict[str, list[float]]:
    """ODQN's behaviour in a collected batch: whether each step acted optimistically, and the
    returns of the episodes that ended in it, split by their flag (``psi`` is drawn at an
    episode's first step and kept to its last)."""
    optimistic = batch["optimistic"].reshape(-1)  # [frames]
    done = batch["next", "done"].reshape(-1)  # [frames]
    returns = batch["next", "episode_reward"].reshape(-1)  # [frames]
    return {"optimistic_step_share": optimistic.float().tolist(),
            "optimistic_episode_return": returns[done & optimistic].tolist(),
            "head_episode_return": returns[done & ~optimistic].tolist()}


def train(config: EnsembleDQNConfig, run: Run, recipe: str) -> pd.DataFrame:
    """Train, evaluate, log and checkpoint; return the metrics table."""
    out = prepare_run_dir(run, recipe)
    seed_everything(config.seed)
    env = make_ensemble_env(config, seed=config.seed)
    eval_env = make_ensemble_env(config)
    loss, policy, greedy, explore = build_agent(config, env)
    # copied on the update count, which the checkpoint keeps (HardUpdate's own counter is not)
    target_updater = HardUpdate(loss, value_network_update_interval=1)
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)
    buffer = make_buffer(config)

    def update_targets() -> None:
        target_updater.step()
        if config.algo == "odqn":
            loss.adapt_eta()

    update = gradient_step(loss, buffer.sample, [(optimizer, 1)], log_keys=None,
                           max_grad_norm=config.max_grad_norm, after_step=update_targets,
                           after_step_every=config.target_update_interval)
    train_online(env, policy, buffer, update,
                 objects=checkpointed(loss, policy, optimizer, buffer),
                 num_frames=config.num_frames, frames_per_batch=config.frames_per_batch,
                 updates_per_batch=config.updates_per_batch,
                 init_random_frames=config.init_random_frames, eval_every=config.eval_every,
                 evaluate=lambda: evaluate_policy(eval_env, greedy, episodes=config.eval_episodes,
                                                  max_steps=EVAL_MAX_STEPS,
                                                  seed=config.seed + EVAL_SEED_OFFSET),
                 seed=config.seed, out=out, run=run, desc=recipe.split(".")[-1],
                 after_batch=explore.step,
                 batch_stats=behaviour_stats if config.algo == "odqn" else None,
                 row_extras=lambda: {"train/epsilon": float(explore.eps)})
    plot_learning_curves([[out / METRICS_FILE]], "eval/return_mean",
                         out_png=out / "learning_curve.png", labels=[LABELS[config.algo]],
                         title=f"{LABELS[config.algo]} on {config.env}")
    return pd.read_csv(out / METRICS_FILE)


def run_recipe(config_class: type[EnsembleDQNConfig], presets: dict[str, dict],
               argv: Sequence[str] | None, *, recipe: str, description: str,
               default_out: str) -> pd.DataFrame:
    """Parse the command line, train, print the headline figures; return the metrics."""
    run = parse_cli(config_class, presets, argv, description=description,
                    default_out=default_out)
    config = run.config
    metrics = train(config, run, recipe)
    returns = metrics["eval/return_mean"]
    print(f"{LABELS[config.algo]} on {config.env}: final greedy return {returns.iloc[-1]:.1f} "
          f"(best {returns.max():.1f}, mean over the run {returns.mean():.1f}) after "
          f"{int(metrics['step'].iloc[-1])} decisions in "
          f"{metrics['time/elapsed_s'].iloc[-1]:.0f} s; outputs in {run.out}")
    return metrics
