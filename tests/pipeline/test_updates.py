"""pipeline/updates.py: the sum of the loss terms, delayed optimisers, clipping, the hook."""

import math

import pytest
import torch
from tensordict import TensorDict

from pipeline.updates import gradient_step, loss_total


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


def test_after_step_every_must_be_positive():
    with pytest.raises(ValueError, match="after_step_every must be >= 1"):
        gradient_step(TwoTermLoss(), lambda: TensorDict({}, []), [], after_step_every=0)


class SingleLoss(torch.nn.Module):
    """TorchRL's ``DQNLoss`` shape of output: one ``loss`` entry, ``a^2``, and a diagnostic."""

    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Parameter(torch.tensor(2.0))

    def forward(self, batch: TensorDict) -> TensorDict:
        return TensorDict({"loss": self.a ** 2, "spread": self.a.detach() + batch["x"]}, [])


def test_a_lone_loss_entry_is_trained_and_every_entry_logged_with_log_keys_none():
    loss = SingleLoss()
    update = gradient_step(loss, lambda: TensorDict({"x": torch.tensor(1.0)}, []),
                           [(torch.optim.SGD([loss.a], lr=0.25), 1)], log_keys=None)
    assert update(1) == {"loss": 4.0, "spread": 3.0}
    assert loss.a.item() == 1.0  # 2 - 0.25 * 2a


def test_the_gradient_norm_is_clipped_over_all_optimisers_together():
    loss = TwoTermLoss()
    sgd_a = torch.optim.SGD([loss.a], lr=1.0)
    sgd_b = torch.optim.SGD([loss.b], lr=1.0)
    update = gradient_step(loss, lambda: TensorDict({"x": torch.tensor(1.0)}, []),
                           [(sgd_a, 1), (sgd_b, 1)], max_grad_norm=1.0)
    update(0)
    # gradients (2a, 2(b - 1)) = (4, 4), norm 4 sqrt(2) > 1: scaled to (1, 1) / sqrt(2)
    step = 1 / math.sqrt(2)
    assert loss.a.item() == pytest.approx(2.0 - step, rel=1e-5)
    assert loss.b.item() == pytest.approx(3.0 - step, rel=1e-5)
    loss_small = TwoTermLoss()
    sgd = torch.optim.SGD([loss_small.a, loss_small.b], lr=0.01)
    gradient_step(loss_small, lambda: TensorDict({"x": torch.tensor(1.0)}, []), [(sgd, 1)],
                  max_grad_norm=100.0)(0)
    assert (loss_small.a.item(), loss_small.b.item()) == pytest.approx((1.96, 2.96))  # unclipped


def test_loss_total_sums_loss_entries_and_names_the_keys_when_there_is_none():
    result = TensorDict({"loss": torch.tensor(1.0), "loss_actor": torch.tensor(2.0),
                         "lossy": torch.tensor(100.0), "alpha": torch.tensor(10.0)}, [])
    assert loss_total(result).item() == 3.0
    with pytest.raises(KeyError, match=r"no 'loss' or 'loss_\*' entry.*'alpha'"):
        loss_total(TensorDict({"alpha": torch.tensor(1.0)}, []))


def test_max_grad_norm_must_be_positive():
    with pytest.raises(ValueError, match="max_grad_norm must be None or > 0"):
        gradient_step(TwoTermLoss(), lambda: TensorDict({}, []), [], max_grad_norm=0.0)
