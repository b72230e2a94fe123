import math

import pytest
import torch

from modules.kernels import (
    CV_GRID_RANGE,
    CV_GRID_SIZE,
    cross_validated_bandwidth,
    log_gaussian_kernel,
    nadaraya_watson_weights,
    scaled_sq_distances,
    silverman_bandwidth,
)


def test_log_kernel_is_the_product_of_gaussian_densities():
    x = torch.tensor([[0.0, 1.0], [2.0, -1.0]], dtype=torch.float64)
    y = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
    h = torch.tensor([0.5, 2.0], dtype=torch.float64)
    expected = torch.tensor([
        [math.log(_normal_pdf(0.0, 0.5, 0.5) * _normal_pdf(1.0, 0.0, 2.0))],
        [math.log(_normal_pdf(2.0, 0.5, 0.5) * _normal_pdf(-1.0, 0.0, 2.0))],
    ], dtype=torch.float64)
    torch.testing.assert_close(log_gaussian_kernel(x, y, h), expected, rtol=1e-12, atol=1e-12)
    unnormalised = log_gaussian_kernel(x, y, h, normalized=False)
    torch.testing.assert_close(unnormalised, -0.5 * torch.tensor([[1.0 + 0.25], [9.0 + 0.25]],
                                                                 dtype=torch.float64))


def test_weights_far_from_the_data_go_to_the_nearest_sample_not_nan():
    samples = torch.tensor([[0.0], [1.0], [3.0]], dtype=torch.float64)
    far = torch.tensor([[1e3], [-1e3]], dtype=torch.float64)
    h = torch.tensor([0.01], dtype=torch.float64)
    weights = nadaraya_watson_weights(log_gaussian_kernel(far, samples, h))
    torch.testing.assert_close(weights, torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
                                                     dtype=torch.float64))


def test_weights_sum_to_one_and_match_the_ratio_of_kernels():
    x = torch.randn(7, 3, dtype=torch.float64)
    y = torch.randn(5, 3, dtype=torch.float64)
    h = torch.tensor([0.7, 1.1, 0.4], dtype=torch.float64)
    kernel = log_gaussian_kernel(x, y, h).exp()
    weights = nadaraya_watson_weights(log_gaussian_kernel(x, y, h, normalized=False))
    torch.testing.assert_close(weights, kernel / kernel.sum(-1, keepdim=True))


def test_scaled_distances_match_the_definition():
    x = torch.randn(4, 2, dtype=torch.float64)
    y = torch.randn(3, 2, dtype=torch.float64)
    h = torch.tensor([0.3, 2.0], dtype=torch.float64)
    expected = (((x[:, None] - y[None]) / h) ** 2).sum(-1)
    torch.testing.assert_close(scaled_sq_distances(x, y, h), expected)


def test_silverman_rule_value():
    x = torch.tensor([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0], [3.0, 6.0]], dtype=torch.float64)
    std = x.std(0)
    expected = std * (4.0 / (4 * 4)) ** (1 / 6)
    torch.testing.assert_close(silverman_bandwidth(x), expected)


def test_cross_validation_finds_a_sensible_bandwidth_for_gaussian_data():
    x = torch.randn(500, 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    h = cross_validated_bandwidth(x)
    assert 0.15 < float(h) < 0.7  # the density-optimal bandwidth for N(0, 1), n = 500 is ~0.3


def test_cross_validation_scales_with_the_data():
    x = torch.randn(300, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    h = cross_validated_bandwidth(x)
    h_scaled = cross_validated_bandwidth(x * torch.tensor([10.0, 0.1], dtype=torch.float64))
    torch.testing.assert_close(h_scaled, h * torch.tensor([10.0, 0.1], dtype=torch.float64))


def test_cross_validation_picks_the_leave_one_out_likelihood_argmax_for_two_clusters():
    # two tight clusters 10 apart: Silverman's rule sees the spread between them (std ~5.3,
    # h ~3.5), the leave-one-out likelihood prefers the clusters' own scale (~0.17)
    values = [-0.21, -0.07, 0.0, 0.04, 0.16, 9.83, 9.95, 10.0, 10.12, 10.3]
    silverman = _silverman_1d(values)
    scores = [_loo_log_likelihood(values, silverman * f) for f in _candidate_factors()]
    best = max(range(len(scores)), key=scores.__getitem__)
    assert 0 < best < len(scores) - 1  # an interior optimum: no fallback
    assert min(scores[best] - scores[best - 1], scores[best] - scores[best + 1]) > 0.05
    h = cross_validated_bandwidth(torch.tensor(values, dtype=torch.float64)[:, None])
    torch.testing.assert_close(h, torch.tensor([silverman * _candidate_factors()[best]],
                                               dtype=torch.float64), rtol=1e-10, atol=0.0)
    assert float(h) < 0.1 * silverman


def test_cross_validation_falls_back_to_silverman_when_the_optimum_is_the_smallest_candidate():
    # near-duplicate pairs (1e-6 apart, yet distinct): the leave-one-out likelihood keeps
    # growing as h shrinks, down to the grid's smallest candidate, 0.01 x Silverman
    values = [0.0, 1e-6, 1.0, 1.0 + 1e-6, 2.5, 2.5 + 1e-6, 4.0, 4.0 + 1e-6]
    silverman = _silverman_1d(values)
    scores = [_loo_log_likelihood(values, silverman * f) for f in _candidate_factors()]
    assert max(range(len(scores)), key=scores.__getitem__) == 0
    h = cross_validated_bandwidth(torch.tensor(values, dtype=torch.float64)[:, None])
    torch.testing.assert_close(h, torch.tensor([silverman], dtype=torch.float64),
                               rtol=1e-12, atol=0.0)


def test_repeated_values_fall_back_to_silverman():
    x = torch.tensor([[-2.0], [2.0]] * 50, dtype=torch.float64)
    torch.testing.assert_close(cross_validated_bandwidth(x), silverman_bandwidth(x))


@pytest.mark.parametrize("bad, message", [
    (torch.tensor([0.0, 1.0]), "positive and finite"),
    (torch.tensor([1.0]), r"shape \[2\]"),
    (torch.tensor([float("nan"), 1.0]), "positive and finite"),
])
def test_bad_bandwidth_is_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        scaled_sq_distances(torch.zeros(1, 2), torch.zeros(1, 2), bad)


def test_bandwidth_of_degenerate_data_is_refused():
    with pytest.raises(ValueError, match=r"dimension\(s\) \[1\] of the data are constant"):
        silverman_bandwidth(torch.tensor([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="at least two samples"):
        cross_validated_bandwidth(torch.zeros(1, 3))


def _normal_pdf(x: float, mean: float, std: float) -> float:
    return math.exp(-0.5 * ((x - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi))


def _candidate_factors() -> list[float]:
    # CV_GRID_SIZE multiples of Silverman's bandwidth, log-spaced over CV_GRID_RANGE
    lo, hi = (math.log10(v) for v in CV_GRID_RANGE)
    return [10 ** (lo + (hi - lo) * g / (CV_GRID_SIZE - 1)) for g in range(CV_GRID_SIZE)]


def _silverman_1d(values: list[float]) -> float:
    # sigma (4 / (3 n))^(1/5), sigma the unbiased standard deviation
    n = len(values)
    mean = sum(values) / n
    sigma = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return sigma * (4 / (3 * n)) ** 0.2


def _loo_log_likelihood(values: list[float], h: float) -> float:
    # sum_i log( 1/(u-1) sum_{j != i} N(x_i; x_j, h^2) ), by brute force
    u = len(values)
    return sum(math.log(sum(_normal_pdf(x, y, h) for j, y in enumerate(values) if j != i)
                        / (u - 1)) for i, x in enumerate(values))
