"""The optimistic Bellman equation over a Q ensemble (thesis chapter 7): operators and ODQNLoss.

Given an ensemble ``{Q_m}_{m=1..M}`` and, for one transition ``(s, a, r, s')``, the heads'
next values ``v_m = max_a' Q_m(s', a')``, the optimistic Bellman equation (OBE, eq. 7.4) is

    Q(s, a) = r + (1 / eta) log( (1/M) sum_m exp(eta gamma v_m) )        (eta != 0)
    Q(s, a) = r + gamma (1/M) sum_m v_m                                    (eta == 0),

the value of the belief ``b = softmax(eta gamma v)`` (eq. 7.3) that maximises the expected
next value minus ``KL(b || uniform) / eta`` (Problem 1). Written as the ordinary ensemble-mean
target plus a bonus (eq. 7.6-7.7),

    Q(s, a) = r + gamma mean_m v_m + U,
    U = (1 / eta) log mean_m exp(eta gamma (v_m - mean_k v_k))  >= 0   (Jensen, eta > 0),

and for small ``eta`` the bonus is ``U = eta gamma^2 Var_m(v_m) / 2 + O(eta^2)`` (the cumulant
expansion of eq. 7.8; the leading term printed there, ``eta gamma M_2``, lacks the factor
``gamma / 2``). ``U`` is computed from the centred values (a cumulant series or
``log1p(mean(expm1(.)))`` where they are small, ``logsumexp`` where they are large), so that
it keeps its relative accuracy for any ``eta`` and is exactly 0 when all heads agree.

**Explicit exploration** (eq. 7.9-7.13). The ensemble is split into an exploration head
``Q_E`` and ``K`` ordinary heads ``Q~_k``, each optimistic head being ``Q_k = Q~_k + Q_E``.
The ordinary heads follow the unbiased ensemble equation (eq. 7.9-7.10),

    Q~_k(s, a) = r + gamma (1/K) sum_j max_a' Q~_j(s', a'),

and applying the OBE (eq. 7.4) to the optimistic heads over the same ``K`` members gives,
with ``w_j = max_a' (Q~_j + Q_E)(s', a')`` and ``v_j = max_a' Q~_j(s', a')``,

    Q_E(s, a) = Q_k(s, a) - Q~_k(s, a)
              = (1 / eta) log( (1/K) sum_j exp(eta gamma w_j) ) - gamma (1/K) sum_j v_j
              = gamma (mean_j w_j - mean_j v_j) + U(w).

This is the exploration head's target, a Bellman equation for ``Q_E`` with the intrinsic
reward ``U(w)`` and no extrinsic reward. The printed eq. 7.11, 7.13 and Definition 14 garble
it: the average runs over the ``K = M - 1`` ordinary heads (dividing by ``M`` would give a
non-zero target when all heads agree and ``Q_E = 0``), ``gamma`` multiplies the whole
``max_a' (Q~_j + Q_E)``, and Definition 14's ``r_t`` belongs to the ordinary heads only
(``Q~ + Q_E`` would count it twice). With all heads equal and ``Q_E = 0`` the target is
exactly 0.

**Adaptive eta** (Problem 2, eq. 7.14-7.15): the constraint ``KL(b || uniform) <= iota_max``
per transition is enforced by counting the fraction ``rho`` of violated constraints and
setting ``eta <- eta / (0.5 + 10 rho)``.

Shapes: ``[...]`` is any batch shape; ``gamma`` is a float or a tensor of shape ``[...]``
(e.g. ``gamma * (1 - terminated)``), so that a terminal transition's target is its reward.

:class:`ODQNLoss` wires these operators into a TorchRL loss over an ensemble Q-network
(eq. 7.13, Algorithm 3); ``modules.tabular`` uses them for OQL and ``modules.bdqn`` holds the
ensemble without an exploration head.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.objectives.utils import distance_loss

from modules.ensembles import EnsembleQLoss, masked_head_loss

__all__ = [
    "ODQNLoss",
    "belief_kl",
    "exploration_target",
    "optimistic_bonus",
    "optimistic_target",
    "update_eta",
]

# regimes of |eta gamma (v_m - mean v)|: cumulant series, then log1p/expm1, then logsumexp
_CUMULANT_RANGE = 1e-3
_SERIES_RANGE = 0.5


def optimistic_bonus(next_values: Tensor, gamma: float | Tensor, eta: float) -> Tensor:
    """The exploration bonus ``U`` of eq. 7.7: ``[...]`` from ``next_values [..., M]``.

    ``U = (1/eta) log mean_m exp(eta gamma v_m) - gamma mean_m v_m``; 0 for ``eta = 0``,
    ``>= 0`` for ``eta > 0`` (``<= 0`` for a pessimistic ``eta < 0``).
    """
    eta = _check_eta(eta)
    _check_values(next_values, "next_values")
    if eta == 0.0:
        return torch.zeros_like(next_values[..., 0])
    scaled = _scale(next_values, gamma)  # [..., M] gamma v_m
    centred = eta * (scaled - scaled.mean(-1, keepdim=True))  # [..., M]
    return _log_mean_exp_of_centred(centred) / eta


def optimistic_target(reward: Tensor, next_values: Tensor, gamma: float | Tensor,
                      eta: float) -> Tensor:
    """The OBE target of eq. 7.4: ``reward [...]`` and ``next_values [..., M]`` -> ``[...]``.

    ``eta = 0`` gives the ensemble-mean target ``reward + gamma mean_m next_values``.
    """
    _check_values(next_values, "next_values")
    if reward.shape != next_values.shape[:-1]:
        raise ValueError(f"reward has shape {tuple(reward.shape)}, expected the batch shape "
                         f"{tuple(next_values.shape[:-1])} of next_values")
    mean = _scale(next_values, gamma).mean(-1)  # [...]
    return reward + mean + optimistic_bonus(next_values, gamma, eta)


def exploration_target(next_q: Tensor, next_q_e: Tensor, gamma: float | Tensor,
                       eta: float) -> Tensor:
    """The exploration head's target (eq. 7.11, first term of eq. 7.13, derived above).

    Args:
        next_q: ``[..., K, A]`` the ``K`` ordinary heads' ``Q~_k(s', .)``.
        next_q_e: ``[..., A]`` the exploration head's ``Q_E(s', .)``.
        gamma: discount, a float or ``[...]``.
        eta: the optimism temperature.

    Returns:
        ``[...]``: ``gamma (mean_k w_k - mean_k v_k) + U(w)`` with
        ``w_k = max_a (Q~_k + Q_E)(s', a)`` and ``v_k = max_a Q~_k(s', a)``.
    """
    return _exploration_terms(next_q, next_q_e, gamma, eta)[0]


def _exploration_terms(next_q: Tensor, next_q_e: Tensor, gamma: float | Tensor,
                       eta: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`exploration_target`'s value ``[...]`` with its parts: ``w [..., K]``,
    ``v [..., K]`` and the bonus ``U(w) [...]``."""
    if next_q.dim() < 2 or next_q_e.shape != next_q.shape[:-2] + next_q.shape[-1:]:
        raise ValueError(f"next_q must be [..., K, A] and next_q_e [..., A]; got "
                         f"{tuple(next_q.shape)} and {tuple(next_q_e.shape)}")
    optimistic = (next_q + next_q_e.unsqueeze(-2)).amax(-1)  # [..., K] w_k
    unbiased = next_q.amax(-1)  # [..., K] v_k
    propagated = _scale(optimistic - unbiased, gamma).mean(-1)  # [...]
    bonus = optimistic_bonus(optimistic, gamma, eta)  # [...]
    return propagated + bonus, optimistic, unbiased, bonus


def belief_kl(next_values: Tensor, gamma: float | Tensor, eta: float) -> Tensor:
    """``KL(b || uniform)`` of the OBE's belief ``b = softmax(eta gamma v)`` (eq. 7.3, 7.14).

    ``next_values [..., M]`` -> ``[...]``, in ``[0, log M]``; 0 for ``eta = 0``.
    """
    eta = _check_eta(eta)
    _check_values(next_values, "next_values")
    log_belief = torch.log_softmax(eta * _scale(next_values, gamma), dim=-1)  # [..., M]
    kl = (log_belief.exp() * (log_belief + math.log(next_values.shape[-1]))).sum(-1)
    return kl.clamp_min(0.0)


def update_eta(eta: float, violation_ratio: float) -> float:
    """Eq. 7.15: ``eta / (0.5 + 10 rho)`` for the fraction ``rho`` of violated KL constraints.

    ``rho = 0.05`` keeps ``eta``; fewer violations raise it (at most doubling it), more lower it.
    """
    if not (math.isfinite(eta) and eta > 0):
        raise ValueError(f"eta must be finite and > 0 to be adapted, got {eta}")
    if not 0.0 <= violation_ratio <= 1.0:
        raise ValueError(f"violation_ratio must be in [0, 1], got {violation_ratio}")
    return eta / (0.5 + 10.0 * violation_ratio)


def _log_mean_exp_of_centred(centred: Tensor) -> Tensor:
    """``log mean_m exp(x_m)`` over the last axis of ``x`` whose mean is 0: ``[..., M] -> [...]``.

    Three regimes, each accurate to about 1e-11 relative in float64: for a spread below
    ``1e-3`` the cumulant series ``k2/2 + k3/6 + k4/24 + k5/120`` (central moments, so rounding
    left in the mean does not count); below ``0.5`` ``log1p(mean(expm1(x)))``; above, the
    ``logsumexp``. The plain ``logsumexp(x) - log M`` would lose the bonus in rounding for a
    small ``eta``.
    """
    centred = centred - centred.mean(-1, keepdim=True)  # [..., M]
    spread = centred.abs().amax(-1)  # [...]
    value = torch.logsumexp(centred, dim=-1) - math.log(centred.shape[-1])  # [...]
    # a regime is evaluated only when some entry is in it (the ensemble's spread is usually
    # above 0.5): the result is the same, in a third of the operations
    if bool((spread < _SERIES_RANGE).any()):
        small = centred.clamp(-_SERIES_RANGE, _SERIES_RANGE)
        series = torch.log1p(torch.expm1(small).mean(-1))
        value = torch.where(spread < _SERIES_RANGE, series, value)
    if bool((spread < _CUMULANT_RANGE).any()):
        tiny = centred.clamp(-_CUMULANT_RANGE, _CUMULANT_RANGE)
        m2, m3, m4, m5 = ((tiny**k).mean(-1) for k in (2, 3, 4, 5))
        cumulants = m2 / 2 + m3 / 6 + (m4 - 3 * m2**2) / 24 + (m5 - 10 * m3 * m2) / 120
        value = torch.where(spread < _CUMULANT_RANGE, cumulants, value)
    return value.clamp_min(0.0)


def _scale(values: Tensor, gamma: float | Tensor) -> Tensor:
    """``gamma * values`` with ``gamma`` a float or of the batch shape ``values.shape[:-1]``."""
    gamma = torch.as_tensor(gamma, dtype=values.dtype, device=values.device)
    if gamma.dim() == 0:
        return gamma * values
    if gamma.shape != values.shape[:-1]:
        raise ValueError(f"gamma has shape {tuple(gamma.shape)}, expected a float or the batch "
                         f"shape {tuple(values.shape[:-1])}")
    return gamma.unsqueeze(-1) * values


def _check_eta(eta: float) -> float:
    eta = float(eta)
    if not math.isfinite(eta):
        raise ValueError(f"eta must be finite, got {eta}")
    return eta


def _check_values(values: Tensor, name: str) -> None:
    if values.dim() < 1 or values.shape[-1] < 1:
        raise ValueError(f"{name} must be [..., M] with M >= 1 heads, got {tuple(values.shape)}")


class ODQNLoss(EnsembleQLoss):
    """Optimistic DQN (eq. 7.13, Algorithm 3): an ensemble with an exploration head.

    The value network writes ``action_value [B, M, A]`` from ``observation``; head 0 is the
    exploration head ``Q_E`` and heads ``1..M-1`` are the ``K = M - 1`` ordinary heads
    (e.g. :class:`modules.ensembles.EnsembleQNetwork` with ``exploration_head=True``). With
    target-network values ``Q^T`` at the next state and ``d = gamma (1 - terminated)``,

        loss_ordinary    = mean_b sum_k mask_bk l(r + d max_a' Q^T_k(s', a') - Q_k(s, a))
        loss_exploration = mean_b l(exploration_target(Q^T_{1..K}(s'), Q^T_E(s'), d, eta)
                                    - Q_E(s, a)),

    the second term of eq. 7.13 being bootstrapped DQN on each ordinary head with its
    Bernoulli(p) mask ``bootstrap_mask [B, K]`` (a head whose mask is 0 for a sample gets no
    gradient from it), the first the exploration target derived in this module's docstring.
    ``l`` is the squared error (``"l2"``, Acrobot) or Huber (``"smooth_l1"``, Taxi).

    **eta.** With ``adaptive_eta=True`` (Problem 2) every forward counts, for each sample,
    whether the belief over the optimistic heads ``w_k = max_a' (Q^T_k + Q^T_E)(s', a')``
    breaks ``KL(b || uniform) <= iota_max`` (eq. 7.14); :meth:`adapt_eta`, called with each
    target-network update (every C updates, as in Algorithm 3), sets
    ``eta <- eta / (0.5 + 10 rho)`` from the fraction ``rho`` of violated constraints over all
    minibatches since the previous call (eq. 7.15) and restarts the count. With
    ``adaptive_eta=False`` eta stays fixed (Problem 1, the regularised version). ``eta`` and
    the counts are buffers: they are in the state dict and checkpoints.

    Keys read (remap with ``set_keys``): ``observation``, ``action`` (one-hot ``[B, A]`` or,
    with ``action_space="categorical"``, an index), ``bootstrap_mask [B, K]``,
    ``("next", "observation")``, ``("next", "reward") [B, 1]``,
    ``("next", "terminated") [B, 1]``. Output: ``loss_ordinary``, ``loss_exploration`` and
    detached diagnostics ``eta``, ``bonus_mean``, ``bonus_max`` (the bonus ``U`` of eq. 7.7
    over the optimistic heads), ``kl_mean``, ``violation_ratio`` (this batch), ``q_e_mean``,
    ``q_spread`` (mean standard deviation of the ordinary heads' ``Q(s, a)``).

    Args:
        value_network: a ``TensorDictModule`` writing ``action_value`` ``[B, M, A]``, M >= 2.
        gamma: discount factor.
        eta: the initial (or fixed) optimism temperature, > 0.
        iota_max: the KL bound of Problem 2 (1 in the thesis's experiments).
        adaptive_eta: adapt eta with eq. 7.14-7.15, or keep it fixed.
        loss_function: ``"l2"``, ``"smooth_l1"`` or ``"l1"``.
        action_space: ``"one_hot"`` or ``"categorical"``.
    """

    out_keys = ["loss_ordinary", "loss_exploration"]

    def __init__(self, value_network: TensorDictModule, *, gamma: float, eta: float = 1.0,
                 iota_max: float = 1.0, adaptive_eta: bool = True,
                 loss_function: str = "l2", action_space: str = "one_hot") -> None:
        super().__init__(value_network, gamma=gamma, loss_function=loss_function,
                         action_space=action_space)
        if not (math.isfinite(eta) and eta > 0):
            raise ValueError(f"eta must be finite and > 0, got {eta}")
        if not iota_max > 0:
            raise ValueError(f"iota_max must be > 0, got {iota_max}")
        self.iota_max, self.adaptive_eta = iota_max, adaptive_eta
        self.register_buffer("eta", torch.tensor(float(eta), dtype=torch.float64))
        self.register_buffer("violations", torch.zeros((), dtype=torch.long))
        self.register_buffer("constraints", torch.zeros((), dtype=torch.long))

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        q_taken, next_q, reward, discount = self.transition_values(tensordict)
        with torch.no_grad():
            eta = float(self.eta)
            # [B], w [B, K], v [B, K], U(w) [B]
            bonus_target, optimistic, unbiased, bonus = _exploration_terms(
                next_q[:, 1:], next_q[:, 0], discount, eta)
            ordinary_target = reward.unsqueeze(-1) + discount.unsqueeze(-1) * unbiased
            kl = belief_kl(optimistic, discount, eta)  # [B]
            violated = ~(kl <= self.iota_max)  # a NaN divergence counts as violated
            self.violations += violated.sum()
            self.constraints += violated.numel()
        mask = tensordict.get(self.tensor_keys.bootstrap_mask)
        loss_ordinary = masked_head_loss(q_taken[:, 1:], ordinary_target, mask,
                                         self.loss_function)
        loss_exploration = distance_loss(q_taken[:, 0], bonus_target, self.loss_function).mean()
        return TensorDict({
            "loss_ordinary": loss_ordinary,
            "loss_exploration": loss_exploration,
            "eta": self.eta.detach().clone(),
            "bonus_mean": bonus.mean(),
            "bonus_max": bonus.max(),
            "kl_mean": kl.mean(),
            "violation_ratio": violated.to(q_taken.dtype).mean(),
            "q_e_mean": q_taken[:, 0].detach().mean(),
            "q_spread": q_taken[:, 1:].detach().std(-1, correction=0).mean(),
        }, batch_size=[])

    def adapt_eta(self) -> float:
        """Eq. 7.15 from the violations counted since the last call; returns the new eta.

        Call it with each target-network update. Without counted constraints (no forward
        since the last call) or with ``adaptive_eta=False`` eta is kept; the count restarts.
        """
        if self.adaptive_eta and int(self.constraints) > 0:
            ratio = int(self.violations) / int(self.constraints)
            self.eta.fill_(update_eta(float(self.eta), ratio))
        self.violations.zero_()
        self.constraints.zero_()
        return float(self.eta)

