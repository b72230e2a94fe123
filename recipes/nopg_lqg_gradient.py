r"""NOPG gradient analysis on the LQG (thesis section 5.3.3, figures 5.3 and 5.4).

Bias, variance, mean squared error and direction of off-policy gradient estimates against
the exact gradient of the LQG of appendix B.3.1 (``pipeline.lqg``), (a) against the dataset
size at a fixed off-policiness ``size_sweep_alpha`` and (b) against the off-policiness
``alpha`` at a fixed size ``alpha_sweep_size``. Behaviour data: 50-step episodes from
:math:`s_0 = [-1, -1]` of :math:`a = \mathrm{diag}(\theta_\beta) s + \sigma\epsilon`,
:math:`\theta_\beta = (1 - \alpha)\theta + \alpha\theta'` (alpha = 0: on-policy), always
stochastic (``policy_std``, the thesis' Sigma = I), ``num_datasets`` independent datasets
per setting. The policy is :math:`\theta = [-0.6, -0.8]`, :math:`\theta' = [-0.35, -0.5]`.

Estimators of :math:`\nabla_\theta J` (all on the same datasets):

- ``nopg_d``: NOPG with the deterministic policy :math:`a = \mathrm{diag}(\theta) s`, the
  gradient of the NOPG return estimate :math:`\hat J = \varepsilon_0^\top \Lambda^{-1} r`
  (``modules.nopg.NOPGLoss``, initial-state set :math:`\{s_0\}`); compared with the exact
  gradient of the deterministic policy (``policy_std = 0``).
- ``nopg_s``: NOPG with the Gaussian policy :math:`\mathcal{N}(\mathrm{diag}(\theta) s,
  \sigma^2 I)` (``ProbabilisticActor``; Monte-Carlo actions, or the Gaussian closed form with
  ``nopg_s_closed_form``); compared with the exact gradient of that stochastic policy.
- ``gpomdp_is``, ``gpomdp_nis``, ``gpomdp_bis``, ``gpomdp_bnis``: G(PO)MDP with path-wise
  importance sampling (eq. 5.3): plain, normalised (self-normalised per step), plain with
  the variance-minimising per-step baseline, and normalised with that baseline (the
  thesis' G(PO)MDP+N and G(PO)MDP+BN are ``nis`` and ``bnis``); see ``modules.gpomdp``.
  The behaviour policy is known exactly. Compared with the stochastic exact gradient.

Per estimator and setting, over the datasets' estimates :math:`g_1 \dots g_N` and the exact
:math:`g^*`: ``bias`` :math:`\|\bar g - g^*\|`, ``variance`` :math:`\mathrm{tr}\,
\mathrm{Cov}(g)` (population, ``ddof=0``, so ``mse = bias^2 + variance`` exactly), ``mse``
:math:`\frac1N\sum_i \|g_i - g^*\|^2` and ``cosine`` :math:`\frac1N\sum_i \cos(g_i, g^*)`.

Bandwidths: per dimension by leave-one-out cross-validation (``modules.kernels``) times
``state_factor``, ``action_factor``, ``next_state_factor`` (the last only matters with
``next_state_samples > 1``). Appendix B.3.1 gives no bandwidths for the LQG; section 5.3.3
(bandwidth analysis) says they were kept fixed over the sample and off-policy analyses, so by
default (``bandwidths = "pilot"``) they are cross-validated on ``pilot_datasets`` pilot
datasets of ``pilot_size`` samples at ``size_sweep_alpha`` (own seeds, never evaluated),
the per-dimension median taken, and held fixed for every setting; ``"per_dataset"``
cross-validates on each dataset instead (slow: several seconds per dataset at n = 1000).
A single cross-validation on trajectory data is noisy (state bandwidths from 0.18 to 0.47
over six pilot datasets of 1000 samples), hence the median.

The default factors (state 1, action 1.5) come from a calibration of NOPG-D on datasets
disjoint from the evaluated ones (run seeds 100-102, six datasets per setting) over state
factors 0.8-1.25 and action factors 1-2 at (n, alpha) = (250, 0.5), (1000, 0.5),
(2000, 0.5), (1000, 0), (1000, 1): a wider action kernel lowers the variance at small n
(mean MSE at n = 250: 54 with factor 1, 28 with 1.5, 21 with 2) and raises the bias off
policy (alpha = 1: 12.5, 21, 37); 1.5 keeps the mean cosine above 0.98 in every setting.

Outputs in ``--out``: ``metrics.csv`` (one row per setting: ``step`` = setting index,
``sweep`` 0 = size sweep, 1 = alpha sweep, ``size``, ``alpha``, ``ESTIMATOR/STAT``,
``time/...``), ``gradients.csv`` (every estimate), ``gradient_stats.csv`` (long form with 95%
bootstrap percentile intervals over datasets, as the thesis computed its intervals),
``gradient_vs_size.png``, ``gradient_vs_alpha.png``, ``config.json`` and ``checkpoint.pt``
(the finished settings; ``--resume`` skips them and ends with the same files).

Run ``python -m recipes.nopg_lqg_gradient --help`` for every option.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import IndependentNormal

from modules.gpomdp import gpomdp_gradient, split_episodes
from modules.kernels import cross_validated_bandwidth
from modules.nopg import Bandwidths, NOPGLoss, select_bandwidths
from pipeline.checkpoint import load_checkpoint, save_checkpoint, seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.errors import run_cli
from pipeline.logging import CSVLogger, progress, read_metrics
from pipeline.lqg import (
    OPTIMIZATION_THETA,
    LQGParams,
    behaviour_theta,
    exact_gradient,
    lqg_behaviour_dataset,
    lqg_matrices,
)
from pipeline.run_dir import CHECKPOINT_FILE, METRICS_FILE, prepare_run_dir

RECIPE = "recipes.nopg_lqg_gradient"
ESTIMATORS = ("nopg_d", "nopg_s", "gpomdp_is", "gpomdp_nis", "gpomdp_bis", "gpomdp_bnis")
LABELS = {"nopg_d": "NOPG-D", "nopg_s": "NOPG-S", "gpomdp_is": "G(PO)MDP+IS",
          "gpomdp_nis": "G(PO)MDP+N", "gpomdp_bis": "G(PO)MDP+B", "gpomdp_bnis": "G(PO)MDP+BN"}
STOCHASTIC = {name: name != "nopg_d" for name in ESTIMATORS}  # target: stochastic gradient?
GPOMDP_VARIANTS = {"gpomdp_is": (False, False), "gpomdp_nis": (True, False),
                   "gpomdp_bis": (False, True), "gpomdp_bnis": (True, True)}  # (norm, baseline)
STATS = ("bias", "variance", "mse", "cosine")
SIZE_SWEEP, ALPHA_SWEEP = 0, 1
PILOT_DATASET = -1  # dataset index of the first pilot (bandwidth) dataset: never evaluated
SETTING_KEYS = ("step", "sweep", "size", "alpha")
GRADIENTS_FILE = "gradients.csv"
STATS_FILE = "gradient_stats.csv"


@dataclass(frozen=True)
class NOPGLQGGradientConfig(RecipeConfig):
    sizes: tuple[int, ...] = param((250, 500, 1000, 2000),
                                   "Dataset sizes (transitions) of the size sweep.")
    size_sweep_alpha: float = param(0.5, "Off-policiness alpha of the size sweep.")
    alphas: tuple[float, ...] = param((0.0, 0.25, 0.5, 0.75, 1.0),
                                      "Off-policiness values of the alpha sweep (0: on-policy).")
    alpha_sweep_size: int = param(1000, "Dataset size of the alpha sweep.")
    num_datasets: int = param(20, "Independent datasets per setting.")
    policy_std: float = param(1.0, "Noise scale of the behaviour, NOPG-S and G(PO)MDP policies "
                                   "(times the thesis' Sigma = I).")
    bandwidths: Literal["pilot", "per_dataset"] = param(
        "pilot", "Cross-validate the bandwidths once on a pilot dataset (fixed, as in the "
                 "thesis) or on every dataset.")
    pilot_size: int = param(1000, "Transitions of each pilot dataset (bandwidths='pilot').")
    pilot_datasets: int = param(5, "Pilot datasets; the bandwidths are the per-dimension "
                                   "median of their cross-validated ones.")
    state_factor: float = param(1.0, "Factor on the cross-validated state bandwidths (psi).")
    action_factor: float = param(1.5, "Factor on the cross-validated action bandwidths.")
    next_state_factor: float = param(1.0, "Factor on the cross-validated next-state "
                                          "bandwidths (phi).")
    next_state_samples: int = param(1, "Samples of each next-state kernel phi (1: its mean, "
                                       "so next_state_factor has no effect).")
    backend: Literal["dense", "sparse"] = param("dense", "NOPGLoss backend.")
    num_neighbours: int = param(100, "Neighbours per query of the sparse backend.")
    nopg_s_closed_form: bool = param(False, "NOPG-S: integrate the action kernel against the "
                                            "Gaussian policy in closed form instead of "
                                            "Monte-Carlo actions.")
    nopg_s_policy_samples: int = param(8, "NOPG-S: Monte-Carlo actions per state.")
    bootstrap_resamples: int = param(1000, "Bootstrap resamples of the datasets for the "
                                           "95 percent intervals of gradient_stats.csv.")

    def validate(self) -> None:
        horizon = LQGParams().horizon
        require(len(self.sizes) >= 1 and len(self.alphas) >= 1,
                "sizes and alphas need at least one value each")
        for size in (*self.sizes, self.alpha_sweep_size, self.pilot_size):
            require(size >= 2 * horizon and size % horizon == 0,
                    f"dataset sizes must be multiples of the {horizon}-step episodes with at "
                    f"least two episodes, got {size}")
        require(list(self.sizes) == sorted(set(self.sizes)), "sizes must be increasing")
        require(list(self.alphas) == sorted(set(self.alphas)), "alphas must be increasing")
        for alpha in (*self.alphas, self.size_sweep_alpha):
            require(0.0 <= alpha <= 1.0, f"alpha must be in [0, 1], got {alpha}")
        require(self.num_datasets >= 2, f"num_datasets must be >= 2, got {self.num_datasets}")
        require(self.policy_std > 0, f"policy_std must be > 0, got {self.policy_std}")
        for name in ("state_factor", "action_factor", "next_state_factor"):
            value = getattr(self, name)
            require(value > 0 and math.isfinite(value), f"{name} must be > 0, got {value}")
        for name in ("pilot_datasets", "next_state_samples", "num_neighbours",
                     "nopg_s_policy_samples",
                     "bootstrap_resamples"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")


PRESETS: dict[str, dict] = {
    "smoke": dict(sizes=(100, 200), alphas=(0.0, 0.5, 1.0), size_sweep_alpha=0.5,
                  alpha_sweep_size=200, num_datasets=3, pilot_size=200, pilot_datasets=2,
                  nopg_s_policy_samples=4,
                  bootstrap_resamples=50),
    "default": {},
    "paper": dict(num_datasets=1000, bootstrap_resamples=10_000),
}


@dataclass(frozen=True)
class Setting:
    """One point of a sweep."""

    index: int
    sweep: int
    size: int
    alpha: float


def settings(config: NOPGLQGGradientConfig) -> list[Setting]:
    """The size sweep, then the alpha sweep (a point in both is computed once, logged twice)."""
    points = [(SIZE_SWEEP, size, config.size_sweep_alpha) for size in config.sizes]
    points += [(ALPHA_SWEEP, config.alpha_sweep_size, alpha) for alpha in config.alphas]
    return [Setting(i, sweep, size, float(alpha)) for i, (sweep, size, alpha) in
            enumerate(points)]


def dataset_seed(seed: int, size: int, alpha: float, dataset: int) -> int:
    """A seed per dataset, from the run seed and the dataset's identity (not its order)."""
    kind, index = (0, dataset) if dataset >= 0 else (1, -dataset)  # evaluated or pilot
    key = [seed % 2**32, size, int(round(alpha * 1_000_000)), kind, index]
    return int(np.random.SeedSequence(key).generate_state(1, dtype=np.uint64)[0] >> 1)


def behaviour_dataset(config: NOPGLQGGradientConfig, size: int, alpha: float,
                      dataset: int) -> TensorDict:
    generator = torch.Generator().manual_seed(dataset_seed(config.seed, size, alpha, dataset))
    return lqg_behaviour_dataset(size, alpha, LQGParams(), policy_std=config.policy_std,
                                 generator=generator)


def choose_bandwidths(config: NOPGLQGGradientConfig, data: TensorDict) -> Bandwidths:
    return select_bandwidths(data["observation"], data["action"], data["next", "observation"],
                             state_factor=config.state_factor,
                             action_factor=config.action_factor,
                             next_state_factor=config.next_state_factor)


def pilot_bandwidths(config: NOPGLQGGradientConfig) -> Bandwidths:
    """The per-dimension median of the bandwidths cross-validated on the pilot datasets.

    Times the factors. The pilot datasets (``pilot_datasets`` of ``pilot_size`` samples at
    ``size_sweep_alpha``) have dataset indices -1, -2, ..., never evaluated. One
    cross-validation on trajectory data varies by a factor of two from dataset to dataset;
    the median of a few is stable enough for the factors to mean the same at every seed.
    With ``next_state_samples = 1`` the next-state kernel is never evaluated (its mean is
    used), so its cross-validation is skipped and the state bandwidths stand in for it.
    """
    spaces: dict[str, NestedKey] = {"state": "observation", "action": "action"}
    if config.next_state_samples > 1:
        spaces["next_state"] = ("next", "observation")
    chosen: dict[str, list[torch.Tensor]] = {space: [] for space in spaces}
    for pilot in range(config.pilot_datasets):
        data = behaviour_dataset(config, config.pilot_size, config.size_sweep_alpha,
                                 PILOT_DATASET - pilot)
        for space, key in spaces.items():  # as select_bandwidths does, one space at a time
            generator = torch.Generator().manual_seed(0)
            chosen[space].append(cross_validated_bandwidth(data[key], generator=generator))
    median = {space: torch.stack(values).median(0).values for space, values in chosen.items()}
    return Bandwidths(state=median["state"] * config.state_factor,
                      action=median["action"] * config.action_factor,
                      next_state=median.get("next_state", median["state"])
                      * config.next_state_factor)


class LinearGain(torch.nn.Module):
    r"""The mean of the LQG policy, :math:`\mathrm{diag}(\theta) s`, with an optional scale."""

    def __init__(self, theta: Sequence[float], scale: Sequence[float] | None = None) -> None:
        super().__init__()
        self.theta = torch.nn.Parameter(torch.tensor(theta, dtype=torch.float64))
        self.scale = None if scale is None else torch.tensor(scale, dtype=torch.float64)

    def forward(self, observation: torch.Tensor):
        loc = observation * self.theta
        return loc if self.scale is None else (loc, self.scale.expand_as(loc))


def policy_scale(config: NOPGLQGGradientConfig) -> list[float]:
    """Per-dimension standard deviation ``policy_std * diag(Sigma)`` (Sigma must be diagonal)."""
    sigma = lqg_matrices(LQGParams()).sigma
    if not torch.equal(sigma, torch.diag(sigma.diagonal())):
        raise ValueError("the recipe's Gaussian policy needs a diagonal Sigma")
    return (config.policy_std * sigma.diagonal()).tolist()


def nopg_gradient(config: NOPGLQGGradientConfig, data: TensorDict, bandwidths: Bandwidths, *,
                  stochastic: bool, seed: int) -> torch.Tensor:
    """The gradient of the NOPG return estimate w.r.t. theta, ``[d]`` float64."""
    if stochastic:
        net = LinearGain(OPTIMIZATION_THETA, policy_scale(config))
        module = TensorDictModule(net, ["observation"], ["loc", "scale"])
        actor = ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                                   distribution_class=IndependentNormal)
    else:
        net = LinearGain(OPTIMIZATION_THETA)
        actor = TensorDictModule(net, ["observation"], ["action"])
    s0 = torch.tensor([LQGParams().s0], dtype=torch.float64)
    loss = NOPGLoss(actor, gamma=LQGParams().gamma, initial_states=s0, bandwidths=bandwidths,
                    backend=config.backend, num_neighbours=config.num_neighbours,
                    policy_samples=config.nopg_s_policy_samples,
                    next_state_samples=config.next_state_samples,
                    gaussian_closed_form=stochastic and config.nopg_s_closed_form, seed=seed)
    torch.manual_seed(seed)  # the Monte-Carlo actions of NOPG-S
    loss(data)["loss_objective"].backward()
    grad = net.theta.grad
    assert grad is not None  # the objective depends on theta
    return -grad.detach().clone()


def gaussian_policy_terms(data: TensorDict, theta: torch.Tensor, theta_behaviour: torch.Tensor,
                          scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Per-step scores :math:`\nabla_\theta\log\pi_\theta` ``[n, d]`` and log-ratios ``[n]``.

    :math:`\pi_\theta(a|s) = \mathcal{N}(a; \mathrm{diag}(\theta)s, \mathrm{diag}(scale)^2)`,
    the behaviour the same with ``theta_behaviour``; scores by forward-mode autograd.
    """
    obs = data["observation"].to(torch.float64)
    act = data["action"].to(torch.float64)

    def log_prob(gain: torch.Tensor) -> torch.Tensor:
        dist = torch.distributions.Normal(obs * gain, scale)
        return dist.log_prob(act).sum(-1)  # [n]

    scores = torch.func.jacfwd(log_prob)(theta)  # [n, d], one forward pass per parameter
    return scores, log_prob(theta) - log_prob(theta_behaviour)


def gpomdp_gradients(config: NOPGLQGGradientConfig, data: TensorDict,
                     alpha: float) -> dict[str, torch.Tensor]:
    """The four G(PO)MDP estimates on one dataset (the behaviour policy is known)."""
    theta = torch.tensor(OPTIMIZATION_THETA, dtype=torch.float64)
    scale = torch.tensor(policy_scale(config), dtype=torch.float64)
    scores, log_ratios = gaussian_policy_terms(data, theta, behaviour_theta(alpha), scale)
    rewards, scores, log_ratios, mask = split_episodes(
        data["episode"], data["next", "reward"].squeeze(-1).to(torch.float64), scores,
        log_ratios)
    return {name: gpomdp_gradient(rewards, scores, log_ratios, gamma=LQGParams().gamma,
                                  mask=mask, normalised=normalised, baseline=baseline)
            for name, (normalised, baseline) in GPOMDP_VARIANTS.items()}


def estimate_gradients(config: NOPGLQGGradientConfig, data: TensorDict, alpha: float,
                       bandwidths: Bandwidths | None, seed: int) -> dict[str, torch.Tensor]:
    """Every estimator's gradient on one dataset, ``{name: [d]}``."""
    if bandwidths is None:
        bandwidths = choose_bandwidths(config, data)
    return {"nopg_d": nopg_gradient(config, data, bandwidths, stochastic=False, seed=seed),
            "nopg_s": nopg_gradient(config, data, bandwidths, stochastic=True, seed=seed),
            **gpomdp_gradients(config, data, alpha)}


def exact_gradients(config: NOPGLQGGradientConfig) -> dict[bool, torch.Tensor]:
    """``{stochastic: exact gradient}`` at theta."""
    params = LQGParams()
    return {False: exact_gradient(OPTIMIZATION_THETA, params, policy_std=0.0),
            True: exact_gradient(OPTIMIZATION_THETA, params, policy_std=config.policy_std)}


def gradient_statistics(estimates: np.ndarray, exact: np.ndarray) -> dict[str, float]:
    """Bias norm, variance (trace, ddof 0), MSE and mean cosine of ``estimates [N, d]``."""
    mean = estimates.mean(0)
    errors = estimates - exact
    norms = np.linalg.norm(estimates, axis=1) * np.linalg.norm(exact)
    return {"bias": float(np.linalg.norm(mean - exact)),
            "variance": float(((estimates - mean) ** 2).sum(1).mean()),
            "mse": float((errors**2).sum(1).mean()),
            "cosine": float((estimates @ exact / norms).mean())}


def bootstrap_intervals(estimates: np.ndarray, exact: np.ndarray, resamples: int,
                        seed: int) -> dict[str, tuple[float, float]]:
    """95% percentile bootstrap intervals of :func:`gradient_statistics` over the datasets."""
    rng = np.random.default_rng(seed)
    n = estimates.shape[0]
    draws = {stat: np.empty(resamples) for stat in STATS}
    for b in range(resamples):
        stats = gradient_statistics(estimates[rng.integers(0, n, n)], exact)
        for stat in STATS:
            draws[stat][b] = stats[stat]
    return {stat: (float(np.quantile(v, 0.025)), float(np.quantile(v, 0.975)))
            for stat, v in draws.items()}


def run_analysis(config: NOPGLQGGradientConfig, run: Run) -> pd.DataFrame:
    """Compute every setting (skipping those a resumed run finished); return the metrics."""
    out = prepare_run_dir(run, RECIPE)
    seed_everything(config.seed)
    points = settings(config)
    counters: dict[str, Any] = {"settings_done": 0, "elapsed_s": 0.0, "gradients": []}
    if run.resume:
        counters = load_checkpoint(out / CHECKPOINT_FILE, {})
    else:
        save_checkpoint(out / CHECKPOINT_FILE, {}, counters)
    logger = CSVLogger(out / METRICS_FILE,
                       resume_step=counters["settings_done"] - 1 if run.resume else None)
    start = time.perf_counter() - counters["elapsed_s"]  # the pilot's time counts too
    exact = exact_gradients(config)
    remaining = points[counters["settings_done"]:]
    bandwidths = (pilot_bandwidths(config) if config.bandwidths == "pilot" and remaining
                  else None)
    rows: list[dict] = list(counters["gradients"])
    bar = progress(total=len(points), enabled=run.progress, desc="nopg_lqg_gradient")
    bar.update(counters["settings_done"])
    for point in remaining:
        setting_start = time.perf_counter()
        estimates = _setting_estimates(config, point, bandwidths, rows)
        rows.extend({"step": point.index, "sweep": point.sweep, "size": point.size,
                     "alpha": point.alpha, **row} for row in estimates)
        metrics: dict[str, float] = {"sweep": point.sweep, "size": point.size,
                                     "alpha": point.alpha}
        for name in ESTIMATORS:
            stats = gradient_statistics(_matrix(estimates, name), exact[STOCHASTIC[name]].numpy())
            metrics.update({f"{name}/{stat}": value for stat, value in stats.items()})
        metrics["time/setting_s"] = time.perf_counter() - setting_start
        metrics["time/elapsed_s"] = time.perf_counter() - start
        logger.log(point.index, metrics)
        counters = {"settings_done": point.index + 1, "elapsed_s": metrics["time/elapsed_s"],
                    "gradients": rows}
        save_checkpoint(out / CHECKPOINT_FILE, {}, counters)
        bar.update(1)
    bar.close()
    logger.close()
    gradients = pd.DataFrame(rows)
    gradients.to_csv(out / GRADIENTS_FILE, index=False)
    stats = long_form_statistics(config, gradients, exact)
    stats.to_csv(out / STATS_FILE, index=False)
    plot_sweeps(stats, out)
    return read_metrics(out / METRICS_FILE)


def _setting_estimates(config: NOPGLQGGradientConfig, point: Setting,
                       bandwidths: Bandwidths | None, done: list[dict]) -> list[dict]:
    """Per-dataset estimates of one setting (reused from ``done`` if computed before)."""
    same = [row for row in done if row["size"] == point.size and row["alpha"] == point.alpha]
    if same:
        first = min(row["step"] for row in same)
        return [{k: v for k, v in row.items() if k not in SETTING_KEYS}
                for row in same if row["step"] == first]
    estimates = []
    for k in range(config.num_datasets):
        data = behaviour_dataset(config, point.size, point.alpha, k)
        seed = dataset_seed(config.seed, point.size, point.alpha, k)
        grads = estimate_gradients(config, data, point.alpha, bandwidths, seed)
        for name, grad in grads.items():
            estimates.append({"dataset": k, "estimator": name,
                              **{f"grad_{i}": float(g) for i, g in enumerate(grad)}})
    return estimates


def _matrix(estimates: list[dict], name: str) -> np.ndarray:
    """The estimates of one estimator as ``[N, d]``, in dataset order."""
    chosen = sorted((row for row in estimates if row["estimator"] == name),
                    key=lambda row: row["dataset"])
    columns = sorted(k for k in chosen[0] if k.startswith("grad_"))
    return np.array([[row[c] for c in columns] for row in chosen])


def long_form_statistics(config: NOPGLQGGradientConfig, gradients: pd.DataFrame,
                         exact: dict[bool, torch.Tensor]) -> pd.DataFrame:
    """One row per setting and estimator: the statistics and their bootstrap intervals."""
    records = []
    for (step, name), group in gradients.groupby(["step", "estimator"], sort=True):
        estimates = _matrix(group.to_dict("records"), name)
        target = exact[STOCHASTIC[name]].numpy()
        stats = gradient_statistics(estimates, target)
        intervals = bootstrap_intervals(estimates, target, config.bootstrap_resamples,
                                        seed=config.seed + int(step))
        first = group.iloc[0]
        record = {"step": int(step), "sweep": int(first["sweep"]), "size": int(first["size"]),
                  "alpha": float(first["alpha"]), "estimator": name,
                  "num_datasets": len(estimates)}
        for stat in STATS:
            record[stat] = stats[stat]
            record[f"{stat}_low"], record[f"{stat}_high"] = intervals[stat]
        records.append(record)
    return pd.DataFrame(records)


def plot_sweeps(stats: pd.DataFrame, out: Path) -> list[Path]:
    """Figures 5.3 and 5.4: bias, variance, MSE and cosine vs size and vs alpha."""
    from matplotlib.figure import Figure  # imported here: matplotlib is slow to import
    from matplotlib.ticker import NullLocator

    paths = []
    for sweep, x, filename in ((SIZE_SWEEP, "size", "gradient_vs_size.png"),
                               (ALPHA_SWEEP, "alpha", "gradient_vs_alpha.png")):
        part = stats[stats["sweep"] == sweep]
        fig = Figure(figsize=(16, 4.2))  # fixed margins: a layout engine costs seconds here
        axes = fig.subplots(1, len(STATS))
        fig.subplots_adjust(left=0.04, right=0.99, bottom=0.13, top=0.85, wspace=0.25)
        for ax, stat in zip(axes, STATS, strict=True):
            log_y = stat != "cosine"
            for name in ESTIMATORS:
                rows = part[part["estimator"] == name].sort_values(x)
                (line,) = ax.plot(rows[x], rows[stat], marker="o", label=LABELS[name])
                ax.fill_between(rows[x], rows[f"{stat}_low"], rows[f"{stat}_high"],
                                color=line.get_color(), alpha=0.15)
            if log_y:
                # a bootstrap interval of a few datasets can reach 0: crop the bands below
                positive = part[stat][part[stat] > 0]
                ax.set_yscale("log")
                if len(positive):
                    ax.set_ylim(bottom=0.2 * positive.min())
            if x == "size":
                ax.set_xscale("log")
                ax.set_xticks(sorted(part["size"].unique()))
                ax.set_xticklabels([str(v) for v in sorted(part["size"].unique())])
                ax.xaxis.set_minor_locator(NullLocator())
            ax.set_xlabel("dataset size" if x == "size" else "alpha (off-policiness)")
            ax.set_title(stat)
            ax.grid(alpha=0.3)
        axes[-1].legend(fontsize=8)
        title = ("against the dataset size" if x == "size" else "against the off-policiness")
        fig.suptitle(f"LQG gradient estimates {title} (95% bootstrap intervals)")
        fig.savefig(out / filename, format="png", dpi=110)
        paths.append(out / filename)
    return paths


def headline(config: NOPGLQGGradientConfig, metrics: pd.DataFrame) -> str:
    """NOPG-D's cosine at (alpha_sweep_size, size_sweep_alpha) and every MSE at each size."""
    sizes = metrics[metrics["sweep"] == SIZE_SWEEP]
    lines = []
    centre = metrics[(metrics["size"] == config.alpha_sweep_size)
                     & (metrics["alpha"] == config.size_sweep_alpha)]
    if len(centre):
        row = centre.iloc[0]
        lines.append(f"NOPG-D mean cosine {row['nopg_d/cosine']:.4f} at n={int(row['size'])}, "
                     f"alpha={row['alpha']:g} over {config.num_datasets} datasets")
    lines.append(f"MSE vs size at alpha={config.size_sweep_alpha:g}:")
    for _, row in sizes.iterrows():
        cells = ", ".join(f"{LABELS[name]} {row[f'{name}/mse']:.4g}" for name in ESTIMATORS)
        lines.append(f"  n={int(row['size'])}: {cells}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(NOPGLQGGradientConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/nopg_lqg_gradient")
    metrics = run_analysis(run.config, run)
    print(headline(run.config, metrics))
    print(f"{len(metrics)} settings in {metrics['time/elapsed_s'].iloc[-1]:.0f} s; "
          f"outputs in {run.out}")
    return metrics


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
