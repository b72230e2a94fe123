"""ODQN benchmark: time per gradient update of ODQN with M heads against one-head DQN.

Each setting builds its loss on the Acrobot shapes (observation 6, 3 actions) with the same
network width (one hidden layer of ``hidden`` ReLU units per head) and a replay buffer of
``buffer_size`` random transitions (bootstrap masks drawn on write), then runs ``warmup``
updates and ``repeats`` timed ones: sample a batch, the loss, backward, gradient clipping and
an Adam step, as recipes/odqn_acrobot.py updates. The timed updates of the settings are
interleaved (one of each in turn), so that the ratios hold on a loaded machine. Settings:

- ``dqn``: TorchRL's ``DQNLoss`` on a one-head MLP (``modules.dqn.build_dqn``);
- ``bdqn``: ``BDQNLoss`` on an ``M``-head ``EnsembleQNetwork`` (the heads in one batched call);
- ``odqn``: ``ODQNLoss`` on the same ensemble with its exploration head (the exploration
  target, KL count and bonus statistics included).

Outputs in ``--out``: ``bench.csv`` (median and interquartile range per setting, the ratio to
DQN), ``metrics.csv`` (step = setting index), ``config.json``, ``bench_odqn.png`` and a printed
table. Timings depend on the machine's load: each row records the load average before and
after and the torch threads used. ``--preset smoke`` takes seconds.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, OneHot, TensorDictReplayBuffer
from torchrl.objectives import LossModule

from modules.bdqn import BDQNLoss
from modules.dqn import build_dqn
from modules.ensembles import EnsembleQNetwork
from modules.odqn import ODQNLoss
from pipeline.benchmark import timing_summary
from pipeline.bootstrap import BootstrapMasks
from pipeline.checkpoint import seed_everything
from pipeline.config import RecipeConfig, Run, param, parse_cli, require
from pipeline.errors import run_cli
from pipeline.logging import CSVLogger
from pipeline.run_dir import METRICS_FILE, prepare_run_dir
from pipeline.updates import gradient_step

RECIPE = "recipes.bench_odqn"
OBSERVATION_DIM, NUM_ACTIONS = 6, 3  # gym:Acrobot-v1
ALGOS = ("dqn", "bdqn", "odqn")


@dataclass(frozen=True)
class BenchODQNConfig(RecipeConfig):
    num_heads: int = param(10, "Heads of BDQN and ODQN (Table D.4).")
    hidden: int = param(100, "ReLU units of each head's hidden layer (Table D.4).")
    batch_size: int = param(32, "Transitions per update (Table D.4).")
    buffer_size: int = param(5_000, "Random transitions in the replay buffer.")
    warmup: int = param(50, "Untimed updates first.")
    repeats: int = param(1_000, "Timed updates per setting.")
    torch_threads: int = param(1, "torch.set_num_threads (0: torch's default).")

    def validate(self) -> None:
        for name in ("num_heads", "hidden", "batch_size", "buffer_size"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        require(self.repeats >= 2, f"repeats must be >= 2 (for the quartiles), got "
                f"{self.repeats}")
        require(self.num_heads >= 2, f"num_heads must be >= 2 for ODQN, got {self.num_heads}")
        require(self.warmup >= 0 and self.torch_threads >= 0,
                "warmup and torch_threads must be >= 0")
        require(self.batch_size <= self.buffer_size, "batch_size must be <= buffer_size")


PRESETS: dict[str, dict] = {
    "smoke": dict(buffer_size=200, warmup=2, repeats=20),
    "default": {},
    "paper": {},
}


def random_transitions(n: int, generator: torch.Generator) -> TensorDict:
    """``n`` transitions with Acrobot's shapes, one-hot actions and random rewards."""
    actions = torch.randint(NUM_ACTIONS, (n,), generator=generator)
    terminated = torch.rand(n, 1, generator=generator) < 0.01
    return TensorDict({
        "observation": torch.randn(n, OBSERVATION_DIM, generator=generator),
        "action": torch.nn.functional.one_hot(actions, NUM_ACTIONS),
        "next": {"observation": torch.randn(n, OBSERVATION_DIM, generator=generator),
                 "reward": -torch.ones(n, 1),
                 "terminated": terminated, "done": terminated},
    }, batch_size=[n])


def build_loss(algo: str, config: BenchODQNConfig) -> tuple[LossModule, int]:
    """The loss of ``algo`` and the number of bootstrap-masked heads (0 for DQN)."""
    if algo == "dqn":
        loss, _ = build_dqn(OBSERVATION_DIM, OneHot(NUM_ACTIONS), (config.hidden,), gamma=0.99)
        return loss, 0
    optimistic = algo == "odqn"
    network = EnsembleQNetwork(OBSERVATION_DIM, NUM_ACTIONS, num_heads=config.num_heads,
                               hidden=(config.hidden,), exploration_head=optimistic)
    value = TensorDictModule(network, in_keys=["observation"], out_keys=["action_value"])
    if optimistic:
        return ODQNLoss(value, gamma=0.99), config.num_heads - 1
    return BDQNLoss(value, gamma=0.99), config.num_heads


def prepare_update(algo: str, config: BenchODQNConfig
                   ) -> tuple[Callable[[], dict[str, float]], int]:
    """One full update of ``algo`` as a closure (on its own buffer and optimiser) and the
    loss's number of parameters."""
    seed_everything(config.seed)
    loss, masked = build_loss(algo, config)
    transform = BootstrapMasks(masked, seed=config.seed) if masked else None
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size),
                                    batch_size=config.batch_size, transform=transform)
    buffer.extend(random_transitions(config.buffer_size,
                                     torch.Generator().manual_seed(config.seed)))
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    step = gradient_step(loss, buffer.sample, [(optimizer, 1)], max_grad_norm=10.0)
    return lambda: step(1), sum(p.numel() for p in loss.parameters())


def time_updates(config: BenchODQNConfig) -> dict[str, dict[str, float]]:
    """Median and quartiles (ms) of ``repeats`` updates of every algorithm, interleaved (one
    update of each in turn), so that a change of the machine's load hits all alike."""
    updates = {algo: prepare_update(algo, config) for algo in ALGOS}
    for update, _ in updates.values():
        for _ in range(config.warmup):
            update()
    times: dict[str, list[float]] = {algo: [] for algo in ALGOS}
    for _ in range(config.repeats):
        for algo, (update, _) in updates.items():
            start = time.perf_counter()
            update()
            times[algo].append(time.perf_counter() - start)
    figures = {}
    for algo, (_, parameters) in updates.items():
        summary = timing_summary([seconds * 1e3 for seconds in times[algo]])
        figures[algo] = {f"update_ms_{name}": summary[name] for name in ("median", "q25", "q75")}
        figures[algo]["parameters"] = parameters
    return figures


def bench(config: BenchODQNConfig, run: Run) -> pd.DataFrame:
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    out = prepare_run_dir(run, RECIPE)
    rows, start = [], time.perf_counter()
    load_before = os.getloadavg()[0]
    figures = time_updates(config)
    load_after = os.getloadavg()[0]
    with CSVLogger(out / METRICS_FILE) as logger:
        for index, algo in enumerate(ALGOS):
            heads = 1 if algo == "dqn" else config.num_heads
            rows.append({"algo": algo, "heads": heads, **figures[algo],
                         "torch_threads": torch.get_num_threads(),
                         "load_average_1min_before": load_before,
                         "load_average_1min_after": load_after})
            logger.log(index, {f"{algo}/update_ms_median": figures[algo]["update_ms_median"],
                               "time/elapsed_s": time.perf_counter() - start})
    table = pd.DataFrame(rows)
    table["ratio_to_dqn"] = table["update_ms_median"] / table.loc[0, "update_ms_median"]
    table.to_csv(out / "bench.csv", index=False)
    plot_bench(table, out / "bench_odqn.png", config)
    return table


def plot_bench(table: pd.DataFrame, out_png: Path, config: BenchODQNConfig) -> None:
    """Bars of the median update time with interquartile whiskers."""
    from matplotlib.figure import Figure  # imported here: matplotlib is slow to import

    fig = Figure(figsize=(6, 4), layout="constrained")
    ax = fig.add_subplot()
    labels = [f"{algo.upper()}\n{heads} head{'s' if heads > 1 else ''}"
              for algo, heads in zip(table["algo"], table["heads"], strict=True)]
    median = table["update_ms_median"]
    errors = [median - table["update_ms_q25"], table["update_ms_q75"] - median]
    ax.bar(labels, median, yerr=errors, capsize=4)
    ax.set_ylabel("ms per gradient update (median, IQR)")
    ax.set_title(f"Update time, batch {config.batch_size}, {config.hidden} units per head")
    ax.grid(alpha=0.3, axis="y")
    fig.savefig(out_png, format="png", dpi=120)


def main(argv: Sequence[str] | None = None) -> pd.DataFrame:
    run = parse_cli(BenchODQNConfig, PRESETS, argv, description=__doc__,
                    default_out="runs/bench_odqn", resumable=False)
    table = bench(run.config, run)
    print(table[["algo", "heads", "update_ms_median", "update_ms_q25", "update_ms_q75",
                 "ratio_to_dqn", "parameters", "torch_threads", "load_average_1min_before",
                 "load_average_1min_after"]].to_string(index=False, float_format="%.3f"))
    print(f"outputs in {run.out}")
    return table


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
