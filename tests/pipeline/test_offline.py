"""The offline loop: its rows, best return and checkpoints."""

import math

import pandas as pd
import pytest
import torch

from pipeline import offline
from pipeline.config import Run
from pipeline.evaluation import Episodes
from pipeline.offline import train_offline


def test_train_offline_logs_each_evaluation_and_the_best_so_far(tmp_path):
    returns = iter([torch.tensor([1.0, 3.0]), torch.tensor([0.0, 0.0]), torch.tensor([5.0, 7.0])])
    steps: list[int] = []

    def update(index: int) -> dict[str, float]:
        steps.append(index)
        return {"index": float(index)}

    train_offline(update,
                  objects={}, updates=6, eval_every=2, evaluate=lambda: next(returns),
                  out=tmp_path, run=Run(config=None, preset="smoke", out=tmp_path, resume=False,
                                          overwrite=False, progress=False),
                  desc="test")
    metrics = pd.read_csv(tmp_path / "metrics.csv")
    assert steps == list(range(6))
    assert list(metrics["step"]) == [2, 4, 6]
    assert list(metrics["train/index"]) == [1.0, 3.0, 5.0]
    assert list(metrics["eval/return_mean"]) == [2.0, 0.0, 6.0]
    assert list(metrics["eval/return_min"]) == [1.0, 0.0, 5.0]
    assert list(metrics["eval/return_best"]) == [2.0, 2.0, 6.0]
    assert all(math.isfinite(v) and v >= 0 for v in metrics["time/update_s"])
    assert "eval/length_mean" not in metrics.columns  # returns alone carry no lengths
    assert (tmp_path / "checkpoint.pt").exists()


def test_train_offline_logs_the_mean_episode_length_of_an_episodes_record(tmp_path):
    def episodes(returns, lengths):
        return Episodes(returns=torch.tensor(returns), discounted_returns=torch.tensor(returns),
                        lengths=torch.tensor(lengths))

    records = iter([episodes([1.0, 3.0], [999, 70]), episodes([4.0, 6.0], [81, 80])])
    train_offline(lambda index: {}, objects={}, updates=4, eval_every=2,
                  evaluate=lambda: next(records), out=tmp_path,
                  run=Run(config=None, preset="smoke", out=tmp_path, resume=False,
                          overwrite=False, progress=False))
    metrics = pd.read_csv(tmp_path / "metrics.csv")
    assert list(metrics["eval/return_mean"]) == [2.0, 5.0]
    assert list(metrics["eval/return_best"]) == [2.0, 5.0]
    assert list(metrics["eval/length_mean"]) == [534.5, 80.5]


class Scalar(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(0.0))


def test_the_best_policy_is_kept_and_evaluated_on_its_own_episodes_at_the_end(tmp_path):
    policy = Scalar()
    means = iter([1.0, 4.0, 2.0])  # the evaluation after updates 2, 4, 6; the best is at 4
    heldout_weights = []

    def update(index: int) -> dict[str, float]:
        with torch.no_grad():
            policy.w.fill_(float(index + 1))  # after update i the weight is i + 1
        return {}

    def evaluate_copy(copy: torch.nn.Module) -> torch.Tensor:
        assert isinstance(copy, Scalar)
        heldout_weights.append(copy.w.item())
        return torch.tensor([10.0, 20.0])

    train_offline(update, objects={"policy": policy}, updates=6, eval_every=2,
                  evaluate=lambda: torch.tensor([next(means)]), out=tmp_path,
                  run=Run(config=None, preset="smoke", out=tmp_path, resume=False,
                          overwrite=False, progress=False),
                  best_policy=offline.BestPolicy(policy, evaluate_copy))
    metrics = pd.read_csv(tmp_path / "metrics.csv")
    assert heldout_weights == [4.0]  # the weights after update 4 (index 3), evaluated once
    assert policy.w.item() == 6.0  # the live policy is left as trained
    heldout = metrics["eval/best_heldout_return_mean"]
    assert heldout.isna().tolist() == [True, True, False] and heldout.iloc[-1] == 15.0
    assert list(metrics["eval/return_best"]) == [1.0, 4.0, 4.0]


def test_a_best_policy_without_weights_in_its_state_dict_is_refused(tmp_path):
    weightless = torch.nn.Module()  # e.g. a lambda around a network that is not a submodule
    with pytest.raises(ValueError, match="empty state_dict"):
        train_offline(lambda index: {}, objects={}, updates=2, eval_every=1,
                      evaluate=lambda: torch.zeros(1), out=tmp_path,
                      run=Run(config=None, preset="smoke", out=tmp_path, resume=False,
                              overwrite=False, progress=False),
                      best_policy=offline.BestPolicy(weightless, lambda copy: torch.zeros(1)))
