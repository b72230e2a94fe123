r"""G(PO)MDP policy-gradient estimators with path-wise importance sampling (thesis eq. 5.3).

From episodes :math:`e = 1 \dots E` of a behaviour policy :math:`\pi_\beta`, with per-step
rewards :math:`r_{e,t}`, scores :math:`\nabla_\theta \log \pi_\theta(a_{e,t} \mid s_{e,t})`
and log-ratios :math:`\ell_{e,t} = \log \pi_\theta(a_{e,t} \mid s_{e,t}) -
\log \pi_\beta(a_{e,t} \mid s_{e,t})`, define the cumulative score and the path-wise weight

.. math::

    S_{e,t} = \sum_{i=0}^{t} \nabla_\theta \log \pi_\theta(a_{e,i} \mid s_{e,i}), \qquad
    \rho_{e,t} = \prod_{z=0}^{t} \frac{\pi_\theta(a_{e,z} \mid s_{e,z})}
                                    {\pi_\beta(a_{e,z} \mid s_{e,z})}
               = \exp \sum_{z=0}^{t} \ell_{e,z}.

The estimators (:func:`gpomdp_gradient`), with :math:`E_t` the episodes that reach step
:math:`t` and an optional per-step, per-parameter baseline :math:`b_{t,k}`:

- importance sampling (eq. 5.3, unbiased):
  :math:`\hat g_k = \sum_t \gamma^t \frac{1}{E} \sum_{e \in E_t}
  \rho_{e,t} (r_{e,t} - b_{t,k}) S_{e,t,k}`: the mean over episodes of each episode's sum,
  an episode adding nothing after its end (eq. 5.3's expectation is over whole episodes);
- normalised (weighted, self-normalised) importance sampling, per decision:
  :math:`\hat g_k = \sum_t \gamma^t \sum_{e \in E_t} w_{e,t} (r_{e,t} - b_{t,k}) S_{e,t,k}`,
  :math:`w_{e,t} = \rho_{e,t} / \sum_{e'} \rho_{e',t}` over all episodes, an episode that
  has ended keeping its last :math:`\rho` (a softmax of the cumulative log-ratios over
  episodes; biased, consistent, far lower variance).

With ``baseline=True``, :math:`b_{t,k}` is the variance-minimising per-step baseline of
G(PO)MDP (Peters & Schaal, 2008), importance-weighted
(:func:`variance_minimising_baseline`):

.. math::

    b_{t,k} = \frac{\sum_{e \in E_t} \rho_{e,t}^2 S_{e,t,k}^2 \, r_{e,t}}
                   {\sum_{e \in E_t} \rho_{e,t}^2 S_{e,t,k}^2},

the minimiser of the second moment :math:`\mathbb{E}[(\rho_t (r_t - b) S_{t,k})^2]` of one
step's term, estimated from the same episodes (so it adds a small bias, as the thesis notes
for its generalised baselines). It is invariant to rescaling :math:`\rho_{\cdot,t}`, so the
plain and the normalised estimators share it. Where every :math:`S_{e,t,k}` is 0 the term
vanishes whatever the baseline, and :math:`b_{t,k} = 0` is used.

On-policy data (all log-ratios 0, so :math:`\rho = w E = 1`) reduce both to plain
G(PO)MDP, :math:`\frac{1}{E} \sum_e \sum_{t < T_e} \gamma^t (r_{e,t} - b_{t,k})
S_{e,t,k}`, whatever the episodes' lengths :math:`T_e`.

Everything is computed in float64; weights come from cumulative log-ratios (log space).
Shapes: ``E`` episodes padded to ``T`` steps, ``p`` policy parameters; ``mask [E, T]``
marks the real steps, each episode's real steps first (:func:`split_episodes` builds
this layout from a flat transition dataset).
"""

from __future__ import annotations

import torch

__all__ = [
    "cumulative_log_weights",
    "gpomdp_gradient",
    "split_episodes",
    "variance_minimising_baseline",
]


def split_episodes(episode: torch.Tensor, *values: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Flat transitions ``[n, ...]`` grouped into padded episodes ``[E, T, ...]``.

    Args:
        episode: ``[n]`` integer episode ids; each episode's transitions must be contiguous
            and in time order (as collectors and ``lqg_behaviour_dataset`` write them).
        values: tensors ``[n, ...]`` to regroup.

    Returns:
        The regrouped ``values`` (``[E, T, ...]``, zero-padded), then ``mask [E, T]``
        (True on real steps). Episodes keep their order of first appearance.

    Raises:
        ValueError: if ``episode`` is not 1-D, a value does not have ``n`` rows, or an
            episode's transitions are not contiguous.
    """
    if episode.ndim != 1 or episode.shape[0] == 0:
        raise ValueError(f"episode must be a non-empty 1-D tensor of ids, got shape "
                         f"{tuple(episode.shape)}")
    n = episode.shape[0]
    for i, value in enumerate(values):
        if value.shape[:1] != (n,):
            raise ValueError(f"value {i} has shape {tuple(value.shape)}, expected {n} rows "
                             "(one per transition)")
    ids, lengths = torch.unique_consecutive(episode, return_counts=True)
    if ids.unique().numel() != ids.numel():
        raise ValueError("the transitions of an episode must be contiguous (sort them by "
                         "episode, then time)")
    num_episodes, horizon = ids.numel(), int(lengths.max())
    starts = torch.cumsum(lengths, 0) - lengths  # [E]
    step = torch.arange(n) - torch.repeat_interleave(starts, lengths)  # [n]
    row = torch.repeat_interleave(torch.arange(num_episodes), lengths)  # [n]
    mask = torch.zeros(num_episodes, horizon, dtype=torch.bool)
    mask[row, step] = True
    out = []
    for value in values:
        padded = value.new_zeros((num_episodes, horizon, *value.shape[1:]))
        padded[row, step] = value
        out.append(padded)
    return (*out, mask)


def cumulative_log_weights(log_ratios: torch.Tensor, mask: torch.Tensor | None = None,
                           ) -> torch.Tensor:
    r"""``log rho_{e,t} = sum_{z <= t} l_{e,z}`` ``[E, T]`` (float64), -inf on padding."""
    log_ratios, mask = _check(log_ratios, mask)
    cumulative = torch.cumsum(log_ratios.masked_fill(~mask, 0.0), dim=1)
    return cumulative.masked_fill(~mask, -torch.inf)


def variance_minimising_baseline(log_weights: torch.Tensor, cumulative_scores: torch.Tensor,
                                 rewards: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    r"""The per-step, per-parameter baseline :math:`b_{t,k}` of the module doc, ``[T, p]``.

    Args:
        log_weights: ``[E, T]`` :math:`\log\rho_{e,t}` (-inf on padding).
        cumulative_scores: ``[E, T, p]`` :math:`S_{e,t}`.
        rewards: ``[E, T]``.
        mask: ``[E, T]``.
    """
    # rho^2 rescaled per step (the baseline is invariant to it): w = softmax over episodes
    w = torch.softmax(log_weights, dim=0).masked_fill(~mask, 0.0)  # [E, T]
    weight = (w.square()[..., None] * cumulative_scores.square())  # [E, T, p]
    numerator = (weight * rewards[..., None]).sum(0)  # [T, p]
    denominator = weight.sum(0)  # [T, p]
    safe = torch.where(denominator > 0, denominator, torch.ones_like(denominator))
    return torch.where(denominator > 0, numerator / safe, torch.zeros_like(numerator))


def gpomdp_gradient(rewards: torch.Tensor, scores: torch.Tensor, log_ratios: torch.Tensor, *,
                    gamma: float, mask: torch.Tensor | None = None, normalised: bool = False,
                    baseline: bool = False) -> torch.Tensor:
    r"""The G(PO)MDP gradient estimate with path-wise importance sampling (module doc).

    Args:
        rewards: ``[E, T]`` :math:`r_{e,t}`.
        scores: ``[E, T, p]`` per-step :math:`\nabla_\theta \log\pi_\theta(a_{e,t}|s_{e,t})`.
        log_ratios: ``[E, T]`` per-step :math:`\log\pi_\theta - \log\pi_\beta` (zeros for
            on-policy data).
        gamma: discount factor in [0, 1].
        mask: ``[E, T]`` real steps (default: all).
        normalised: self-normalise the weights over episodes at every step.
        baseline: subtract the variance-minimising baseline.

    Returns:
        ``[p]`` float64.

    Raises:
        ValueError: on mismatched shapes, non-finite input, a ``gamma`` outside [0, 1], a
            step ``t`` that no episode reaches (a padding-only column of ``mask``), or plain
            importance weights that overflow.
    """
    log_ratios, mask = _check(log_ratios, mask)
    rewards = rewards.to(torch.float64)
    scores = scores.to(torch.float64)
    if rewards.shape != log_ratios.shape:
        raise ValueError(f"rewards {tuple(rewards.shape)} and log_ratios "
                         f"{tuple(log_ratios.shape)} must both be [E, T]")
    if scores.ndim != 3 or scores.shape[:2] != rewards.shape:
        raise ValueError(f"scores must be [E, T, p] with [E, T] = {tuple(rewards.shape)}, got "
                         f"{tuple(scores.shape)}")
    for name, value in (("rewards", rewards), ("scores", scores)):
        if not bool(value[mask].isfinite().all()):
            raise ValueError(f"{name} contains NaN or inf on real steps")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if not bool(mask.any(0).all()):
        raise ValueError("some step t is padding in every episode: trim mask to the longest "
                         "episode")
    rewards = rewards.masked_fill(~mask, 0.0)
    cumulative_scores = torch.cumsum(scores.masked_fill(~mask[..., None], 0.0), dim=1)
    log_w = cumulative_log_weights(log_ratios, mask)  # [E, T], -inf on padding
    if normalised:
        # an ended episode keeps its last log rho in the normaliser (padding comes last)
        kept = torch.cumsum(log_ratios.masked_fill(~mask, 0.0), dim=1)  # [E, T]
        weights = torch.softmax(kept, dim=0)  # [E, T], sums to 1 over episodes at each t
    else:
        weights = log_w.exp() / rewards.shape[0]  # rho / E, 0 on padding
        if not bool(weights.isfinite().all()):
            raise ValueError("the importance weights overflow float64 (cumulative log-ratios "
                             f"up to {float(log_w.max()):.0f}): use normalised=True")
    if baseline:
        advantage = rewards[..., None] - variance_minimising_baseline(
            log_w, cumulative_scores, rewards, mask)  # [E, T, p]
    else:
        advantage = rewards[..., None].expand_as(cumulative_scores)
    discounts = gamma ** torch.arange(rewards.shape[1], dtype=torch.float64)  # [T]
    terms = (discounts * weights)[..., None] * advantage * cumulative_scores  # [E, T, p]
    return terms.masked_fill(~mask[..., None], 0.0).sum((0, 1))


def _check(log_ratios: torch.Tensor, mask: torch.Tensor | None) -> tuple[torch.Tensor,
                                                                         torch.Tensor]:
    if log_ratios.ndim != 2:
        raise ValueError(f"log_ratios must be [E, T], got {tuple(log_ratios.shape)}")
    log_ratios = log_ratios.to(torch.float64)
    if mask is None:
        mask = torch.ones(log_ratios.shape, dtype=torch.bool)
    if mask.shape != log_ratios.shape or mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool [E, T] = {tuple(log_ratios.shape)}, got "
                         f"{mask.dtype} {tuple(mask.shape)}")
    if not bool(log_ratios[mask].isfinite().all()):
        raise ValueError("log_ratios contains NaN or inf on real steps (does the behaviour "
                         "policy give the data zero density?)")
    return log_ratios, mask
