"""The loop of online off-policy training: collect, store, update, evaluate, checkpoint.

A TorchRL ``Collector`` runs the behaviour policy in ``env`` (uniformly random actions for the
first ``init_random_frames`` steps), every batch goes into the replay buffer, and after each
batch ``updates_per_batch`` updates run. Every ``eval_every`` steps the policy is evaluated, a
row is logged to ``metrics.csv`` and a checkpoint is written. One collector is built per
evaluation interval and ``env`` is seeded from the step count, so a run resumed from a
checkpoint (``--resume``) rebuilds exactly the collector the uninterrupted run builds there
and ends with the same metrics (the episode in progress is cut at those boundaries: with
``eval_every`` a multiple of the episode length they fall between episodes).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase

from pipeline.checkpoint import load_checkpoint, save_checkpoint
from pipeline.config import Run, require
from pipeline.logging import CSVLogger, progress
from pipeline.run_dir import CHECKPOINT_FILE, METRICS_FILE
from pipeline.updates import Update

#: Added to the seed, times the index of the evaluation interval, to seed each interval's env.
SEGMENT_SEED_STRIDE = 7_919


def require_schedule(config) -> None:
    """Check the schedule fields an online recipe's config shares (``num_frames``,
    ``frames_per_batch``, ``eval_every``, ``batch_size``, ``buffer_size``): evaluations fall on
    batch boundaries and divide the run, and a batch fits in the buffer.

    Raises:
        ConfigError: naming the fields that do not fit.
    """
    require(config.eval_every % config.frames_per_batch == 0,
            f"eval_every ({config.eval_every}) must be a multiple of frames_per_batch "
            f"({config.frames_per_batch})")
    require(config.num_frames % config.eval_every == 0,
            f"num_frames ({config.num_frames}) must be a multiple of eval_every "
            f"({config.eval_every})")
    require(config.batch_size <= config.buffer_size, "batch_size must be <= buffer_size")


def train_online(env: EnvBase, policy: Callable[[TensorDictBase], TensorDictBase],
                 buffer: ReplayBuffer, update: Update, *, objects: dict, num_frames: int,
                 frames_per_batch: int, updates_per_batch: int, init_random_frames: int,
                 eval_every: int, evaluate: Callable[[], torch.Tensor], seed: int, out: Path,
                 run: Run, desc: str = "train",
                 after_batch: Callable[[int], None] | None = None,
                 batch_stats: Callable[[TensorDictBase], dict[str, list[float]]] | None = None,
                 row_extras: Callable[[], dict[str, float]] | None = None) -> None:
    """Collect ``num_frames`` steps of ``policy`` in ``env``, training as they come.

    ``after_batch(frames)`` is called with the size of each collected batch (an annealed
    exploration schedule steps there). ``batch_stats(batch)`` returns, by name, values read
    from each collected batch (one per step or per finished episode, possibly none). Each
    evaluation logs, at the step count, the means since the last row of every scalar
    ``update`` returned and of every ``batch_stats`` value (``train/<name>``; a name with no
    value since the last row is left out of it) and of the finished training episodes' return
    (``train/episode_return``), ``row_extras()``, ``train/updates``,
    ``eval/return_mean`` and ``eval/return_std`` of ``evaluate()``'s returns, ``time/elapsed_s``
    and ``time/fps``; then ``objects`` (modules, optimisers, the buffer) are checkpointed.
    """
    counters: dict[str, Any] = {"frames": 0, "updates": 0, "elapsed_s": 0.0}
    if run.resume:
        counters = load_checkpoint(out / CHECKPOINT_FILE, objects)
    logger = CSVLogger(out / METRICS_FILE, resume_step=counters["frames"] if run.resume else None)
    bar = progress(total=num_frames, enabled=run.progress, desc=desc)
    bar.update(counters["frames"])
    start = time.perf_counter() - counters["elapsed_s"]
    while counters["frames"] < num_frames:
        env.set_seed(seed + SEGMENT_SEED_STRIDE * (counters["frames"] // eval_every))
        collector = Collector(
            env, policy, frames_per_batch=frames_per_batch, total_frames=eval_every,
            init_random_frames=max(0, init_random_frames - counters["frames"]),
            auto_register_policy_transforms=False,  # feed-forward policies: no InitTracker
        )
        stats = _TrainStats()
        for batch in collector:
            buffer.extend(batch.reshape(-1))
            counters["frames"] += batch.numel()
            if after_batch is not None:
                after_batch(batch.numel())
            stats.add_episodes(batch)
            if batch_stats is not None:
                stats.add_values(batch_stats(batch))
            if counters["frames"] >= init_random_frames:
                for _ in range(updates_per_batch):
                    counters["updates"] += 1
                    stats.add_scalars(update(counters["updates"]))
            bar.update(batch.numel())
        collector.shutdown(close_env=False)
        returns = evaluate()
        counters["elapsed_s"] = time.perf_counter() - start
        row = {**stats.summary(), **(row_extras() if row_extras is not None else {}),
               "train/updates": counters["updates"],
               "eval/return_mean": returns.mean().item(),
               "eval/return_std": returns.std(correction=0).item(),
               "time/elapsed_s": counters["elapsed_s"],
               "time/fps": counters["frames"] / counters["elapsed_s"]}
        logger.log(counters["frames"], row)
        bar.set_postfix(eval_return=f"{row['eval/return_mean']:.1f}")
        save_checkpoint(out / CHECKPOINT_FILE, objects, counters)
    bar.close()
    logger.close()


class _TrainStats:
    """Means of the update scalars, batch statistics and finished-episode returns since the
    last log row."""

    def __init__(self) -> None:
        self.values: dict[str, list[float]] = {}
        self.episode_returns: list[float] = []

    def add_scalars(self, values: dict[str, float]) -> None:
        self.add_values({name: [value] for name, value in values.items()})

    def add_values(self, values: dict[str, list[float]]) -> None:
        for name, more in values.items():
            if more:
                self.values.setdefault(name, []).extend(more)

    def add_episodes(self, batch: TensorDictBase) -> None:
        done = batch["next", "done"].squeeze(-1)  # [frames_per_batch]
        self.episode_returns.extend(batch["next", "episode_reward"][done].flatten().tolist())

    def summary(self) -> dict[str, float]:
        row = {f"train/{name}": sum(values) / len(values) for name, values in self.values.items()}
        if self.episode_returns:
            row["train/episode_return"] = sum(self.episode_returns) / len(self.episode_returns)
        return row
