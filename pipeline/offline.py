"""The loop of offline training: gradient steps on one fixed dataset, evaluated as they go.

Every ``eval_every`` updates the policy is evaluated, a row is logged to ``metrics.csv`` and a
checkpoint is written, so a killed run resumes (``--resume``) where its last checkpoint was
and ends with the same metrics as an uninterrupted one. ``pipeline.updates.gradient_step``
builds the update of a TorchRL loss: the whole dataset per step (NOPG) or a minibatch sampled
from a replay buffer (the offline actor-critic baselines). With a :class:`BestPolicy`, the
loop also keeps a copy of the policy that scored best and evaluates that copy once more at the
end, on episodes of its own, so that "the best policy during training" has a figure that was
not used to pick it.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pipeline.checkpoint import load_checkpoint, save_checkpoint
from pipeline.config import Run
from pipeline.evaluation import Episodes
from pipeline.logging import CSVLogger, progress
from pipeline.run_dir import CHECKPOINT_FILE, METRICS_FILE
from pipeline.updates import Update


@dataclass(frozen=True)
class BestPolicy:
    """Keep the policy with the best ``eval/return_mean`` and evaluate it again at the end.

    ``policy`` is the module that ``evaluate`` runs; its weights are copied into a private
    copy (checkpointed as ``best_policy``) whenever an evaluation beats every earlier one, and
    after the last update ``evaluate_copy(copy)`` returns the copy's returns ``[episodes]`` on
    episodes that played no part in picking it (other initial states, typically more of them).
    """

    policy: torch.nn.Module
    evaluate_copy: Callable[[torch.nn.Module], torch.Tensor]


def train_offline(update: Update, *, objects: dict, updates: int, eval_every: int,
                  evaluate: Callable[[], torch.Tensor | Episodes], out: Path, run: Run,
                  desc: str = "train", best_policy: BestPolicy | None = None) -> None:
    """Call ``update`` ``updates`` times, evaluating every ``eval_every`` updates.

    ``evaluate()`` returns the returns ``[episodes]`` of the current policy, or its
    :class:`~pipeline.evaluation.Episodes`; each evaluation logs the row ``train/<key>`` for
    every scalar of the last update, ``eval/return_mean``, ``eval/return_min``,
    ``eval/return_best`` (the best ``eval/return_mean`` so far: the policy a practitioner keeps
    by checking it on the system, as the thesis does for offline DDPG), ``eval/length_mean``
    (the mean episode length, when ``evaluate`` gives ``Episodes``), ``time/elapsed_s`` and
    ``time/update_s`` (the mean seconds per update, evaluations left out), then checkpoints
    ``objects`` (modules, optimisers, buffers by name). With ``best_policy`` the last row also
    holds ``eval/best_heldout_return_mean``, the best policy's mean return on episodes of its
    own (:class:`BestPolicy`).
    """
    if best_policy is not None:
        if not best_policy.policy.state_dict():
            raise ValueError("best_policy.policy has an empty state_dict: its weights would "
                             "not be copied (register the network as a submodule)")
        best_copy = copy.deepcopy(best_policy.policy)
        objects = {**objects, "best_policy": best_copy}
    counters: dict[str, Any] = {"updates": 0, "elapsed_s": 0.0, "update_s": 0.0,
                                "best_return": -math.inf}
    if run.resume:
        counters = load_checkpoint(out / CHECKPOINT_FILE, objects)
    logger = CSVLogger(out / METRICS_FILE, resume_step=counters["updates"] if run.resume else None)
    bar = progress(total=updates, enabled=run.progress, desc=desc)
    bar.update(counters["updates"])
    start = time.perf_counter() - counters["elapsed_s"]
    while counters["updates"] < updates:
        update_start = time.perf_counter()
        for _ in range(eval_every):
            scalars = update(counters["updates"])
            counters["updates"] += 1
            bar.update(1)
        counters["update_s"] += time.perf_counter() - update_start
        evaluation = evaluate()
        if isinstance(evaluation, Episodes):
            returns = evaluation.returns  # [episodes]
            lengths = {"eval/length_mean": evaluation.lengths.double().mean().item()}
        else:
            returns, lengths = evaluation, {}
        if returns.mean().item() > counters["best_return"]:
            counters["best_return"] = returns.mean().item()
            if best_policy is not None:
                best_copy.load_state_dict(best_policy.policy.state_dict())
        heldout = {}
        if best_policy is not None and counters["updates"] >= updates:
            heldout["eval/best_heldout_return_mean"] = (
                best_policy.evaluate_copy(best_copy).mean().item())
        counters["elapsed_s"] = time.perf_counter() - start
        logger.log(counters["updates"], {
            **{f"train/{key}": value for key, value in scalars.items()},
            "eval/return_mean": returns.mean().item(),
            "eval/return_min": returns.min().item(),
            "eval/return_best": counters["best_return"],
            **lengths,
            "time/elapsed_s": counters["elapsed_s"],
            "time/update_s": counters["update_s"] / counters["updates"],
            **heldout,
        })
        bar.set_postfix(eval_return=f"{returns.mean().item():.1f}")
        save_checkpoint(out / CHECKPOINT_FILE, objects, counters)
    bar.close()
    logger.close()
