"""The offline loop's update: the sum of the loss terms, delayed optimisers, the target hook;
the loop's rows, best return and checkpoints."""

import math

import pandas as pd
import pytest
import torch
from tensordict import TensorDict

from pipeline import offline
from pipeline.config import Run
from pipeline.evaluation import Episodes
from pipeline.offline import gradient_step, train_offline


class TwoTermLoss(torch.nn.Module):
    """``loss_a = a^2``, ``loss_b = (b - 1)^2`` and a diagnostic that is not a loss."""

    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Parameter(torch.tensor(2.0))
        self.b = torch.nn.Parameter(torch.tensor(3.0))

    def forward(self, batch: TensorDict) -> TensorDict:
        return TensorDict({"loss_a": self.a ** 2, "loss_b": (self.b - 1) ** 2,
                           "diagnostic": 100 * self.a * self.b * batch["x"]}, [])


def test_gradient_step_sums_the_losses_and_delays_the_second_optimiser():
    loss = TwoTermLoss()
    sgd_a = torch.optim.SGD([loss.a], lr=0.25)
    sgd_b = torch.optim.SGD([loss.b], lr=0.25)
    hook_calls = []
    update = gradient_step(loss, lambda: TensorDict({"x": torch.tensor(1.0)}, []),
                           [(sgd_a, 1), (sgd_b, 2)], log_keys=("loss_a", "diagnostic"),
                           after_step=lambda: hook_calls.append(1))
    logged = update(0)  # both step: a = 2 - 0.25 * 4 = 1, b = 3 - 0.25 * 4 = 2
    assert logged == {"loss_a": 4.0, "diagnostic": 600.0}
    assert (loss.a.item(), loss.b.item()) == (1.0, 2.0)
    update(1)  # only a steps (b's every = 2): a = 1 - 0.25 * 2 = 0.5; b's stale gradient unused
    assert (loss.a.item(), loss.b.item()) == (0.5, 2.0)
    update(2)  # both: a = 0.5 - 0.25, b = 2 - 0.25 * 2 (its gradient zeroed, not accumulated)
    assert (loss.a.item(), loss.b.item()) == (0.25, 1.5)
    assert len(hook_calls) == 3


def test_train_offline_logs_each_evaluation_and_the_best_so_far(tmp_path):
    returns = iter([torch.tensor([1.0, 3.0]), torch.tensor([0.0, 0.0]), torch.tensor([5.0, 7.0])])
    steps = []
    train_offline(lambda index: steps.append(index) or {"index": float(index)},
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


def test_gradient_step_calls_the_target_hook_with_the_delayed_optimiser():
    loss = TwoTermLoss()
    sgd = torch.optim.SGD([loss.a, loss.b], lr=0.0)
    hook_calls = []
    update = gradient_step(loss, lambda: TensorDict({"x": torch.tensor(1.0)}, []), [(sgd, 1)],
                           after_step=lambda: hook_calls.append(len(hook_calls)),
                           after_step_every=3)
    for index in range(7):
        update(index)
    assert hook_calls == [0, 1, 2]  # on the updates 0, 3 and 6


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


def test_after_step_every_must_be_positive():
    with pytest.raises(ValueError, match="after_step_every must be >= 1"):
        gradient_step(TwoTermLoss(), lambda: None, [], after_step_every=0)


def test_a_best_policy_without_weights_in_its_state_dict_is_refused(tmp_path):
    weightless = torch.nn.Module()  # e.g. a lambda around a network that is not a submodule
    with pytest.raises(ValueError, match="empty state_dict"):
        train_offline(lambda index: {}, objects={}, updates=2, eval_every=1,
                      evaluate=lambda: torch.zeros(1), out=tmp_path,
                      run=Run(config=None, preset="smoke", out=tmp_path, resume=False,
                              overwrite=False, progress=False),
                      best_policy=offline.BestPolicy(weightless, lambda copy: torch.zeros(1)))
