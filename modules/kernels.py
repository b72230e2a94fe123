"""Product Gaussian kernels in log space, Nadaraya-Watson weights and bandwidth selection.

The kernels of NOPG (thesis section 5.2.1) are products of one-dimensional Gaussians,

    psi(x, y) = prod_k N(x_k; y_k, h_k^2),
    log psi(x, y) = -1/2 sum_k ((x_k - y_k) / h_k)^2 - sum_k log h_k - d/2 log(2 pi).

Nadaraya-Watson weights ``w_i(x) = psi(x, x_i) / sum_j psi(x, x_j)`` are a softmax of the log
kernels over the samples, so they never divide 0 by 0 far from the data: the nearest sample
(in bandwidth units) still gets weight 1. The normalising constant of the kernel cancels in
the weights, and the functions here that only feed weights drop it.

Bandwidths are chosen per dimension (appendix B.3.2): leave-one-out maximum-likelihood
cross-validation of a one-dimensional kernel density estimate of the dimension's distinct
values over a grid of candidates, falling back to Silverman's rule where cross-validation has
no interior optimum (the best candidate is the smallest or the largest, as for data on a
regular grid) or too few distinct values; the caller then multiplies them by hand-set factors.
Repeated values are dropped first because their leave-one-out likelihood grows without bound
as the bandwidth shrinks (clipped actions, grid datasets).
"""

from __future__ import annotations

import math

import torch

CV_GRID_SIZE = 40
CV_GRID_RANGE = (1e-2, 1e1)  # candidates, as multiples of Silverman's bandwidth
MIN_DISTINCT_VALUES = 5


def scaled_sq_distances(x: torch.Tensor, y: torch.Tensor, bandwidth: torch.Tensor) -> torch.Tensor:
    """``sum_k ((x_mk - y_nk) / h_k)^2`` for all pairs: ``x [m, d], y [n, d] -> [m, n]``."""
    check_bandwidth(bandwidth, x.shape[-1])
    x_scaled = x / bandwidth  # [m, d]
    y_scaled = y / bandwidth  # [n, d]
    sq = (
        x_scaled.pow(2).sum(-1, keepdim=True)  # [m, 1]
        - 2 * x_scaled @ y_scaled.T  # [m, n]
        + y_scaled.pow(2).sum(-1)  # [n]
    )
    return sq.clamp_min(0.0)


def log_gaussian_kernel(x: torch.Tensor, y: torch.Tensor, bandwidth: torch.Tensor, *,
                        normalized: bool = True) -> torch.Tensor:
    """``log psi(x_m, y_n)`` of the product Gaussian kernel: ``[m, d], [n, d] -> [m, n]``.

    With ``normalized=False`` the constant ``-sum_k log h_k - d/2 log 2 pi`` is left out (it
    cancels in Nadaraya-Watson weights).
    """
    log_k = -0.5 * scaled_sq_distances(x, y, bandwidth)
    if normalized:
        log_k = log_k - _log_normalizer(bandwidth)
    return log_k


def nadaraya_watson_weights(log_kernel: torch.Tensor) -> torch.Tensor:
    """Weights ``k_i / sum_j k_j`` over the last dim, from log kernels (a softmax)."""
    return torch.softmax(log_kernel, dim=-1)


def silverman_bandwidth(x: torch.Tensor) -> torch.Tensor:
    """Silverman's rule of thumb per dimension: ``sigma_k (4 / ((d + 2) n))^(1 / (d + 4))``.

    ``x [n, d]`` -> ``[d]``. Raises ``ValueError`` for fewer than two samples or a constant
    dimension (a zero bandwidth), naming the dimension.
    """
    n, d = _check_samples(x)
    std = x.std(dim=0)  # [d]
    constant = (std == 0).nonzero().flatten().tolist()
    if constant:
        raise ValueError(f"dimension(s) {constant} of the data are constant: no bandwidth can "
                         "be estimated from them; pass the bandwidths explicitly")
    return std * (4.0 / ((d + 2) * n)) ** (1.0 / (d + 4))


def cross_validated_bandwidth(x: torch.Tensor, *, max_samples: int = 1000,
                              generator: torch.Generator | None = None) -> torch.Tensor:
    """Per-dimension bandwidths by leave-one-out likelihood cross-validation, ``[n, d] -> [d]``.

    For each dimension the candidates are ``CV_GRID_SIZE`` log-spaced multiples (in
    ``CV_GRID_RANGE``) of Silverman's one-dimensional bandwidth of that dimension; the one
    maximising the leave-one-out log-likelihood of the 1-D kernel density estimate of the
    distinct values wins. Silverman's bandwidth is kept where the best candidate lies on the
    edge of the grid or the dimension has fewer than ``MIN_DISTINCT_VALUES`` distinct values.
    At most ``max_samples`` distinct values (drawn with ``generator``) enter the likelihood.
    """
    n, d = _check_samples(x)
    x = x.to(torch.float64)
    factors = torch.logspace(math.log10(CV_GRID_RANGE[0]), math.log10(CV_GRID_RANGE[1]),
                             CV_GRID_SIZE, dtype=torch.float64)  # [G]
    chosen = []
    for k in range(d):
        silverman = silverman_bandwidth(x[:, k : k + 1])[0]
        distinct = torch.unique(x[:, k])  # [u]
        if distinct.numel() > max_samples:
            distinct = distinct[torch.randperm(distinct.numel(), generator=generator)[:max_samples]]
        if distinct.numel() < MIN_DISTINCT_VALUES:
            chosen.append(silverman)
            continue
        sq_differences = (distinct[:, None] - distinct[None, :]).pow(2)  # [u, u]
        scores = torch.stack([_loo_log_likelihood(sq_differences, silverman * f)
                              for f in factors])
        best = int(scores.argmax())
        chosen.append(silverman if best in (0, CV_GRID_SIZE - 1) else silverman * factors[best])
    return torch.stack(chosen)


def _loo_log_likelihood(sq_differences: torch.Tensor, bandwidth: torch.Tensor) -> torch.Tensor:
    """Leave-one-out log-likelihood of a 1-D Gaussian KDE of ``u`` values, from their squared
    differences ``[u, u]`` -> ``[]``."""
    u = sq_differences.shape[0]
    log_k = sq_differences * (-0.5 / bandwidth.pow(2))  # [u, u]
    log_k.fill_diagonal_(-math.inf)
    log_normalizer = torch.log(bandwidth) + 0.5 * math.log(2 * math.pi) + math.log(u - 1)
    return (torch.logsumexp(log_k, dim=1) - log_normalizer).sum()


def _log_normalizer(bandwidth: torch.Tensor) -> torch.Tensor:
    return torch.log(bandwidth).sum() + 0.5 * bandwidth.shape[-1] * math.log(2 * math.pi)


def check_bandwidth(bandwidth: torch.Tensor, dim: int, name: str = "bandwidth") -> None:
    """Raises ValueError unless ``bandwidth`` is ``[dim]`` positive finite numbers."""
    if bandwidth.shape != (dim,):
        raise ValueError(f"{name} must have shape [{dim}], got {tuple(bandwidth.shape)}")
    if not bool((bandwidth > 0).all()) or not bool(bandwidth.isfinite().all()):
        raise ValueError(f"{name} must be positive and finite, got {bandwidth.tolist()}")


def _check_samples(x: torch.Tensor) -> tuple[int, int]:
    if x.ndim != 2:
        raise ValueError(f"samples must have shape [n, d], got {tuple(x.shape)}")
    if x.shape[0] < 2:
        raise ValueError(f"at least two samples are needed to choose a bandwidth, got {x.shape[0]}")
    return x.shape[0], x.shape[1]
