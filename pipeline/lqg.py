r"""The linear-quadratic Gaussian (LQG) problem of the thesis' gradient analysis.

The thesis (section 5.3.1, paragraph "Linear Quadratic Gaussian Controller") defines

.. math::

    \max_\theta \; \mathbb{E}\Big[\sum_t \gamma^t r_t\Big]
    \quad \text{s.t.} \quad
    s_{t+1} = A s_t + B a_t, \quad
    r_t = -s_t^\top Q s_t - a_t^\top R a_t, \quad
    a_t = \Theta s_t + \Sigma \epsilon_t, \quad \epsilon_t \sim \mathcal{N}(0, I),

with :math:`\Theta = \mathrm{diag}(\theta)`, and appendix B.3.1 gives the numbers
:math:`A = \mathrm{diag}(1.2, 1.1)`, :math:`B = Q = \Sigma = I`, :math:`R = 0.1 I`,
:math:`s_0 = [-1, -1]`, :math:`\gamma = 0.9`, episodes of 50 steps, the optimization
policy :math:`\theta = [-0.6, -0.8]` and the off-policy parameters
:math:`\theta' = [-0.35, -0.5]`.

What the text says, and what this module does with it (line numbers of
``shared/reference/thesis_off_policy_rl_for_robotics.txt``):

- Transition noise: none. The transition is deterministic, :math:`s_{t+1} = A s_t + B a_t`
  (line 1335); the only Gaussian noise is the policy's, :math:`\Sigma \epsilon_t` (lines
  1337-1338). Line 1337 writes :math:`a_{t+1} = \Theta s_t + \Sigma\epsilon_t`, which we
  read as a typo for :math:`a_t`.
- Policy noise: the stochastic policy is :math:`\mathcal{N}(a \mid \Theta s; \Sigma)`, the
  deterministic one has :math:`\Sigma = 0` (line 1342). Lines 1337 (``Sigma eps``, a scale)
  and 1342 (:math:`\Sigma` as the second argument of the normal) agree for the thesis'
  :math:`\Sigma = I`; we take line 1337 literally and scale it by ``policy_std``:
  :math:`a_t = \Theta s_t + \sigma \Sigma \epsilon_t`, action-noise covariance
  :math:`\sigma^2 \Sigma \Sigma^\top`. ``policy_std=1`` is the thesis' stochastic policy and
  ``policy_std=0`` its deterministic one.
- Horizon: the objective is written as an infinite sum (line 1334), the experiments use
  episodes of 50 steps (line 2293). Here the return is the finite sum
  :math:`\sum_{t=0}^{H-1} \gamma^t r_t` over the :math:`H` rewards of an episode.
- Initial state: :math:`s_0` is fixed (line 2290). :attr:`LQGParams.initial_state_std`
  (0 by default) optionally adds isotropic Gaussian noise to it; every function here
  (the env, the closed form, Monte Carlo, the datasets) honours it.
- Behaviour policy of section 5.3.3: "sampling from a policy which is a linear
  combination of :math:`\Theta` and :math:`\Theta'`. The hyper-parameter :math:`\alpha`
  determines the mixing between the two parameters. When :math:`\alpha=1` the behavioral
  policy will have parameters :math:`\Theta'`, while when :math:`\alpha=0` the dataset will
  be sampled using :math:`\Theta`" (lines 1376-1380), and :math:`\alpha = 0` is "the
  on-policy case" (line 1396). So :math:`\alpha` is the degree of off-policiness and
  mixes the *gains*, not trajectories of two policies:
  :math:`\Theta_\beta = (1 - \alpha)\Theta + \alpha\Theta'` (:func:`behaviour_theta`).
  "In the deterministic experiment the behavioral policy remains stochastic" (line 1391):
  pass ``policy_std=1`` to :func:`lqg_behaviour_dataset` for the thesis' datasets.

Contents: :class:`LQGParams` (the problem), :class:`LQGEnv` (a TorchRL env, registered
as ``make_env("lqg")``), the closed-form :func:`expected_return` and its autograd
:func:`exact_gradient`, the sampled reference :func:`monte_carlo_return`, and
:func:`lqg_behaviour_dataset` (transitions for the gradient analysis).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase

from pipeline.envs import episode_end_spec, register_env, seed_generator

__all__ = [
    "OFF_POLICY_THETA",
    "OPTIMIZATION_THETA",
    "LQGEnv",
    "LQGMatrices",
    "LQGParams",
    "MonteCarloReturn",
    "behaviour_theta",
    "exact_gradient",
    "expected_return",
    "lqg_behaviour_dataset",
    "lqg_matrices",
    "lqg_reward",
    "monte_carlo_return",
]

Matrix = tuple[tuple[float, ...], ...]

#: Parameters of the policy whose gradient is estimated (thesis B.3.1).
OPTIMIZATION_THETA: tuple[float, float] = (-0.6, -0.8)
#: Parameters of the off-policy behaviour (thesis B.3.1).
OFF_POLICY_THETA: tuple[float, float] = (-0.35, -0.5)


@dataclass(frozen=True)
class LQGParams:
    r"""An LQG problem; the defaults are those of thesis appendix B.3.1.

    All matrices are ``d x d`` (the policy gain :math:`\Theta = \mathrm{diag}(\theta)`
    needs as many actions as states), given as nested tuples of rows.

    Attributes:
        a: state transition matrix :math:`A`.
        b: control matrix :math:`B`.
        q: state cost :math:`Q`.
        r: action cost :math:`R`.
        sigma: policy noise scale :math:`\Sigma`: the stochastic policy adds
            ``policy_std * sigma @ eps``, ``eps ~ N(0, I)``.
        s0: initial state :math:`s_0`.
        initial_state_std: standard deviation of isotropic Gaussian noise added to ``s0``
            at each reset (0 in the thesis).
        horizon: steps (rewards) per episode.
        gamma: discount factor.
    """

    a: Matrix = ((1.2, 0.0), (0.0, 1.1))
    b: Matrix = ((1.0, 0.0), (0.0, 1.0))
    q: Matrix = ((1.0, 0.0), (0.0, 1.0))
    r: Matrix = ((0.1, 0.0), (0.0, 0.1))
    sigma: Matrix = ((1.0, 0.0), (0.0, 1.0))
    s0: tuple[float, ...] = (-1.0, -1.0)
    initial_state_std: float = 0.0
    horizon: int = 50
    gamma: float = 0.9

    def __post_init__(self) -> None:
        d = len(self.s0)
        if d == 0:
            raise ValueError("LQGParams.s0 must have at least one entry")
        for name in ("a", "b", "q", "r", "sigma"):
            shape = tuple(torch.as_tensor(getattr(self, name)).shape)
            if shape != (d, d):
                raise ValueError(
                    f"LQGParams.{name} must be {d} x {d} (s0 has {d} entries), got shape {shape}"
                )
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"LQGParams.horizon must be an int >= 1, got {self.horizon!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"LQGParams.gamma must be in [0, 1], got {self.gamma}")
        if not (math.isfinite(self.initial_state_std) and self.initial_state_std >= 0.0):
            raise ValueError(
                f"LQGParams.initial_state_std must be finite and >= 0, got {self.initial_state_std}"
            )

    @property
    def state_dim(self) -> int:
        """Dimension ``d`` of states and actions."""
        return len(self.s0)


class LQGMatrices(NamedTuple):
    """The tensors of an :class:`LQGParams`: ``a, b, q, r, sigma`` ``[d, d]``, ``s0`` ``[d]``."""

    a: Tensor
    b: Tensor
    q: Tensor
    r: Tensor
    sigma: Tensor
    s0: Tensor


def lqg_matrices(
    params: LQGParams, *, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
) -> LQGMatrices:
    """The matrices of ``params`` as tensors (float64 by default)."""

    def tensor(value: Matrix | tuple[float, ...]) -> Tensor:
        return torch.as_tensor(value, dtype=dtype, device=device)

    return LQGMatrices(
        a=tensor(params.a),
        b=tensor(params.b),
        q=tensor(params.q),
        r=tensor(params.r),
        sigma=tensor(params.sigma),
        s0=tensor(params.s0),
    )


def lqg_reward(state: Tensor, action: Tensor, q: Tensor, r: Tensor) -> Tensor:
    r"""The reward :math:`r_t = -(s_t^\top Q s_t + a_t^\top R a_t)` (thesis section 5.3.1).

    Args:
        state: ``[..., d]``.
        action: ``[..., d]``.
        q: ``[d, d]``.
        r: ``[d, d]``.

    Returns:
        ``[...]``.
    """
    state_cost = torch.einsum("...i,ij,...j->...", state, q, state)
    action_cost = torch.einsum("...i,ij,...j->...", action, r, action)
    return -(state_cost + action_cost)


def _as_theta(theta: Tensor | Sequence[float], params: LQGParams) -> Tensor:
    """``theta`` as a float64 ``[d]`` tensor (differentiable if ``theta`` is), after checks."""
    theta = torch.as_tensor(theta, dtype=torch.float64)
    if theta.shape != (params.state_dim,):
        raise ValueError(
            f"theta must have shape ({params.state_dim},) (the diagonal of the policy gain), "
            f"got {tuple(theta.shape)}"
        )
    if not torch.isfinite(theta).all():
        raise ValueError(f"theta must be finite, got {theta.tolist()}")
    return theta


def _as_policy_std(policy_std: float | Tensor) -> Tensor:
    """``policy_std`` as a float64 scalar tensor (differentiable if it is), after checks."""
    std = torch.as_tensor(policy_std, dtype=torch.float64)
    if std.ndim != 0:
        raise ValueError(f"policy_std must be a scalar, got shape {tuple(std.shape)}")
    if not (torch.isfinite(std) and std >= 0):
        raise ValueError(f"policy_std must be finite and >= 0, got {std.item()}")
    return std


def expected_return(
    theta: Tensor | Sequence[float], params: LQGParams, *, policy_std: float | Tensor = 0.0
) -> Tensor:
    r"""Closed-form expected discounted return of the linear policy, differentiable.

    For :math:`a_t = \Theta s_t + \sigma \Sigma \epsilon_t`, :math:`\Theta = \mathrm{diag}(\theta)`,
    the state is Gaussian with mean :math:`m_t` and covariance :math:`P_t`, propagated
    through the closed loop :math:`M = A + B\Theta` (with :math:`N = \sigma^2\Sigma\Sigma^\top`
    the action-noise covariance and :math:`\sigma_0` the ``initial_state_std`` of ``params``):

    .. math::

        m_0 = s_0, \quad P_0 = \sigma_0^2 I, \quad
        m_{t+1} = M m_t, \quad P_{t+1} = M P_t M^\top + B N B^\top.

    As :math:`\epsilon_t` is independent of :math:`s_t` and
    :math:`\mathbb{E}[s^\top W s] = m^\top W m + \mathrm{tr}(W P)`,

    .. math::

        \mathbb{E}[r_t] = -\big(m_t^\top W m_t + \mathrm{tr}(W P_t) + \mathrm{tr}(R N)\big),
        \quad W = Q + \Theta^\top R \Theta,
        \qquad J(\theta) = \sum_{t=0}^{H-1} \gamma^t \, \mathbb{E}[r_t],

    the LQG objective of thesis section 5.3.1 over the finite horizon :math:`H` of B.3.1.

    Args:
        theta: ``[d]`` diagonal of the gain; a tensor with ``requires_grad`` gives a
            differentiable result.
        params: the problem.
        policy_std: :math:`\sigma`, the scale of the policy noise ``policy_std * sigma @ eps``
            (0: deterministic policy, 1: the thesis' stochastic policy).

    Returns:
        The scalar float64 :math:`J(\theta)`.

    Raises:
        ValueError: if ``theta`` does not have shape ``[d]`` or is not finite, or
            ``policy_std`` is not a finite scalar >= 0.
    """
    theta = _as_theta(theta, params)  # [d]
    std = _as_policy_std(policy_std)  # []
    mats = lqg_matrices(params)
    gain = torch.diag(theta)  # [d, d]
    closed_loop = mats.a + mats.b @ gain  # [d, d]
    state_weight = mats.q + gain.T @ mats.r @ gain  # [d, d]
    action_noise = std**2 * mats.sigma @ mats.sigma.T  # [d, d]
    state_noise = mats.b @ action_noise @ mats.b.T  # [d, d]
    action_noise_cost = torch.trace(mats.r @ action_noise)  # []

    mean = mats.s0  # [d]
    cov = params.initial_state_std**2 * torch.eye(params.state_dim, dtype=torch.float64)  # [d, d]
    total = torch.zeros((), dtype=torch.float64)
    for t in range(params.horizon):
        cost = mean @ state_weight @ mean + torch.trace(state_weight @ cov) + action_noise_cost
        total = total - params.gamma**t * cost
        mean = closed_loop @ mean  # [d]
        cov = closed_loop @ cov @ closed_loop.T + state_noise  # [d, d]
    return total


def exact_gradient(
    theta: Tensor | Sequence[float], params: LQGParams, *, policy_std: float | Tensor = 0.0
) -> Tensor:
    r"""The exact gradient :math:`\nabla_\theta J(\theta)` of :func:`expected_return`.

    Autograd through the closed form: exact up to float64 rounding, no sampling. This is
    the ground truth of the gradient analysis (thesis section 5.3.3).

    Returns:
        ``[d]`` float64.

    Raises:
        ValueError: as :func:`expected_return`.
    """
    theta = _as_theta(theta, params).detach().clone().requires_grad_(True)  # [d]
    (grad,) = torch.autograd.grad(expected_return(theta, params, policy_std=policy_std), theta)
    return grad


def behaviour_theta(
    alpha: float,
    theta: Sequence[float] = OPTIMIZATION_THETA,
    theta_off: Sequence[float] = OFF_POLICY_THETA,
) -> Tensor:
    r"""The behaviour gain :math:`\theta_\beta = (1 - \alpha)\theta + \alpha\theta'` (thesis 5.3.3).

    ``alpha = 0`` is on-policy (:math:`\theta`), ``alpha = 1`` fully off-policy
    (:math:`\theta'`), as in thesis lines 1376-1380 and 1396.

    Returns:
        ``[d]`` float64.

    Raises:
        ValueError: if ``alpha`` is not in [0, 1] or the two gains differ in shape.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1] (0: on-policy, 1: off-policy), got {alpha}")
    on = torch.as_tensor(theta, dtype=torch.float64)  # [d]
    off = torch.as_tensor(theta_off, dtype=torch.float64)  # [d]
    if on.shape != off.shape or on.ndim != 1:
        raise ValueError(
            f"theta and theta_off must be 1-D of the same length, got shapes "
            f"{tuple(on.shape)} and {tuple(off.shape)}"
        )
    return (1.0 - alpha) * on + alpha * off


def _check_generator(generator: torch.Generator) -> None:
    if not isinstance(generator, torch.Generator):
        raise TypeError(
            f"generator must be a torch.Generator (e.g. torch.Generator().manual_seed(0)), "
            f"got {type(generator).__name__}"
        )


def _simulate(
    theta: Tensor, params: LQGParams, *, std: Tensor, episodes: int, generator: torch.Generator
) -> tuple[Tensor, Tensor, Tensor]:
    r"""Simulate episodes of :math:`a_t = \Theta s_t + \sigma \Sigma \epsilon_t` in float64.

    The initial-state noise ``[E, d]`` is drawn first, then the policy noise ``[E, H, d]``.

    Returns:
        States ``[E, H + 1, d]`` (:math:`s_0 \dots s_H`), actions ``[E, H, d]`` and rewards
        ``[E, H]``.
    """
    mats = lqg_matrices(params)
    d, horizon = params.state_dim, params.horizon
    init_noise = torch.randn(episodes, d, generator=generator, dtype=torch.float64)  # [E, d]
    eps = torch.randn(episodes, horizon, d, generator=generator, dtype=torch.float64)  # [E, H, d]
    policy_noise = std * eps @ mats.sigma.T  # [E, H, d]

    state = mats.s0 + params.initial_state_std * init_noise  # [E, d]
    states, actions = [state], []
    for t in range(horizon):
        action = state * theta + policy_noise[:, t]  # [E, d]; diag(theta) s + noise
        state = state @ mats.a.T + action @ mats.b.T  # [E, d]
        states.append(state)
        actions.append(action)
    states_t = torch.stack(states, dim=1)  # [E, H + 1, d]
    actions_t = torch.stack(actions, dim=1)  # [E, H, d]
    rewards = lqg_reward(states_t[:, :-1], actions_t, mats.q, mats.r)  # [E, H]
    return states_t, actions_t, rewards


class MonteCarloReturn(NamedTuple):
    """A Monte-Carlo estimate of the expected return: the ``mean`` and its ``std_error``."""

    mean: Tensor
    std_error: Tensor


def monte_carlo_return(
    theta: Tensor | Sequence[float],
    params: LQGParams,
    *,
    policy_std: float | Tensor,
    episodes: int,
    generator: torch.Generator,
) -> MonteCarloReturn:
    r"""Monte-Carlo estimate of :func:`expected_return` from simulated episodes.

    Rolls out ``episodes`` episodes of the dynamics (vectorised over episodes, float64)
    and averages :math:`G = \sum_{t=0}^{H-1} \gamma^t r_t`; the standard error is
    :math:`\mathrm{std}(G) / \sqrt{E}` (0 for a deterministic problem).

    Raises:
        ValueError: for a bad ``theta`` or ``policy_std`` (see :func:`expected_return`) or
            ``episodes < 2``.
        TypeError: if ``generator`` is not a :class:`torch.Generator`.
    """
    theta = _as_theta(theta, params).detach()  # [d]
    std = _as_policy_std(policy_std).detach()  # []
    if episodes < 2:
        raise ValueError(f"episodes must be >= 2 to estimate a standard error, got {episodes}")
    _check_generator(generator)
    _, _, rewards = _simulate(theta, params, std=std, episodes=episodes, generator=generator)
    discounts = params.gamma ** torch.arange(params.horizon, dtype=torch.float64)  # [H]
    returns = rewards @ discounts  # [E]
    return MonteCarloReturn(mean=returns.mean(), std_error=returns.std() / math.sqrt(episodes))


def lqg_behaviour_dataset(
    num_samples: int,
    alpha: float,
    params: LQGParams,
    *,
    policy_std: float,
    generator: torch.Generator,
    theta: Sequence[float] = OPTIMIZATION_THETA,
    theta_off: Sequence[float] = OFF_POLICY_THETA,
) -> TensorDict:
    r"""Transitions of the behaviour policy of the gradient analysis (thesis 5.3.3, B.3.1).

    Episodes of :attr:`LQGParams.horizon` steps from :math:`s_0` under
    :math:`a_t = \Theta_\beta s_t + \sigma\Sigma\epsilon_t` with the interpolated gain
    :math:`\Theta_\beta = \mathrm{diag}((1 - \alpha)\theta + \alpha\theta')`
    (:func:`behaviour_theta`; ``alpha = 0`` on-policy). The thesis keeps the behaviour
    stochastic (line 1391): ``policy_std=1``; ``policy_std=0`` gives identical
    deterministic episodes (unless :attr:`LQGParams.initial_state_std` > 0).

    ``ceil(num_samples / horizon)`` episodes are simulated and flattened in time order,
    and the first ``num_samples`` transitions kept, so when ``num_samples`` is not a
    multiple of the horizon the last episode is cut short. An episode's last transition
    (at the horizon, or the cut) is truncated, never terminated: ``("next", "done")`` and
    ``("next", "truncated")`` are true there, ``("next", "terminated")`` is always false.

    Returns:
        A TensorDict of batch size ``[num_samples]`` with ``observation`` ``[n, d]``,
        ``action`` ``[n, d]``, ``("next", "observation")`` ``[n, d]``, ``("next", "reward")``
        ``[n, 1]`` (all float32, computed in float64), ``("next", "terminated")``,
        ``("next", "truncated")``, ``("next", "done")`` ``[n, 1]`` bool and ``episode``
        ``[n]`` int64 (0, 1, ...).

    Raises:
        ValueError: if ``num_samples < 1``, ``alpha`` is not in [0, 1], ``policy_std`` is
            not finite and >= 0, or a gain does not have shape ``[d]``.
        TypeError: if ``generator`` is not a :class:`torch.Generator`.
    """
    if not (isinstance(num_samples, int) and num_samples >= 1):
        raise ValueError(f"num_samples must be an int >= 1, got {num_samples!r}")
    gain = _as_theta(behaviour_theta(alpha, theta, theta_off), params)  # [d]
    std = _as_policy_std(policy_std)  # []
    _check_generator(generator)

    horizon = params.horizon
    episodes = math.ceil(num_samples / horizon)
    states, actions, rewards = _simulate(
        gain, params, std=std, episodes=episodes, generator=generator
    )

    def flat(x: Tensor) -> Tensor:  # [E, H, ...] -> [n, ...] float32
        return x.reshape(episodes * horizon, *x.shape[2:])[:num_samples].to(torch.float32)

    step = torch.arange(horizon).repeat(episodes)[:num_samples]  # [n]
    done = step == horizon - 1  # [n]
    done[-1] = True  # the dataset's last episode ends here, at the horizon or cut
    episode = torch.arange(episodes).repeat_interleave(horizon)[:num_samples]  # [n]
    return TensorDict(
        {
            "observation": flat(states[:, :-1]),  # [n, d]
            "action": flat(actions),  # [n, d]
            "episode": episode,  # [n]
            "next": {
                "observation": flat(states[:, 1:]),  # [n, d]
                "reward": flat(rewards).unsqueeze(-1),  # [n, 1]
                "terminated": torch.zeros(num_samples, 1, dtype=torch.bool),  # [n, 1]
                "truncated": done.unsqueeze(-1),  # [n, 1]
                "done": done.unsqueeze(-1).clone(),  # [n, 1]
            },
        },
        batch_size=[num_samples],
    )


class LQGEnv(EnvBase):
    r"""The LQG of thesis section 5.3.1 as a TorchRL env, registered as ``make_env("lqg")``.

    Unbatched. The state :math:`s_t` (float64 ``[d]``) is kept inside the env and
    emitted as ``"observation"``; ``make_env`` turns it into float32. The action is
    continuous and unbounded (float64 ``[d]``), the reward
    :math:`r_t = -(s_t^\top Q s_t + a_t^\top R a_t)` of the state *before* the step
    (float64 ``[1]``), and :math:`s_{t+1} = A s_t + B a_t` (deterministic). Reset puts the
    state at ``s0`` (plus ``initial_state_std`` noise from the env's seeded generator).

    The env truncates episodes itself after :attr:`LQGParams.horizon` steps
    (``truncated`` and ``done`` true, ``terminated`` never), so ``make_env("lqg")`` has the
    thesis' 50-step episodes without ``max_steps``; a smaller ``max_steps`` cuts them
    earlier. Stepping past the horizon without a reset raises a ``RuntimeError``.

    Args:
        params: the problem (the thesis' B.3.1 problem by default).
        device: the device of the env.
    """

    def __init__(self, params: LQGParams | None = None, *, device: str = "cpu") -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.params = LQGParams() if params is None else params
        self._mats = lqg_matrices(self.params, device=self.device)
        self._generator = torch.Generator()
        self._state = self._mats.s0.clone()  # [d]
        self._steps = 0

        d = self.params.state_dim
        f64, dev = torch.float64, self.device
        self.observation_spec = Composite(
            observation=Unbounded(shape=(d,), dtype=f64, device=dev), device=dev
        )
        self.action_spec = Unbounded(shape=(d,), dtype=f64, device=dev)
        self.reward_spec = Unbounded(shape=(1,), dtype=f64, device=dev)
        self.done_spec = episode_end_spec(device=dev)

    def _set_seed(self, seed: int | None) -> None:
        seed_generator(self._generator, seed)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        noise = torch.randn(self.params.state_dim, generator=self._generator, dtype=torch.float64)
        self._state = self._mats.s0 + self.params.initial_state_std * noise.to(self.device)  # [d]
        self._steps = 0
        return self._output(reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._steps >= self.params.horizon:
            raise RuntimeError(
                f"the LQG episode ended at its horizon of {self.params.horizon} steps; "
                "call reset() before stepping again"
            )
        mats = self._mats
        action = tensordict.get("action").to(torch.float64)  # [d]
        reward = lqg_reward(self._state, action, mats.q, mats.r).reshape(1)  # [1]
        self._state = mats.a @ self._state + mats.b @ action  # [d]
        self._steps += 1
        return self._output(reward=reward)

    def _output(self, *, reward: Tensor | None) -> TensorDictBase:
        """The observation and done flags of the current state, and ``reward`` if given."""
        truncated = torch.tensor([self._steps >= self.params.horizon], device=self.device)
        out = TensorDict(
            {
                "observation": self._state.clone(),  # [d]
                "done": truncated,  # [1]
                "terminated": torch.zeros(1, dtype=torch.bool, device=self.device),  # [1]
                "truncated": truncated.clone(),  # [1]
            },
            batch_size=[],
            device=self.device,
        )
        if reward is not None:
            out.set("reward", reward)
        return out


register_env("lqg", LQGEnv)
