"""NOPG benchmark: time per policy update and peak memory against the dataset size n.

For each setting (backend, n) a fresh worker process (``python -m recipes.bench_nopg --worker
SPEC RESULT``) builds ``NOPGLoss`` on a Pendulum dataset of n transitions with the thesis'
pendulum policy (a 3-50-1 ReLU MLP, tanh output scaled by 2, deterministic: NOPG-D), then:

1. times the policy-independent preparation (bandwidth cross-validation, state-kernel
   distances or nearest neighbours), which the loss caches for the dataset;
2. runs ``warmup`` policy updates, then up to ``repeats`` timed ones (forward, backward and an
   Adam step of the actor), stopping early after ``min_repeats`` once ``time_budget_s`` of
   timed updates is spent; it reports their median and interquartile range, the forward and
   backward parts, and (sparse backend) the BiCGSTAB iterations of both solves;
3. reports the peak resident memory (``ru_maxrss``) after the preparation and after the
   updates, absolute and as the increase over the idle worker (imports and actor only).

Tasks: ``pendulum`` (the datasets below, the 3-50-1 policy with torques in [-2, 2]) or
``cartpole`` (``pipeline.cartpole``'s random-agent data of ``dmc:cartpole/balance``, the 5-50-1
policy of ``recipes.nopg_cartpole`` with forces in [-1, 1]; the ``cartpole`` preset takes that
recipe's kernel settings at n = 10^4 and 10^5, on dm_control's reset data). With
``train_updates`` > 0 (cart-pole only) the worker then trains on to that many updates in all
and reports the greedy 1000-step return reached (``eval_episodes`` episodes from the reset
states of the same seed as the recipe).

Initial states: the bottom state (theta = pi, at rest; the swing-up task), or
``num_initial_states`` observations drawn from the dataset. On the random-agent datasets the
bottom state gives an initial-state weight vector eps_0 with a handful of non-zeros, and
BiCGSTAB (shadow residual = the initial residual) breaks down on ``Lambda^T mu = eps_0`` in
its first iterations, so the ``paper`` preset draws the initial states from the data.

Pendulum datasets: n = 2 k^2 is the k x k uniform grid of the thesis (two torques;
450 = 15 x 15 x 2), any other n the random-agent dataset; ``--dataset`` forces one. Datasets are
generated once into ``OUT/datasets/`` and shared by both backends.

Outputs in ``--out``: ``bench.csv`` (one row per setting, every figure), ``metrics.csv`` (step
= setting index; ``n``, ``backend`` (0 dense, 1 sparse) and ``dense/...`` or ``sparse/...``
columns), ``config.json``, ``bench_nopg.png`` (time per update against n, log-log, with the
targets) and a printed table. ``--resume`` skips the settings already done. Timings depend on
the machine's load: every row records the load average, and ``torch_threads`` (0 = torch's
default) is reported as used.

Run ``python -m recipes.bench_nopg --help`` for every option; ``--preset smoke`` takes seconds,
``default`` a few minutes, ``paper`` adds the sparse backend at n = 10^4 and 10^5, ``cartpole``
(about 15 minutes) the cart-pole rows.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import pandas as pd
import torch

from pipeline.benchmark import (
    WORKER_FLAG,
    peak_rss_mib,
    profile_call,
    run_worker_process,
    source_digest,
    timing_summary,
    worker_main,
)
from pipeline.checkpoint import load_checkpoint, save_checkpoint
from pipeline.config import RecipeConfig, Run, param, parse_cli, require, write_text_atomic
from pipeline.errors import run_cli
from pipeline.logging import CSVLogger, progress
from pipeline.run_dir import CHECKPOINT_FILE, METRICS_FILE, prepare_run_dir

RECIPE = "recipes.bench_nopg"
BENCH_FILE = "bench.csv"
PLOT_FILE = "bench_nopg.png"
BACKEND_CODES = {"dense": 0, "sparse": 1}
#: The issue's targets: seconds per update at n (either backend), and at n = 10^5 (sparse) also
#: the peak memory.
UPDATE_TARGETS_S = {800: 0.01, 3200: 0.05, 100_000: 2.0}
RSS_TARGETS_MIB = {100_000: 4096.0}
#: The thesis' swing-up starts at the bottom: theta = pi, theta_dot = 0 as (cos, sin, theta_dot).
INITIAL_STATE = (-1.0, 0.0, 0.0)
#: Observation size and action bound of each task's policy.
TASK_POLICIES = {"pendulum": (3, 2.0), "cartpole": (5, 1.0)}
PROJECT_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class BenchNOPGConfig(RecipeConfig):
    task: Literal["pendulum", "cartpole"] = param(
        "pendulum", "Datasets, policy and initial states of the pendulum swing-up or of "
                    "cart-pole balance.")
    backends: tuple[str, ...] = param(("dense", "sparse"), "Backends to run: dense, sparse.")
    dense_sizes: tuple[int, ...] = param((200, 450, 800, 1800, 3200),
                                         "Dataset sizes n for the dense backend.")
    sparse_sizes: tuple[int, ...] = param((200, 450, 800, 1800, 3200),
                                          "Dataset sizes n for the sparse backend.")
    dataset: Literal["auto", "grid", "random"] = param(
        "auto", "auto: the uniform grid where n = 2 k^2, else the random agent.")
    initial_states: Literal["bottom", "reset", "dataset"] = param(
        "bottom", "mu_0: the bottom state (pendulum swing-up), num_initial_states cart-pole "
                  "reset states (reset), or num_initial_states observations drawn from the "
                  "dataset.")
    num_initial_states: int = param(100, "Initial states drawn with initial_states=dataset.")
    num_neighbours: int = param(50, "Neighbours per query of the sparse backend (k).")
    gamma: float = param(0.97, "Discount factor.")
    state_factor: float = param(1.0, "Factor on the cross-validated state bandwidths.")
    action_factor: float = param(1.0, "Factor on the cross-validated action bandwidth.")
    solver_tol: float | None = param(None, "BiCGSTAB relative tolerance (sparse backend); "
                                           "None: NOPGLoss's default.")
    solver_max_iter: int | None = param(None, "BiCGSTAB iteration limit (sparse backend); "
                                              "None: NOPGLoss's default.")
    hidden: int = param(50, "Hidden units of the policy (one hidden ReLU layer).")
    lr: float = param(1e-2, "Adam learning rate of the policy.")
    warmup: int = param(3, "Untimed policy updates before the timed ones.")
    repeats: int = param(20, "Timed policy updates (at most).")
    min_repeats: int = param(5, "Timed updates done even past time_budget_s.")
    time_budget_s: float = param(30.0, "Timed updates stop after this much time (past "
                                       "min_repeats).")
    torch_threads: int = param(0, "torch.set_num_threads in the workers; 0 keeps torch's "
                                  "default.")
    worker_timeout_s: float = param(3600.0, "A worker running longer fails its setting.")
    train_updates: int = param(0, "Cart-pole: updates in all after which the greedy return is "
                                  "evaluated (0: no training past the timed updates).")
    eval_episodes: int = param(5, "Cart-pole: greedy 1000-step episodes of that evaluation.")
    profile: bool = param(False, "Profile one extra update per setting (cProfile and "
                                 "torch.profiler) into OUT/profiles/.")

    def validate(self) -> None:
        require(len(self.backends) >= 1 and set(self.backends) <= set(BACKEND_CODES)
                and len(set(self.backends)) == len(self.backends),
                f"backends must be distinct values of {tuple(BACKEND_CODES)}, got {self.backends}")
        sizes = self.dense_sizes + self.sparse_sizes
        require(len(sizes) >= 1, "give at least one dataset size")
        require(all(n >= 2 for n in sizes), f"dataset sizes must be >= 2, got {sizes}")
        for name in ("dense_sizes", "sparse_sizes"):
            values = getattr(self, name)
            require(len(set(values)) == len(values), f"{name} has repeated sizes: {values}")
        if self.dataset == "grid":
            require(all(_grid_side(n) is not None for n in sizes),
                    f"dataset=grid needs every n = 2 k^2 with k >= 2, got {sizes}")
        for name in ("num_initial_states", "num_neighbours", "hidden"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        require(self.min_repeats >= 2, f"min_repeats must be >= 2 (for the IQR), got "
                f"{self.min_repeats}")
        require(self.warmup >= 0, f"warmup must be >= 0, got {self.warmup}")
        require(self.min_repeats <= self.repeats, "min_repeats must be <= repeats")
        require(0 < self.gamma < 1, f"gamma must be in (0, 1), got {self.gamma}")
        for name in ("state_factor", "action_factor", "lr", "time_budget_s",
                     "worker_timeout_s"):
            require(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        require(self.solver_tol is None or self.solver_tol > 0, "solver_tol must be > 0")
        require(self.solver_max_iter is None or self.solver_max_iter >= 1,
                "solver_max_iter must be >= 1")
        require(self.torch_threads >= 0, "torch_threads must be >= 0")
        if self.task == "pendulum":
            require(self.initial_states != "reset", "initial_states=reset is cart-pole's; the "
                    "pendulum starts at the bottom (bottom) or from the data (dataset)")
            require(self.train_updates == 0, "train_updates (return reached) needs task=cartpole")
        else:
            require(self.initial_states != "bottom", "initial_states=bottom is the pendulum's; "
                    "cart-pole takes reset or dataset")
            require(self.dataset != "grid", "dataset=grid is the pendulum's grid")
        require(self.train_updates == 0 or self.train_updates >= self.warmup + self.repeats,
                f"train_updates ({self.train_updates}) must be 0 or >= warmup + repeats")
        require(self.eval_episodes >= 1, "eval_episodes must be >= 1")


PRESETS: dict[str, dict] = {
    "smoke": dict(dense_sizes=(200,), sparse_sizes=(200, 450), warmup=1, repeats=3,
                  min_repeats=3),
    "default": {},
    # The random-agent datasets (n = 10^4, 10^5) need initial states among the data: from the
    # bottom state, BiCGSTAB breaks down on the adjoint system (see the module docstring).
    "paper": dict(sparse_sizes=(200, 450, 800, 1800, 3200, 10_000, 100_000),
                  initial_states="dataset", repeats=30, time_budget_s=120.0),
    # recipes.nopg_cartpole's kernel settings and 500 updates, on dm_control's reset data
    # (the recipe's data start the cart in +-0.5).
    "cartpole": dict(task="cartpole", backends=("sparse",), dense_sizes=(),
                     sparse_sizes=(10_000, 100_000), initial_states="reset",
                     num_initial_states=15, gamma=0.99, state_factor=4.0, action_factor=20.0,
                     repeats=30, time_budget_s=120.0, train_updates=500),
}


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class Setting:
    index: int
    backend: Literal["dense", "sparse"]
    n: int


def settings_of(config: BenchNOPGConfig) -> list[Setting]:
    """The settings in run order: dense sizes ascending, then sparse sizes ascending."""
    pairs = [(backend, n) for backend in ("dense", "sparse") if backend in config.backends
             for n in sorted(getattr(config, f"{backend}_sizes"))]
    return [Setting(i, backend, n) for i, (backend, n) in enumerate(pairs)]


def _grid_side(n: int) -> int | None:
    """k with n = 2 k^2 (two torques on a k x k state grid), or None."""
    if n % 2:
        return None
    k = math.isqrt(n // 2)
    return k if k >= 2 and 2 * k * k == n else None


def dataset_source(config: BenchNOPGConfig, n: int) -> str:
    if config.task == "cartpole":
        return "cartpole"
    if config.dataset == "auto":
        return "grid" if _grid_side(n) is not None else "random"
    return config.dataset


def dataset_path(out: Path, config: BenchNOPGConfig, n: int) -> Path:
    """The cached dataset of size n (generated on first use, shared by both backends)."""
    from pipeline.cartpole import cartpole_random_agent
    from pipeline.datasets import save_dataset
    from pipeline.pendulum import pendulum_random_agent, pendulum_uniform_grid

    source = dataset_source(config, n)
    path = out / "datasets" / f"{source}_n{n}_seed{config.seed}"
    if not path.is_dir():
        if source == "cartpole":
            data = cartpole_random_agent(n, seed=config.seed)
        elif source == "grid":
            side = _grid_side(n)
            assert side is not None  # dataset_source chose the grid for this n
            data = pendulum_uniform_grid(side, side)
        else:
            data = pendulum_random_agent(n, seed=config.seed)
        save_dataset(data, path)
    return path


# --------------------------------------------------------------------------- worker


def worker_spec(config: BenchNOPGConfig, setting: Setting, data: Path,
                profile_dir: Path | None) -> dict[str, Any]:
    """What a worker needs (JSON-ready)."""
    return {"task": config.task, "backend": setting.backend, "n": setting.n,
            "dataset": str(data),
            "seed": config.seed, "initial_states": config.initial_states,
            "num_initial_states": config.num_initial_states, "gamma": config.gamma,
            "state_factor": config.state_factor,
            "action_factor": config.action_factor, "num_neighbours": config.num_neighbours,
            "solver_tol": config.solver_tol, "solver_max_iter": config.solver_max_iter,
            "hidden": config.hidden, "lr": config.lr, "warmup": config.warmup,
            "repeats": config.repeats, "min_repeats": config.min_repeats,
            "time_budget_s": config.time_budget_s, "torch_threads": config.torch_threads,
            "train_updates": config.train_updates, "eval_episodes": config.eval_episodes,
            "profile_dir": None if profile_dir is None else str(profile_dir)}


def run_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """One setting: preparation, warm-up and timed updates, memory. Returns the figures.

    Meant to run in a fresh process (so that ``ru_maxrss`` is this setting's alone); the test
    calls it in-process.
    """
    from tensordict import TensorDictBase

    import modules.nopg as nopg
    from modules.policies import nopg_actor
    from pipeline.datasets import load_dataset

    code = code_version(nopg)
    if spec["torch_threads"] > 0:
        torch.set_num_threads(spec["torch_threads"])
    torch.manual_seed(spec["seed"])
    obs_dim, max_action = TASK_POLICIES[spec["task"]]
    actor, _ = nopg_actor(obs_dim, 1, hidden=spec["hidden"], max_action=max_action,
                          stochastic=False)
    optimizer = torch.optim.Adam(actor.parameters(), lr=spec["lr"])
    rss_idle = peak_rss_mib()

    data = load_dataset(spec["dataset"])
    if data.shape[0] != spec["n"]:
        raise RuntimeError(f"{spec['dataset']} holds {data.shape[0]} transitions, "
                           f"expected {spec['n']}")
    loss = nopg.NOPGLoss(
        actor, gamma=spec["gamma"], initial_states=initial_states_of(spec, data),
        state_factor=spec["state_factor"], action_factor=spec["action_factor"],
        backend=spec["backend"], num_neighbours=spec["num_neighbours"],
        seed=spec["seed"], **{name: spec[name] for name in ("solver_tol", "solver_max_iter")
                              if spec[name] is not None})

    cpu_start, start = time.process_time(), time.perf_counter()
    loss._prepare(data)  # the policy-independent part, cached for later calls on `data`
    prepare_s = time.perf_counter() - start
    prepare_cpu_s = time.process_time() - cpu_start
    rss_prepare = peak_rss_mib()

    def update() -> tuple[float, float, float, TensorDictBase]:
        c0, t0 = time.process_time(), time.perf_counter()
        out = loss(data)
        t1 = time.perf_counter()
        optimizer.zero_grad()
        out["loss_objective"].backward()
        optimizer.step()
        t2, c2 = time.perf_counter(), time.process_time()
        return t1 - t0, t2 - t1, c2 - c0, out

    for _ in range(spec["warmup"]):
        update()
    before = torch.cat([p.detach().flatten().clone() for p in actor.parameters()])
    forward_s: list[float] = []
    backward_s, cpu_s, iters_q, iters_mu, residuals, returns = ([] for _ in range(6))
    while len(forward_s) < spec["repeats"]:
        fwd, bwd, cpu, out = update()
        forward_s.append(fwd)
        backward_s.append(bwd)
        cpu_s.append(cpu)
        residuals.append(float(out["solver_residual"]))
        returns.append(float(out["return_estimate"]))
        if spec["backend"] == "sparse":
            iteration_q, iteration_mu = out["solver_iterations"].tolist()
            iters_q.append(iteration_q)
            iters_mu.append(iteration_mu)
        if (len(forward_s) >= spec["min_repeats"]
                and sum(forward_s) + sum(backward_s) >= spec["time_budget_s"]):
            break
    after = torch.cat([p.detach().flatten() for p in actor.parameters()])
    rss_peak = peak_rss_mib()
    if spec["profile_dir"] is not None:
        profile_call(update, Path(spec["profile_dir"]), f"{spec['backend']}_n{spec['n']}")

    reached = return_reached(spec, update, actor, spec["warmup"] + len(forward_s))
    update_s = [f + b for f, b in zip(forward_s, backward_s, strict=True)]
    return {
        "code_sha": code,
        "solver_tol": loss.solver_tol, "solver_max_iter": loss.solver_max_iter,
        "torch_threads": torch.get_num_threads(),
        "prepare_s": prepare_s,
        "prepare_cpu_s": prepare_cpu_s,
        **{f"update_{name}_s": value for name, value in timing_summary(update_s).items()},
        "forward_median_s": statistics.median(forward_s),
        "backward_median_s": statistics.median(backward_s),
        "update_cpu_median_s": statistics.median(cpu_s),
        "repeats_done": len(update_s),
        "bicgstab_iters_q": statistics.median(iters_q) if iters_q else math.nan,
        "bicgstab_iters_mu": statistics.median(iters_mu) if iters_mu else math.nan,
        "solver_residual_max": max(residuals),
        "return_estimate_first": returns[0], "return_estimate_last": returns[-1],
        "param_change": float(torch.linalg.vector_norm(after - before)),
        "rss_idle_mib": rss_idle,
        "peak_rss_prepare_mib": rss_prepare,
        "peak_rss_mib": rss_peak,
        "peak_rss_increase_mib": rss_peak - rss_idle,
        **reached,
    }


def return_reached(spec: dict[str, Any], update, actor, done: int) -> dict[str, float]:
    """Train on from ``done`` to ``spec["train_updates"]`` updates, then the greedy return on
    ``dmc:cartpole/balance`` (NaN without ``train_updates``)."""
    if not spec["train_updates"]:
        return {"train_updates": 0, "return_mean": math.nan, "return_min": math.nan}
    from pipeline.cartpole import ENV_NAME, EPISODE_STEPS
    from pipeline.envs import make_env
    from pipeline.evaluation import evaluate_policy

    for _ in range(max(0, spec["train_updates"] - done)):
        update()
    returns = evaluate_policy(make_env(ENV_NAME), actor, episodes=spec["eval_episodes"],
                              max_steps=EPISODE_STEPS, seed=spec["seed"])
    return {"train_updates": max(done, spec["train_updates"]),
            "return_mean": returns.mean().item(), "return_min": returns.min().item()}


def code_version(nopg_module) -> str:
    """A short hash of the NOPG sources the worker imported (nopg, kernels, linear_solvers).

    The modules change while they are optimised; this tells which version a row measured.
    """
    folder = Path(nopg_module.__file__).parent
    return source_digest([folder / name for name in ("nopg.py", "kernels.py",
                                                      "linear_solvers.py")])


def initial_states_of(spec: dict[str, Any], data) -> torch.Tensor:
    """``[n0, obs_dim]``: the pendulum's bottom state, cart-pole reset states, or observations
    of the dataset drawn without replacement."""
    if spec["initial_states"] == "bottom":
        return torch.tensor([INITIAL_STATE])
    if spec["initial_states"] == "reset":
        from pipeline.cartpole import reset_observations

        return reset_observations(spec["num_initial_states"], spec["seed"])
    generator = torch.Generator().manual_seed(spec["seed"])
    observations = data["observation"]
    chosen = torch.randperm(observations.shape[0], generator=generator)
    return observations[chosen[: spec["num_initial_states"]]]


# --------------------------------------------------------------------------- parent


def run_setting(config: BenchNOPGConfig, setting: Setting, out: Path) -> dict[str, Any]:
    """Run one setting in a fresh worker process; a failure is recorded, not raised."""
    data = dataset_path(out, config, setting.n)
    profile_dir = out / "profiles" if config.profile else None
    row: dict[str, Any] = {"setting": setting.index, "task": config.task,
                           "backend": setting.backend, "n": setting.n,
                           "dataset": dataset_source(config, setting.n),
                           "num_neighbours": (config.num_neighbours
                                              if setting.backend == "sparse" else math.nan),
                           "load_avg_1m_before": os.getloadavg()[0]}
    outcome = run_worker_process(RECIPE, worker_spec(config, setting, data, profile_dir),
                                 out / "workers",
                                 f"{setting.index:02d}_{setting.backend}_n{setting.n}",
                                 timeout_s=config.worker_timeout_s, cwd=PROJECT_ROOT)
    row["worker_wall_s"] = outcome.wall_s
    row["load_avg_1m_after"] = os.getloadavg()[0]
    row.update(outcome.result or {})
    row["ok"], row["error"] = int(outcome.result is not None), outcome.error
    row.update(_targets(row))
    return row


def _targets(row: dict[str, Any]) -> dict[str, float]:
    n, update = row["n"], row.get("update_median_s", math.nan)
    target_s = UPDATE_TARGETS_S.get(n, math.nan)
    target_mib = RSS_TARGETS_MIB.get(n, math.nan)
    return {"target_update_s": target_s,
            "meets_update_target": (float(update <= target_s)
                                    if not math.isnan(target_s) and row["ok"] else math.nan),
            "target_rss_mib": target_mib,
            "meets_rss_target": (float(row["peak_rss_mib"] <= target_mib)
                                 if not math.isnan(target_mib) and row["ok"] else math.nan)}


METRIC_FIELDS = ("prepare_s", "update_median_s", "update_iqr_s", "forward_median_s",
                 "backward_median_s", "update_cpu_median_s", "peak_rss_mib",
                 "peak_rss_increase_mib", "bicgstab_iters_q", "bicgstab_iters_mu",
                 "return_mean")


def metrics_row(row: dict[str, Any], elapsed_s: float) -> dict[str, float]:
    """The metrics.csv row of a setting: n, backend code, that backend's column group."""
    metrics = {"n": row["n"], "backend": BACKEND_CODES[row["backend"]],
               f"{row['backend']}/ok": row["ok"]}
    for name in METRIC_FIELDS:
        metrics[f"{row['backend']}/{name}"] = row.get(name, math.nan)
    metrics["time/elapsed_s"] = elapsed_s
    return metrics


def write_bench(rows: list[dict[str, Any]], path: Path) -> None:
    write_text_atomic(path, pd.DataFrame(rows).to_csv(index=False))


def plot_bench(bench: pd.DataFrame, out_png: Path) -> Path:
    """Median time per update against n, log-log, per backend (IQR as error bars), targets."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    ok = bench[bench["ok"] == 1] if "ok" in bench else bench
    for backend, marker in (("dense", "o"), ("sparse", "s")):
        part = ok[ok["backend"] == backend].sort_values("n")
        if part.empty:
            continue
        error = [part["update_median_s"] - part["update_q25_s"],
                 part["update_q75_s"] - part["update_median_s"]]
        label = (backend if backend == "dense"
                 else f"sparse (k={int(part['num_neighbours'].iloc[0])})")
        ax.errorbar(part["n"], part["update_median_s"], yerr=error, marker=marker, capsize=3,
                    label=label)
    targets_n = list(UPDATE_TARGETS_S)
    ax.scatter(targets_n, [UPDATE_TARGETS_S[n] for n in targets_n], marker="*", s=160,
               color="red", zorder=5, label="target (s per update)")
    for n in targets_n:
        ax.annotate(f"{UPDATE_TARGETS_S[n]:g} s", (n, UPDATE_TARGETS_S[n]),
                    textcoords="offset points", xytext=(6, -12), color="red")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("dataset size n (transitions)")
    ax.set_ylabel("time per policy update (s), median and IQR")
    ax.set_title(f"NOPG-D policy update ({ok['task'].iloc[0] if len(ok) else '?'}: "
                 "forward, backward, Adam), "
                 f"{int(ok['torch_threads'].iloc[0]) if len(ok) else '?'} torch threads")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.savefig(out_png, format="png", dpi=120)
    return out_png


def format_table(bench: pd.DataFrame) -> str:
    lines = [f"{'backend':>7} {'n':>7} {'prep s':>8} {'update s':>9} {'IQR s':>8} "
             f"{'fwd s':>8} {'bwd s':>8} {'cpu s':>8} {'iters q/mu':>10} {'peak MiB':>9} "
             f"{'+MiB':>8} {'target':>7} {'return':>7}"]
    for row in bench.to_dict("records"):
        if not row["ok"]:
            lines.append(f"{row['backend']:>7} {row['n']:>7} FAILED: {row['error'][-200:]}")
            continue
        iters = ("-" if math.isnan(row["bicgstab_iters_q"])
                 else f"{row['bicgstab_iters_q']:g}/{row['bicgstab_iters_mu']:g}")
        target = ""
        if not math.isnan(row["target_update_s"]):
            target = f"{row['target_update_s']:g}" + (
                " ok" if row["meets_update_target"] == 1 else " no")
        lines.append(
            f"{row['backend']:>7} {row['n']:>7} {row['prepare_s']:8.3f} "
            f"{row['update_median_s']:9.4f} {row['update_iqr_s']:8.4f} "
            f"{row['forward_median_s']:8.4f} {row['backward_median_s']:8.4f} "
            f"{row['update_cpu_median_s']:8.4f} {iters:>10} "
            f"{row['peak_rss_mib']:9.1f} {row['peak_rss_increase_mib']:8.1f} {target:>7} "
            f"{_return_text(row):>7}")
    return "\n".join(lines)


def _return_text(row: dict[str, Any]) -> str:
    value = row.get("return_mean", math.nan)
    return "-" if math.isnan(value) else f"{value:.1f}"


def bench(config: BenchNOPGConfig, run: Run) -> pd.DataFrame:
    """Run every setting not done yet; write the outputs; return the bench table."""
    out = prepare_run_dir(run, RECIPE)
    settings = settings_of(config)
    counters: dict[str, Any] = {"done": 0, "elapsed_s": 0.0}
    rows: list[dict[str, Any]] = []
    if run.resume:
        counters = load_checkpoint(out / CHECKPOINT_FILE, {})
        if counters["done"] and (out / BENCH_FILE).is_file():
            previous = pd.read_csv(out / BENCH_FILE, keep_default_na=False, na_values=[""],
                                   dtype={"code_sha": str, "error": str})
            rows = previous[previous["setting"] < counters["done"]].to_dict("records")
        if len(rows) != counters["done"]:
            raise RuntimeError(f"--resume: {out / BENCH_FILE} holds {len(rows)} of the "
                               f"{counters['done']} settings the checkpoint says are done")
    logger = CSVLogger(out / METRICS_FILE,
                       resume_step=counters["done"] - 1 if run.resume else None)
    bar = progress(total=len(settings), enabled=run.progress, desc="bench_nopg")
    bar.update(counters["done"])
    start = time.perf_counter() - counters["elapsed_s"]
    for setting in settings[counters["done"]:]:
        bar.set_postfix(backend=setting.backend, n=setting.n)
        row = run_setting(config, setting, out)
        rows.append(row)
        write_bench(rows, out / BENCH_FILE)
        counters = {"done": setting.index + 1, "elapsed_s": time.perf_counter() - start}
        logger.log(setting.index, metrics_row(row, counters["elapsed_s"]))
        save_checkpoint(out / CHECKPOINT_FILE, {}, counters)
        bar.update(1)
    bar.close()
    logger.close()
    table = pd.DataFrame(rows)
    plot_bench(table, out / PLOT_FILE)
    return table


def main(argv: Sequence[str] | None = None) -> pd.DataFrame | None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == [WORKER_FLAG]:
        worker_main(argv[1:], run_worker)
        return None
    run = parse_cli(BenchNOPGConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/bench_nopg")
    table = bench(run.config, run)
    print(format_table(table))
    ok = table[table["ok"] == 1]
    threads = sorted(set(ok["torch_threads"].astype(int))) if len(ok) else []
    versions = sorted(set(ok["code_sha"])) if len(ok) else []
    load = os.getloadavg()
    print(f"{len(ok)}/{len(table)} settings ok, NOPG sources {versions}, torch threads "
          f"{threads}, load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; targets: "
          + ", ".join(f"{t:g} s at n={n}" for n, t in UPDATE_TARGETS_S.items())
          + f", {RSS_TARGETS_MIB[100_000]:g} MiB at n=100000 (sparse); outputs in {run.out}")
    return table


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
