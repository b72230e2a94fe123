"""Offline baselines on NOPG's datasets: DDPG, TD3+BC, IQL and behaviour cloning (TorchRL's losses).

The baselines a practitioner tries first against NOPG (thesis 5.3.4), trained on exactly the
data ``recipes.nopg_cartpole`` and ``recipes.nopg_mountaincar`` train on for the same seed
(cart-pole: ``dataset_size`` random-agent transitions with the cart started in
``+-cart_range``, by default NOPG's ``pipeline.cartpole.DATA_CART_RANGE`` = 0.5; mountain
car: the seed's subset of ``demonstrations`` human demonstrations, with the Gymnasium reward
stored in them, where NOPG by default gives every step -1), without any interaction with the
environment:

- ``ddpg``: TorchRL's ``DDPGLoss`` on the fixed buffer (target actor and critic, soft
  updates). As in the thesis, its figure is the best policy found during training
  (``eval/return_best``): offline DDPG diverges, and checking every policy on the system is
  how it is used. That figure is the maximum over the evaluations of one fixed set of
  episodes, so it is biased upwards; the best policy is therefore kept and, after the last
  update, evaluated once more on ``heldout_episodes`` episodes from other initial states
  (``eval/best_heldout_return_mean``, in the last row; for every algorithm).
- ``td3bc``: ``TD3BCLoss`` (Fujimoto & Gu, 2021): TD3 with twin critics, target-policy noise
  and a delayed actor whose loss adds ``(a - a_data)^2`` with weight ``alpha`` normalised
  by the critic's scale; the target networks move with the delayed actor (``target_every``
  moves them on another schedule, which on mountain car changes nothing:
  ``results/mountaincar_td3bc_ablation.csv``), and observations are standardised by the
  data's mean and standard deviation (+1e-3), as in the paper (on mountain car, what makes
  TD3+BC work).
- ``iql``: ``IQLLoss`` (Kostrikov et al., 2022): an expectile value function, twin critics
  bootstrapped from it, and advantage-weighted regression of the actor on the data. Left
  out from the paper's locomotion settings: its reward normalisation and the cosine schedule
  of the actor's learning rate.
- ``bc``: ``BCLoss``, behaviour cloning: the policy regresses the data's actions (squared
  error), with no critic and no reward. TD3+BC without its Q term; on mountain car, how well
  imitating the demonstrators alone scores (``eval/length_mean`` shows how fast it is).

Every critic regresses with ``critic_loss`` (default the papers' squared error; TorchRL's
TD3+BC and IQL losses default to Huber). The policy is NOPG's (``modules/policies.py``: one
hidden layer of ``hidden`` ReLU units, a ``tanh`` bounded action); IQL needs a density, so it
takes NOPG-S's Gaussian head (mean ``tanh(f(s))``, standard deviation ``sigmoid(g(s))``) and
is evaluated by its mean. Critics: MLPs of ``critic_hidden`` ReLU units over (observation,
action). Evaluation: the mean return of ``eval_episodes`` greedy episodes from the first
``eval_episodes`` initial states of the NOPG recipes' evaluation (cart-pole: 1000 steps of
``dmc:cartpole/balance``, NOPG evaluates 5; mountain car: ``gym:MountainCarContinuous-v0`` to
its time limit, NOPG evaluates 20).

Outputs: ``metrics.csv`` (``eval/return_mean``, ``eval/return_best``, ``eval/length_mean`` (the
mean episode length), the last update's losses every ``eval_every`` updates;
``eval/best_heldout_return_mean`` in the last row) and
``learning_curve.png``. Return against dataset size, with the sweep::

    python -m pipeline.sweep recipes.offline_baselines --seeds 0 1 2 3 4 \\
        --vary algo=ddpg,td3bc,iql --vary dataset_size=100,300,1000,3000,10000 \\
        --out runs/offline_baselines_cartpole
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import pandas as pd
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ObservationNorm
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import DDPGLoss, IQLLoss, LossModule, SoftUpdate, TD3BCLoss

from modules.policies import behaviour_cloning_loss, nopg_actor
from pipeline.cartpole import DATA_CART_RANGE, cartpole_random_agent
from pipeline.checkpoint import seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.datasets import HUMAN_DEMOS_EPISODES, demonstration_subset, mountaincar_human_demos
from pipeline.envs import make_env
from pipeline.errors import run_cli
from pipeline.evaluation import Episodes, evaluate_episodes
from pipeline.logging import plot_learning_curves
from pipeline.offline import BestPolicy, train_offline
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from pipeline.tasks import TASK_ENVS
from pipeline.updates import gradient_step

RECIPE = "recipes.offline_baselines"
HELDOUT_SEED_OFFSET = 7_000_003  # the best policy's own episodes, apart from every other seed
NORMALISATION_EPS = 1e-3  # TD3+BC's addition to the standard deviation
OBSERVATION_DIMS = {"cartpole": 5, "mountaincar": 2}
LABELS = {"ddpg": "offline DDPG", "td3bc": "TD3+BC", "iql": "IQL", "bc": "BC"}
LOG_KEYS = {"ddpg": ("loss_actor", "loss_value", "pred_value_max"),
            "td3bc": ("loss_actor", "loss_qvalue", "bc_loss"),
            "iql": ("loss_actor", "loss_qvalue", "loss_value", "entropy"),
            "bc": ("loss_bc",)}


@dataclass(frozen=True)
class OfflineBaselinesConfig(RecipeConfig):
    algo: Literal["ddpg", "td3bc", "iql", "bc"] = param("td3bc", "Offline learner.")
    task: Literal["cartpole", "mountaincar"] = param("cartpole", "Dataset and evaluation task.")
    dataset_size: int = param(3000, "Cart-pole: random-agent transitions.")
    max_angle_deg: float = param(3.0, "Cart-pole: episodes of the data are cut past this "
                                      "pole angle.")
    cart_range: float = param(DATA_CART_RANGE, "Cart-pole: data episodes start with the "
                              "cart uniform in +-cart_range (0: dm_control's +-0.1).")
    demonstrations: int = param(2, "Mountain car: human demonstrations (the seed's subset).")
    updates: int = param(10_000, "Gradient updates.")
    batch_size: int = param(256, "Transitions per update, sampled uniformly from the data.")
    actor_lr: float = param(3e-4, "Adam learning rate of the actor.")
    critic_lr: float = param(3e-4, "Adam learning rate of the critics (and IQL's value).")
    hidden: int = param(50, "ReLU units of the policy's hidden layer (NOPG's policy).")
    critic_hidden: tuple[int, ...] = param((256, 256), "Hidden layer widths of the critics.")
    gamma: float = param(0.99, "Discount factor.")
    tau: float = param(0.005, "Soft target-update rate.")
    policy_delay: int = param(2, "TD3+BC: critic updates per actor update.")
    target_every: int | None = param(None, "Updates between soft target updates (None: with "
                                           "the actor, every policy_delay-th update for "
                                           "td3bc, every update otherwise).")
    td3bc_alpha: float = param(2.5, "TD3+BC: weight of the Q term against behaviour cloning.")
    normalize_observations: bool | None = param(
        None, "Standardise observations by the data's mean and std (+1e-3), in the data and "
              "at evaluation (None: for td3bc only, as its paper does).")
    critic_loss: Literal["l2", "smooth_l1"] = param(
        "l2", "Regression loss of the Q critics (the papers' l2; TorchRL's TD3+BC and IQL "
              "default to smooth_l1; IQL's value function keeps its expectile loss).")
    iql_expectile: float = param(0.7, "IQL: expectile of the value function.")
    iql_temperature: float = param(3.0, "IQL: inverse temperature of the advantage weights.")
    eval_episodes: int = param(5, "Greedy evaluation episodes.")
    eval_every: int = param(1000, "Updates between evaluations and checkpoints.")
    heldout_episodes: int = param(20, "Episodes, from initial states of their own, on which "
                                      "the best policy is evaluated after the last update.")

    def validate(self) -> None:
        require(self.dataset_size >= 2, f"dataset_size must be >= 2, got {self.dataset_size}")
        require(self.max_angle_deg > 0, f"max_angle_deg must be > 0, got {self.max_angle_deg}")
        require(1 <= self.demonstrations <= HUMAN_DEMOS_EPISODES,
                f"demonstrations must be in 1-{HUMAN_DEMOS_EPISODES}, got {self.demonstrations}")
        for name in ("updates", "batch_size", "hidden", "policy_delay", "eval_episodes",
                     "eval_every", "heldout_episodes"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        require(self.updates % self.eval_every == 0,
                f"updates ({self.updates}) must be a multiple of eval_every ({self.eval_every})")
        require(all(width >= 1 for width in self.critic_hidden), "critic_hidden must be positive")
        require(self.actor_lr > 0 and self.critic_lr > 0, "learning rates must be > 0")
        require(0 < self.gamma < 1, f"gamma must be in (0, 1), got {self.gamma}")
        require(0 < self.tau <= 1, f"tau must be in (0, 1], got {self.tau}")
        require(self.target_every is None or self.target_every >= 1,
                f"target_every must be None or >= 1, got {self.target_every}")
        require(self.td3bc_alpha > 0, f"td3bc_alpha must be > 0, got {self.td3bc_alpha}")
        require(0 < self.iql_expectile < 1,
                f"iql_expectile must be in (0, 1), got {self.iql_expectile}")
        require(self.iql_temperature > 0,
                f"iql_temperature must be > 0, got {self.iql_temperature}")


PRESETS: dict[str, dict] = {
    "smoke": dict(dataset_size=300, updates=40, eval_every=20, batch_size=32,
                  critic_hidden=(32, 32), eval_episodes=1, heldout_episodes=1),
    "default": {},
    "paper": dict(updates=100_000, eval_every=5000),
}


def load_data(config: OfflineBaselinesConfig) -> TensorDict:
    """The dataset the NOPG recipe of ``config.task`` trains on for ``config.seed``."""
    if config.task == "cartpole":
        return cartpole_random_agent(config.dataset_size, seed=config.seed,
                                     max_angle_deg=config.max_angle_deg,
                                     cart_range=config.cart_range)
    return mountaincar_human_demos(demonstration_subset(config.demonstrations, config.seed))


def normalizes_observations(config: OfflineBaselinesConfig) -> bool:
    """Whether ``config`` standardises observations (by default TD3+BC only)."""
    if config.normalize_observations is None:
        return config.algo == "td3bc"
    return config.normalize_observations


def observation_norm(data: TensorDict) -> ObservationNorm:
    """``obs -> (obs - mean) / (std + 1e-3)`` with the data's per-dimension mean and std."""
    observation = data["observation"]  # [n, D]
    return ObservationNorm(loc=observation.mean(0),
                           scale=observation.std(0) + NORMALISATION_EPS,
                           in_keys=["observation"], standard_normal=True)


def normalized(data: TensorDict, norm: ObservationNorm) -> TensorDict:
    """``data`` with ``observation`` and ``("next", "observation")`` standardised by ``norm``."""
    data = data.clone()
    norm(data)
    norm(data["next"])
    return data


def critic(config: OfflineBaselinesConfig, in_keys: list[str], in_features: int) -> ValueOperator:
    """An MLP critic ``[B, in_features] -> [B, 1]`` reading ``in_keys`` (concatenated)."""
    return ValueOperator(MLP(in_features=in_features, out_features=1,
                             num_cells=list(config.critic_hidden),
                             activation_class=torch.nn.ReLU), in_keys=in_keys)


def build_loss(config: OfflineBaselinesConfig) -> tuple[LossModule, torch.nn.Module]:
    """The TorchRL loss of ``config.algo`` (its networks inside) and the greedy policy."""
    obs_dim = OBSERVATION_DIMS[config.task]
    actor, greedy = nopg_actor(obs_dim, 1, hidden=config.hidden, max_action=1.0,
                               stochastic=config.algo == "iql")
    if config.algo == "bc":
        return behaviour_cloning_loss(actor), greedy
    q_value = critic(config, ["observation", "action"], obs_dim + 1)
    if config.algo == "ddpg":
        loss = DDPGLoss(actor, q_value, delay_actor=True, delay_value=True,
                        loss_function=config.critic_loss)
    elif config.algo == "td3bc":
        loss = TD3BCLoss(actor, q_value, bounds=(-1.0, 1.0), alpha=config.td3bc_alpha,
                         loss_function=config.critic_loss)
    else:
        loss = IQLLoss(actor, q_value, critic(config, ["observation"], obs_dim),
                       expectile=config.iql_expectile, temperature=config.iql_temperature,
                       loss_function=config.critic_loss)
    loss.make_value_estimator(gamma=config.gamma)
    return loss, greedy


def actor_interval(config: OfflineBaselinesConfig) -> int:
    """Updates between actor steps: TD3+BC's ``policy_delay``, 1 for DDPG and IQL."""
    return config.policy_delay if config.algo == "td3bc" else 1


def target_interval(config: OfflineBaselinesConfig) -> int:
    """Updates between soft target updates: ``target_every``, by default with the actor."""
    return actor_interval(config) if config.target_every is None else config.target_every


def evaluation_env(env_name: str, norm: ObservationNorm | None) -> EnvBase:
    """The evaluation environment, standardising observations as the data were."""
    env = make_env(env_name)
    if norm is not None:
        env.append_transform(norm.clone())
    return env


def train(config: OfflineBaselinesConfig, run: Run) -> pd.DataFrame:
    """Train on the fixed dataset, evaluate, log and checkpoint; return the metrics."""
    out = prepare_run_dir(run, RECIPE)
    seed_everything(config.seed)
    data = load_data(config)
    norm = observation_norm(data) if normalizes_observations(config) else None
    if norm is not None:
        data = normalized(data, norm)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]),
                                    batch_size=config.batch_size)
    buffer.extend(data)
    loss, greedy = build_loss(config)
    actor_params = list(loss.actor_network_params.values(True, True))
    actor_ids = {id(p) for p in actor_params}
    critic_params = [p for p in loss.parameters() if id(p) not in actor_ids]
    actor_optimizer = torch.optim.Adam(actor_params, lr=config.actor_lr)
    objects: dict[str, object] = {"loss": loss, "actor_optimizer": actor_optimizer}
    optimizers = [(actor_optimizer, actor_interval(config))]
    after_step = None
    if critic_params:  # every learner but BC
        critic_optimizer = torch.optim.Adam(critic_params, lr=config.critic_lr)
        objects["critic_optimizer"] = critic_optimizer
        optimizers.insert(0, (critic_optimizer, 1))
        after_step = SoftUpdate(loss, tau=config.tau).step
    update = gradient_step(loss, buffer.sample, optimizers, log_keys=LOG_KEYS[config.algo],
                           after_step=after_step, after_step_every=target_interval(config))
    env_name, max_steps = TASK_ENVS[config.task]
    eval_env = evaluation_env(env_name, norm)

    def evaluate(policy: torch.nn.Module, episodes: int, seed: int) -> Episodes:
        return evaluate_episodes(eval_env, policy, episodes=episodes, max_steps=max_steps,
                                 seed=seed)

    train_offline(update, objects=objects, updates=config.updates, eval_every=config.eval_every,
                  evaluate=lambda: evaluate(greedy, config.eval_episodes, config.seed),
                  out=out, run=run, desc=f"{config.algo}_{config.task}",
                  best_policy=BestPolicy(greedy, lambda best: evaluate(
                      best, config.heldout_episodes,
                      config.seed + HELDOUT_SEED_OFFSET).returns))
    plot_learning_curves([[out / METRICS_FILE]], "eval/return_mean",
                         out_png=out / "learning_curve.png", labels=[LABELS[config.algo]],
                         title=f"{LABELS[config.algo]} on {config.task}, {data.shape[0]} "
                               "offline transitions")
    return pd.read_csv(out / METRICS_FILE)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(OfflineBaselinesConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/offline_baselines")
    metrics = train(run.config, run)
    config = run.config
    last = metrics.iloc[-1]
    print(f"{LABELS[config.algo]} on {config.task}: return {last['eval/return_mean']:.1f} after "
          f"{int(last['step'])} updates, best during training {last['eval/return_best']:.1f} "
          f"(mean of {config.eval_episodes} episodes), the best policy on "
          f"{config.heldout_episodes} other episodes {last['eval/best_heldout_return_mean']:.1f} "
          f"({last['time/update_s'] * 1e3:.2f} ms per update); outputs in {run.out}")
    return metrics


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
