"""The loop of offline training: gradient steps of a loss on one fixed dataset.

Every ``eval_every`` updates the policy is evaluated, a row is logged to ``metrics.csv`` and a
checkpoint is written, so a killed run resumes (``--resume``) where its last checkpoint was
and ends with the same metrics as an uninterrupted one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase

from pipeline.checkpoint import load_checkpoint, save_checkpoint
from pipeline.config import Run
from pipeline.logging import CSVLogger, progress
from pipeline.run_dir import CHECKPOINT_FILE, METRICS_FILE


def train_offline(loss: Callable[[TensorDictBase], TensorDictBase],
                  optimizer: torch.optim.Optimizer, data: TensorDictBase, *,
                  objects: dict, updates: int, eval_every: int,
                  evaluate: Callable[[], torch.Tensor], out: Path, run: Run,
                  log_keys: Sequence[str] = (), desc: str = "train") -> None:
    """Minimise ``loss(data)["loss_objective"]`` for ``updates`` steps of ``optimizer``.

    ``evaluate()`` returns the returns ``[episodes]`` of the current policy; every
    ``eval_every`` updates the row ``eval/return_mean``, ``eval/return_min``,
    ``train/<key>`` for each ``key`` of ``log_keys`` in the last loss output,
    ``time/elapsed_s`` and ``time/update_s`` (the mean seconds per update, evaluations left
    out) is logged, then ``objects`` (modules and optimisers by name) are checkpointed.
    """
    counters = {"updates": 0, "elapsed_s": 0.0, "update_s": 0.0}
    if run.resume:
        counters = load_checkpoint(out / CHECKPOINT_FILE, objects)
    logger = CSVLogger(out / METRICS_FILE, resume_step=counters["updates"] if run.resume else None)
    bar = progress(total=updates, enabled=run.progress, desc=desc)
    bar.update(counters["updates"])
    start = time.perf_counter() - counters["elapsed_s"]
    while counters["updates"] < updates:
        update_start = time.perf_counter()
        for _ in range(eval_every):
            result = loss(data)
            optimizer.zero_grad()
            result["loss_objective"].backward()
            optimizer.step()
            counters["updates"] += 1
            bar.update(1)
        counters["update_s"] += time.perf_counter() - update_start
        returns = evaluate()
        counters["elapsed_s"] = time.perf_counter() - start
        logger.log(counters["updates"], {
            **{f"train/{key}": result[key].item() for key in log_keys},
            "eval/return_mean": returns.mean().item(),
            "eval/return_min": returns.min().item(),
            "time/elapsed_s": counters["elapsed_s"],
            "time/update_s": counters["update_s"] / counters["updates"],
        })
        bar.set_postfix(eval_return=f"{returns.mean().item():.1f}")
        save_checkpoint(out / CHECKPOINT_FILE, objects, counters)
    bar.close()
    logger.close()
