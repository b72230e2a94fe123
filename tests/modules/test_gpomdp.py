import math
from functools import partial

import pytest
import torch

from modules.gpomdp import (
    cumulative_log_weights,
    gpomdp_gradient,
    split_episodes,
    variance_minimising_baseline,
)

F64 = torch.float64

# Two episodes of two steps, one parameter: rho = [[2, 1], [1, 3]], S = [[0.5, -0.5], [1, 3]].
REWARDS = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=F64)
SCORES = torch.tensor([[[0.5], [-1.0]], [[1.0], [2.0]]], dtype=F64)
LOG_RATIOS = torch.log(torch.tensor([[2.0, 0.5], [1.0, 3.0]], dtype=F64))
GAMMA = 0.5


def test_hand_computed_two_step_case():
    # IS: t=0: (2*1*0.5 + 1*3*1)/2 = 2;  t=1: 0.5 * (1*2*(-0.5) + 3*4*3)/2 = 8.75
    plain = gpomdp_gradient(REWARDS, SCORES, LOG_RATIOS, gamma=GAMMA)
    torch.testing.assert_close(plain, torch.tensor([10.75], dtype=F64))
    # NIS: t=0 weights (2/3, 1/3): 1/3 + 1;  t=1 weights (1/4, 3/4): 0.5 * (-1/4 + 9)
    normalised = gpomdp_gradient(REWARDS, SCORES, LOG_RATIOS, gamma=GAMMA, normalised=True)
    torch.testing.assert_close(normalised, torch.tensor([4 / 3 + 4.375], dtype=F64))
    # baseline: t=0: rho^2 S^2 = (1, 1) -> b0 = (1 + 3)/2 = 2; t=1: (0.25, 81) -> b1
    b0, b1 = 2.0, (0.25 * 2 + 81 * 4) / 81.25
    baseline = variance_minimising_baseline(cumulative_log_weights(LOG_RATIOS),
                                            torch.cumsum(SCORES, 1), REWARDS,
                                            torch.ones(2, 2, dtype=torch.bool))
    torch.testing.assert_close(baseline, torch.tensor([[b0], [b1]], dtype=F64))
    with_baseline = gpomdp_gradient(REWARDS, SCORES, LOG_RATIOS, gamma=GAMMA, baseline=True)
    expected = ((2 * (1 - b0) * 0.5 + 1 * (3 - b0) * 1) / 2
                + GAMMA * (1 * (2 - b1) * -0.5 + 3 * (4 - b1) * 3) / 2)
    torch.testing.assert_close(with_baseline, torch.tensor([expected], dtype=F64))
    both = gpomdp_gradient(REWARDS, SCORES, LOG_RATIOS, gamma=GAMMA, normalised=True,
                           baseline=True)
    expected = ((2 / 3) * (1 - b0) * 0.5 + (1 / 3) * (3 - b0) * 1
                + GAMMA * ((1 / 4) * (2 - b1) * -0.5 + (3 / 4) * (4 - b1) * 3))
    torch.testing.assert_close(both, torch.tensor([expected], dtype=F64))


def random_episodes(e=6, t=5, p=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(e, t, generator=g, dtype=F64), torch.randn(e, t, p, generator=g, dtype=F64),
            0.3 * torch.randn(e, t, generator=g, dtype=F64))


def plain_gpomdp(rewards, scores, gamma):
    """(1/E) sum_e sum_t gamma^t r_et sum_{i<=t} score_ei, by loops."""
    e, t, p = scores.shape
    total = torch.zeros(p, dtype=F64)
    for i in range(e):
        for step in range(t):
            total += gamma**step * rewards[i, step] * scores[i, : step + 1].sum(0)
    return total / e


@pytest.mark.parametrize("normalised", [False, True])
def test_on_policy_weights_one_reduce_to_plain_gpomdp(normalised):
    rewards, scores, _ = random_episodes()
    zeros = torch.zeros_like(rewards)
    estimate = gpomdp_gradient(rewards, scores, zeros, gamma=0.9, normalised=normalised)
    torch.testing.assert_close(estimate, plain_gpomdp(rewards, scores, 0.9))


def test_normalised_weights_are_invariant_to_a_constant_log_ratio_shift():
    rewards, scores, log_ratios = random_episodes(seed=1)
    a = gpomdp_gradient(rewards, scores, log_ratios, gamma=0.9, normalised=True)
    # multiplying every rho_{e,t} of a step by the same factor (here e^{2(t+1)}) changes nothing
    b = gpomdp_gradient(rewards, scores, log_ratios + 2.0, gamma=0.9, normalised=True)
    torch.testing.assert_close(a, b)
    c = gpomdp_gradient(rewards, scores, log_ratios + 2.0, gamma=0.9)
    assert not torch.allclose(a, c)


def test_baseline_makes_the_estimate_invariant_to_a_reward_shift():
    # the fitted baseline moves with the rewards, so (r - b) and the estimate are unchanged
    rewards, scores, log_ratios = random_episodes(seed=2)
    for normalised in (False, True):
        a = gpomdp_gradient(rewards, scores, log_ratios, gamma=0.9, normalised=normalised,
                            baseline=True)
        b = gpomdp_gradient(rewards + 7.0, scores, log_ratios, gamma=0.9,
                            normalised=normalised, baseline=True)
        torch.testing.assert_close(a, b)
        no_baseline = gpomdp_gradient(rewards + 7.0, scores, log_ratios, gamma=0.9,
                                      normalised=normalised)
        assert not torch.allclose(a, no_baseline)


def test_padding_is_ignored_and_an_episode_adds_nothing_after_its_end():
    rewards, scores, log_ratios = random_episodes(e=3, t=4, p=2, seed=3)
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[2, 2:] = False  # the third episode has two steps
    garbage = rewards.clone(), scores.clone(), log_ratios.clone()
    for x in garbage:
        x[2, 2:] = 1e6
    for normalised in (False, True):
        for baseline in (False, True):
            clean = tuple(x.clone() for x in (rewards, scores, log_ratios))
            for x in clean:
                x[2, 2:] = 0.0
            gradient = partial(gpomdp_gradient, gamma=0.8, mask=mask, normalised=normalised,
                               baseline=baseline)
            torch.testing.assert_close(gradient(*garbage), gradient(*clean))
    # on-policy: the mean over the 3 episodes of each one's own sum, the third's of 2 steps
    zeros = torch.zeros_like(rewards)
    cumulative = torch.cumsum(scores, 1)
    expected = sum(0.8**t * (rewards[:, t, None] * cumulative[:, t])[mask[:, t]].sum(0) / 3
                   for t in range(4))
    for normalised in (False, True):
        estimate = gpomdp_gradient(rewards, scores, zeros, gamma=0.8, mask=mask,
                                   normalised=normalised)
        torch.testing.assert_close(estimate, expected)


def test_episodes_of_unequal_length_hand_computed():
    # on-policy, one parameter: episode 0 one step (r 1, score 1), episode 1 two steps
    # (r 1, 1; scores 1, 1): (1/E) sum_e sum_t r S_cum = (1 + (1 + 2)) / 2 = 2 (gamma 1)
    rewards = torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=F64)
    scores = torch.ones(2, 2, 1, dtype=F64)
    mask = torch.tensor([[True, False], [True, True]])
    for normalised in (False, True):
        estimate = gpomdp_gradient(rewards, scores, torch.zeros(2, 2), gamma=1.0, mask=mask,
                                   normalised=normalised)
        torch.testing.assert_close(estimate, torch.tensor([2.0], dtype=F64))


def test_importance_sampling_is_unbiased_on_a_gaussian_bandit():
    """One step, pi_theta = N(theta, 1), r = -a^2: J = -(theta^2 + 1), grad J = -2 theta."""
    theta, theta_b, n = 0.7, 0.2, 400_000
    g = torch.Generator().manual_seed(0)
    actions = theta_b + torch.randn(n, 1, generator=g, dtype=F64)  # [E, T=1]
    log_ratios = (-0.5 * (actions - theta) ** 2) - (-0.5 * (actions - theta_b) ** 2)
    scores = (actions - theta)[..., None]  # d/dtheta log N(a; theta, 1)
    rewards = -(actions**2)
    for normalised in (False, True):
        for baseline in (False, True):
            estimate = gpomdp_gradient(rewards, scores, log_ratios, gamma=0.9,
                                       normalised=normalised, baseline=baseline)
            assert abs(estimate.item() - (-2 * theta)) < 0.02, (normalised, baseline)


def test_split_episodes_pads_and_masks():
    episode = torch.tensor([0, 0, 0, 1, 1, 2])
    values = torch.arange(6, dtype=F64)
    pairs = torch.arange(12, dtype=F64).reshape(6, 2)
    padded, padded_pairs, mask = split_episodes(episode, values, pairs)
    torch.testing.assert_close(padded, torch.tensor([[0, 1, 2], [3, 4, 0], [5, 0, 0]],
                                                    dtype=F64))
    assert padded_pairs.shape == (3, 3, 2)
    torch.testing.assert_close(padded_pairs[1, 1], pairs[4])
    assert mask.tolist() == [[True, True, True], [True, True, False], [True, False, False]]


def test_split_episodes_rejects_interleaved_episodes():
    with pytest.raises(ValueError, match="contiguous"):
        split_episodes(torch.tensor([0, 1, 0]), torch.zeros(3))
    with pytest.raises(ValueError, match="rows"):
        split_episodes(torch.tensor([0, 0]), torch.zeros(3))


def test_bad_inputs_raise_with_a_reason():
    rewards, scores, log_ratios = random_episodes()
    bad = log_ratios.clone()
    bad[0, 0] = math.inf
    with pytest.raises(ValueError, match="log_ratios contains NaN or inf"):
        gpomdp_gradient(rewards, scores, bad, gamma=0.9)
    with pytest.raises(ValueError, match="scores must be"):
        gpomdp_gradient(rewards, scores[:, :, 0], log_ratios, gamma=0.9)
    with pytest.raises(ValueError, match="gamma"):
        gpomdp_gradient(rewards, scores, log_ratios, gamma=1.5)
    mask = torch.ones_like(rewards, dtype=torch.bool)
    mask[:, -1] = False
    with pytest.raises(ValueError, match="padding in every episode"):
        gpomdp_gradient(rewards, scores, log_ratios, gamma=0.9, mask=mask)
