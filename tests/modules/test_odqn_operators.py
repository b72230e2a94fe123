"""The optimistic Bellman operators of modules/odqn.py: exact values, invariants, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from modules.odqn import (
    belief_kl,
    exploration_target,
    optimistic_bonus,
    optimistic_target,
    update_eta,
)


def t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def test_two_heads_hand_computed() -> None:
    # M = 2, v = (0, 1), gamma = 1, eta = 1: r + log((e^0 + e^1) / 2)
    target = optimistic_target(t(0.5), t([0.0, 1.0]), 1.0, 1.0)
    assert target.item() == pytest.approx(0.5 + math.log((1 + math.e) / 2), abs=1e-14)
    # gamma = 0.5, eta = 2: (1/2) log((e^0 + e^{2 * 0.5 * 1}) / 2)
    target = optimistic_target(t(0.0), t([0.0, 1.0]), 0.5, 2.0)
    assert target.item() == pytest.approx(0.5 * math.log((1 + math.e) / 2), abs=1e-14)


def test_eta_zero_is_the_ensemble_mean() -> None:
    next_values = t([[1.0, 2.0, 6.0], [0.0, -3.0, 3.0]])  # [2, 3]
    target = optimistic_target(t([1.0, 0.0]), next_values, 0.9, 0.0)
    torch.testing.assert_close(target, t([1.0 + 0.9 * 3.0, 0.0]), rtol=0, atol=1e-15)
    assert torch.equal(optimistic_bonus(next_values, 0.9, 0.0),
                       torch.zeros(2, dtype=torch.float64))


@pytest.mark.parametrize("eta", [0.0, 1e-9, 0.3, 10.0, 1e6])
def test_identical_ensemble_gives_the_ordinary_bellman_target(eta: float) -> None:
    reward = t([0.0, 1.0, -2.0])
    value = t([3.0, -1.0, 0.25])
    next_values = value.unsqueeze(-1).expand(3, 10)  # [3, M=10], all heads agree
    target = optimistic_target(reward, next_values, 0.99, eta)
    assert torch.equal(target, reward + 0.99 * value)


def test_large_eta_is_finite_and_tends_to_the_max() -> None:
    next_values = t([0.0, 1.0, 500.0])
    target = optimistic_target(t(0.0), next_values, 0.9, 1e4)
    # (1/eta) log((e^0 + e^{9000} + e^{4.5e6}) / 3) = 450 - log(3) / 1e4 up to e^{-4.5e6}
    assert target.item() == pytest.approx(0.9 * 500.0 - math.log(3) / 1e4, abs=1e-10)


def test_bonus_is_non_negative_and_matches_the_cumulant_expansion() -> None:
    generator = torch.Generator().manual_seed(0)
    next_values = torch.randn(200, 7, generator=generator, dtype=torch.float64) * 3.0  # [200, M=7]
    for eta in (0.1, 1.0, 30.0):
        # the plain formula (1/eta) log mean exp(eta gamma v) - gamma mean v, accurate here;
        # Jensen makes it >= 0, so matching it checks the sign too
        direct = ((torch.logsumexp(eta * 0.95 * next_values, -1) - math.log(7)) / eta
                  - 0.95 * next_values.mean(-1))
        assert bool((direct > 0).all())
        torch.testing.assert_close(optimistic_bonus(next_values, 0.95, eta), direct,
                                   rtol=1e-12, atol=1e-12)
    variance = next_values.var(-1, unbiased=False)  # M_2, the ensemble's central 2nd moment
    for eta in (1e-4, 1e-8, 1e-13):
        leading = eta * 0.95**2 * variance / 2  # eq. 7.8's expansion, to first order in eta
        bonus = optimistic_bonus(next_values, 0.95, eta)
        # the next term is eta^2 gamma^3 M_3 / 6: relative error O(eta); 1e-9 for the
        # smallest eta (rounding alone would leave none of the bonus in logsumexp - log M)
        torch.testing.assert_close(bonus, leading, rtol=max(1e-9, 1e2 * eta), atol=0)


def test_bonus_of_a_known_spread() -> None:
    # two heads at -d and +d: U = (1/eta) log cosh(eta gamma d)
    d, gamma, eta = 2.0, 0.9, 0.7
    bonus = optimistic_bonus(t([-d, d]), gamma, eta)
    assert bonus.item() == pytest.approx(math.log(math.cosh(eta * gamma * d)) / eta, abs=1e-14)


def test_terminal_transition_target_is_its_reward() -> None:
    reward = t([1.0, 2.0])
    next_values = t([[5.0, -5.0], [3.0, 4.0]])
    gamma = 0.99 * (1 - t([1.0, 0.0]))  # first transition terminated
    target = optimistic_target(reward, next_values, gamma, 2.0)
    assert target[0].item() == 1.0
    expected = 2.0 + 0.5 * math.log((math.exp(2 * 0.99 * 3) + math.exp(2 * 0.99 * 4)) / 2)
    assert target[1].item() == pytest.approx(expected, abs=1e-12)


def test_gradient_is_gamma_times_the_belief_and_matches_finite_differences() -> None:
    next_values = t([0.3, -1.2, 2.0, 0.7]).requires_grad_()
    gamma, eta = 0.9, 1.7
    target = optimistic_target(t(0.0), next_values, gamma, eta)
    (grad,) = torch.autograd.grad(target, next_values)
    belief = torch.softmax(eta * gamma * next_values.detach(), -1)  # eq. 7.3
    torch.testing.assert_close(grad, gamma * belief, rtol=0, atol=1e-13)
    step = 1e-6
    for m in range(4):
        shift = torch.zeros(4, dtype=torch.float64)
        shift[m] = step
        plus = optimistic_target(t(0.0), next_values.detach() + shift, gamma, eta)
        minus = optimistic_target(t(0.0), next_values.detach() - shift, gamma, eta)
        assert ((plus - minus) / (2 * step)).item() == pytest.approx(grad[m].item(), abs=1e-8)


def test_exploration_target_is_zero_when_heads_agree_and_q_e_is_zero() -> None:
    next_q = t([[1.0, 3.0, -2.0]]).expand(4, 5, 3)  # [B=4, K=5, A=3]
    for eta in (0.0, 1e-9, 1.0, 1e5):
        target = exploration_target(next_q, torch.zeros(4, 3, dtype=torch.float64), 0.99, eta)
        assert torch.equal(target, torch.zeros(4, dtype=torch.float64))


def test_exploration_target_hand_computed() -> None:
    next_q = t([[0.0, 1.0], [1.0, 0.0]])  # [K=2, A=2]
    next_q_e = t([0.5, 0.0])  # [A=2]
    # w = (max(0.5, 1), max(1.5, 0)) = (1, 1.5), v = (1, 1); gamma = 1, eta = 1
    target = exploration_target(next_q, next_q_e, 1.0, 1.0)
    assert target.item() == pytest.approx(math.log((math.e + math.e**1.5) / 2) - 1.0, abs=1e-14)
    # eta = 0: gamma (mean w - mean v) = 0.8 * (1.25 - 1)
    assert exploration_target(next_q, next_q_e, 0.8, 0.0).item() == pytest.approx(0.2, abs=1e-15)


def test_unbiased_plus_exploration_target_is_the_obe_of_the_optimistic_heads() -> None:
    # Q~_k + Q_E must satisfy the OBE (eq. 7.4) over the optimistic heads Q~_k + Q_E
    generator = torch.Generator().manual_seed(1)
    next_q = torch.randn(6, 9, 4, generator=generator, dtype=torch.float64)  # [B=6, K=9, A=4]
    next_q_e = torch.rand(6, 4, generator=generator, dtype=torch.float64)  # [B, A]
    reward = torch.randn(6, generator=generator, dtype=torch.float64)
    gamma, eta = 0.97, 3.0
    unbiased = reward + gamma * next_q.amax(-1).mean(-1)  # eq. 7.9
    optimistic_heads = (next_q + next_q_e.unsqueeze(-2)).amax(-1)  # [B, K]
    torch.testing.assert_close(
        unbiased + exploration_target(next_q, next_q_e, gamma, eta),
        optimistic_target(reward, optimistic_heads, gamma, eta), rtol=0, atol=1e-12)


def test_belief_kl_exact_values() -> None:
    # v = (0, 1), gamma = eta = 1: b = (1, e) / (1 + e), KL = sum_m b_m log(2 b_m)
    belief = t([1.0, math.e]) / (1 + math.e)
    expected = (belief * torch.log(2 * belief)).sum().item()
    assert belief_kl(t([0.0, 1.0]), 1.0, 1.0).item() == pytest.approx(expected,
                                                                                  abs=1e-14)
    assert belief_kl(t([2.0, 2.0, 2.0]), 0.9, 5.0).item() == 0.0
    assert belief_kl(t([0.0, 1.0, 2.0]), 0.9, 0.0).item() == 0.0
    # one head far above the others: all belief on it, KL -> log M
    assert belief_kl(t([0.0, 0.0, 100.0]), 1.0, 10.0).item() == pytest.approx(
        math.log(3), abs=1e-12)


def test_update_eta_rule() -> None:
    assert update_eta(2.0, 0.0) == 4.0
    assert update_eta(2.0, 0.05) == pytest.approx(2.0, abs=1e-15)
    assert update_eta(2.0, 0.15) == pytest.approx(1.0, abs=1e-15)
    assert update_eta(3.0, 1.0) == pytest.approx(3.0 / 10.5, abs=1e-15)


def test_errors_name_the_problem() -> None:
    with pytest.raises(ValueError, match="violation_ratio"):
        update_eta(1.0, 1.5)
    with pytest.raises(ValueError, match="eta must be finite and > 0"):
        update_eta(0.0, 0.1)
    with pytest.raises(ValueError, match="eta must be finite"):
        optimistic_bonus(torch.zeros(3), 0.9, math.inf)
    with pytest.raises(ValueError, match="reward has shape"):
        optimistic_target(torch.zeros(2), torch.zeros(3, 4), 0.9, 1.0)
    with pytest.raises(ValueError, match="gamma has shape"):
        optimistic_target(torch.zeros(3), torch.zeros(3, 4), torch.zeros(4), 1.0)
    with pytest.raises(ValueError, match=r"next_q must be \[..., K, A\]"):
        exploration_target(torch.zeros(2, 3), torch.zeros(2), 0.9, 1.0)
    with pytest.raises(ValueError, match="M >= 1 heads"):
        belief_kl(torch.zeros(3, 0), 0.9, 1.0)


@pytest.mark.parametrize("spread", [1e-7, 0.99e-3, 1.01e-3, 0.3, 0.49, 0.51, 4.0, 300.0])
def test_bonus_agrees_with_a_50_digit_reference_in_every_regime(spread: float) -> None:
    from decimal import Decimal, getcontext

    getcontext().prec = 50
    heads = [-1.0, -0.3, 0.1, 0.2, 1.0]  # mean 0, largest |head| 1
    next_values = t(heads) * spread  # gamma = eta = 1: the spread picks the regime
    mean = sum((Decimal(v) for v in next_values.tolist()), Decimal(0)) / len(heads)
    log_mean_exp = (sum(((Decimal(v) - mean).exp() for v in next_values.tolist()), Decimal(0))
                    / len(heads)).ln()
    bonus = optimistic_bonus(next_values, 1.0, 1.0).item()
    # relative only (abs=0): the bonus is ~2e-15 at spread 1e-7 and ~2e-7 near 1e-3, below
    # pytest's default abs=1e-12 or within it of a wrong series term (a fourth-cumulant
    # error of m2^2 / 24 is ~7e-15, relative 3.5e-8, at spread 0.99e-3); achieved <= 4e-14
    assert bonus == pytest.approx(float(log_mean_exp), rel=1e-10, abs=0)
