"""NOPG: the nonparametric off-policy policy gradient (thesis chapter 5), as a TorchRL loss.

Given transitions ``D = {s_i, a_i, r_i, s'_i, gamma_i}`` (``gamma_i = 0`` where the episode
terminated) and kernels ``psi`` (state), ``varphi`` (action), ``phi`` (next state), the
nonparametric Bellman equation (Definition 2, eq. 5.6) has the unique solution (Theorem 1)

    V(s) = eps_pi(s)^T q,     q = Lambda^{-1} r,     Lambda = I - P,

with the responsibilities (Nadaraya-Watson weights under the policy, eq. 5.5)

    eps_i(s) = psi_i(s) varphi_i(pi(s)) / sum_j psi_j(s) varphi_j(pi(s))          (NOPG-D)
    eps_i(s) = E_{a ~ pi(.|s)} [ psi_i(s) varphi_i(a) / sum_j psi_j(s) varphi_j(a) ]   (NOPG-S)

and ``P_ij = gamma_i  E_{s' ~ phi_i} eps_j(s')``, the expectation over the next-state kernel
taken at its mean ``s'_i`` (one sample, ``next_state_samples=1``) or by Monte Carlo. With
``eps_0 = E_{s ~ mu_0} eps(s)`` over the given initial states the objective is
``J = eps_0^T q`` and its full gradient (eq. 5.10, both terms A and B of eq. 5.9) is

    grad J = (d eps_0^T) q + mu^T (dP) q,     mu = Lambda^{-T} eps_0,

obtained here by solving ``Lambda q = r`` and ``Lambda^T mu = eps_0`` with ``q`` and ``mu``
held constant in the surrogate ``eps_0(theta)^T q + mu^T P(theta) q`` (adjoint
differentiation); ``loss_objective`` has the value ``-J`` and the gradient ``-grad J``.

A known action cost (``action_cost = c > 0``) charges every step ``c ||a||^2`` at the action
the policy takes, as in rewards ``r(s, a) = r(s) - c ||a||^2`` (Gymnasium's mountain car:
``c = 0.1``), whose cost a dataset with few distinct actions cannot tell NOPG for the actions
in between; the dataset's reward then holds only the rest, ``r_i = r(s_i)``. The Bellman
equation ``V(s) = sum_j eps_j(s) (r_j + gamma_j V(s'_j)) - c E||pi(s)||^2`` with
``q_i = r_i + gamma_i V(s'_i)`` is ``Lambda q = r_pi`` with

    r_pi,i = r_i - gamma_i c E_{s' ~ phi_i} E||pi(s')||^2,
    J = eps_0^T q - c E_{mu_0} E||pi(s)||^2

(``E||pi(s)||^2`` the squared action, for a stochastic actor its mean over the policy), so
the gradient gains ``mu^T (d r_pi) - c d E_{mu_0} E||pi||^2`` (the surrogate's
``mu^T r_pi(theta)`` and the initial cost). ``action_cost = 0`` is the thesis's NOPG.

All kernel algebra is in float64 and in log space (weights are softmaxes), so a state far
from the data still gets the weights of its nearest samples instead of 0/0.

Backends:

- ``"dense"``: every sample is a neighbour of every query; ``Lambda`` is factorised once per
  update and both systems are solved directly. Exact; ``O(n^2)`` memory, ``O(n^3)`` time.
- ``"sparse"``: each query keeps its ``num_neighbours`` nearest samples under the state
  kernel (policy-independent, found once per dataset by a k-d tree); only the action kernel
  is evaluated per update. Entries of P too small to move the solution by a tenth of the
  solver tolerance are dropped, both systems are reduced exactly to the samples that still
  carry weight (the action kernel leaves few), and solved by BiCGSTAB with CSR products,
  warm-started from the previous update's solution (scaled to be no worse than zero).
  ``O(n k)`` memory. The warm start is part of the loss's ``state_dict`` (extra state), so a
  run resumed from a checkpoint of the loss solves exactly as an uninterrupted one.

Keys read (remappable with ``set_keys``): ``observation``, ``action``,
``("next", "observation")``, ``("next", "reward")`` ``[n, 1]``, ``("next", "terminated")``
``[n, 1]``. Output: ``loss_objective`` ``[]``, and detached diagnostics ``return_estimate``
``[]``, ``q`` ``[n]``, ``mu`` ``[n]``, ``solver_residual`` ``[]`` and ``solver_iterations`` ``[2]``
(BiCGSTAB's, for q and mu; 0 for the dense backend's direct solve).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from scipy.spatial import cKDTree
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from modules.kernels import check_bandwidth, cross_validated_bandwidth, scaled_sq_distances
from modules.linear_solvers import CSRPattern, solve_identity_minus


@dataclass(frozen=True)
class Bandwidths:
    """Kernel bandwidths: ``state [ds]`` (psi), ``action [da]`` (varphi), ``next_state [ds]``."""

    state: torch.Tensor
    action: torch.Tensor
    next_state: torch.Tensor


def select_bandwidths(observation: torch.Tensor, action: torch.Tensor,
                      next_observation: torch.Tensor, *,
                      state_factor: float | Sequence[float] = 1.0,
                      action_factor: float | Sequence[float] = 1.0,
                      next_state_factor: float | Sequence[float] = 1.0) -> Bandwidths:
    """Cross-validated bandwidths per dimension times a factor per space or per dimension
    (appendix B.3.2). The cross-validation subsample is drawn with a fixed seed, so the same
    data always get the same bandwidths."""
    generator = torch.Generator().manual_seed(0)

    def chosen(samples: torch.Tensor, factor: float | Sequence[float]) -> torch.Tensor:
        bandwidth = cross_validated_bandwidth(samples, generator=generator)
        return bandwidth * torch.as_tensor(factor, dtype=torch.float64)

    return Bandwidths(state=chosen(observation, state_factor),
                      action=chosen(action, action_factor),
                      next_state=chosen(next_observation, next_state_factor))


@dataclass
class _Problem:
    """What a dataset fixes, independent of the policy; built once per dataset."""

    fingerprint: tuple
    bandwidths: Bandwidths
    states: torch.Tensor  # [n, ds] float64
    actions: torch.Tensor  # [n, da] float64
    rewards: torch.Tensor  # [n] float64
    discounts: torch.Tensor  # [n] gamma_i, 0 where terminated
    queries: torch.Tensor  # [m, ds] next-state samples (n * M, row-major) then initial states
    neighbours: torch.Tensor | None  # [m, k] sample indices (sparse) or None (dense: all)
    support_actions: torch.Tensor  # [m, k, da] the neighbours' actions (sparse) or [n, da]
    log_psi: torch.Tensor  # [m, k] or [m, n] unnormalised log state kernel
    p_columns: torch.Tensor | None  # [n, w = M k] the columns of P's entries (sparse backend)
    p_pattern: CSRPattern | None = None  # their CSR structure, built when first needed


class NOPGLoss(LossModule):
    """Nonparametric off-policy policy gradient loss (NOPG-D and NOPG-S); see the module doc.

    Args:
        actor: a ``TensorDictModule`` writing ``action`` from ``observation`` (NOPG-D), or a
            ``ProbabilisticActor`` (NOPG-S).
        gamma: discount factor in (0, 1).
        initial_states: ``[n0, obs_dim]`` samples of the initial-state distribution mu_0.
        bandwidths: the kernel bandwidths; chosen from the first dataset if ``None``.
        state_factor, action_factor, next_state_factor: multiply the chosen bandwidths, one
            factor per space or one per dimension (the thesis's h_factor vectors).
        backend: ``"dense"`` (exact) or ``"sparse"`` (scalable).
        num_neighbours: neighbours per query of the sparse backend.
        policy_samples: Monte-Carlo actions per state for a stochastic actor.
        gaussian_closed_form: for a Gaussian stochastic actor, integrate the action kernel
            against the policy in closed form, ``E_a varphi_i(a) = N(a_i; mu(s), S + H)``,
            before normalising over samples (an approximation of eq. 5.5 that moves the
            expectation inside the normalisation, exact in the limit of zero policy variance).
        next_state_samples: samples of each next-state kernel phi_i; 1 uses its mean ``s'_i``.
        action_cost: ``c >= 0``, the known cost ``c ||a||^2`` of the policy's action at every
            step (module doc); 0 leaves the dataset's rewards alone.
        solver_tol, solver_max_iter: BiCGSTAB settings of the sparse backend.
        seed: seeds the next-state samples.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the dataset; remap with ``set_keys``."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_objective"]

    def __init__(self, actor: TensorDictModule, *, gamma: float, initial_states: torch.Tensor,
                 bandwidths: Bandwidths | None = None,
                 state_factor: float | Sequence[float] = 1.0,
                 action_factor: float | Sequence[float] = 1.0,
                 next_state_factor: float | Sequence[float] = 1.0,
                 backend: Literal["dense", "sparse"] = "dense", num_neighbours: int = 50,
                 policy_samples: int = 16, gaussian_closed_form: bool = False,
                 next_state_samples: int = 1, action_cost: float = 0.0,
                 solver_tol: float = 1e-8,
                 solver_max_iter: int = 1000, seed: int = 0) -> None:
        super().__init__()
        if not 0 < gamma < 1:
            raise ValueError(f"gamma must be in (0, 1), got {gamma}")
        if initial_states.ndim != 2 or initial_states.shape[0] < 1:
            raise ValueError("initial_states must have shape [n0, obs_dim] with n0 >= 1, got "
                             f"{tuple(initial_states.shape)}")
        if not bool(initial_states.isfinite().all()):
            raise ValueError("initial_states contains NaN or inf")
        if backend not in ("dense", "sparse"):
            raise ValueError(f"backend must be 'dense' or 'sparse', got {backend!r}")
        for name, value in (("num_neighbours", num_neighbours),
                            ("policy_samples", policy_samples),
                            ("next_state_samples", next_state_samples)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not 0 <= action_cost < float("inf"):
            raise ValueError(f"action_cost must be finite and >= 0, got {action_cost}")
        self.actor_network = actor
        self.stochastic = hasattr(actor, "get_dist")
        if gaussian_closed_form and not self.stochastic:
            raise ValueError("gaussian_closed_form needs a stochastic (ProbabilisticActor) actor")
        self.gamma = gamma
        self.register_buffer("initial_states", initial_states.detach().to(torch.float64))
        self.bandwidths = bandwidths
        self.factors = (state_factor, action_factor, next_state_factor)
        self.backend = backend
        self.num_neighbours = num_neighbours
        self.policy_samples = policy_samples
        self.gaussian_closed_form = gaussian_closed_form
        self.next_state_samples = next_state_samples
        self.action_cost = action_cost
        self.solver_tol = solver_tol
        self.solver_max_iter = solver_max_iter
        self.seed = seed
        self._problem: _Problem | None = None
        self._warm_start: tuple[torch.Tensor, torch.Tensor] | None = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def get_extra_state(self) -> dict:
        """The sparse solver's warm start ``(q [n], mu [n])`` of the last update, or None."""
        return {"warm_start": self._warm_start}

    def set_extra_state(self, state: dict) -> None:
        self._warm_start = state["warm_start"]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The NOPG loss of the dataset ``tensordict`` (batch ``[n]``) under the actor."""
        problem = self._prepare(tensordict)
        n = problem.rewards.shape[0]
        weights, squared_actions = self._responsibilities(problem)  # [m, k] or [m, n]; [m]
        m_next = n * self.next_state_samples
        p_rows = self._transition_rows(problem, weights[:m_next])  # [n, M k] or [n, n]
        eps0 = self._initial_weights(problem, weights[m_next:])  # [n]
        step_cost = self.action_cost * squared_actions  # [m]
        next_cost = step_cost[:m_next].reshape(n, self.next_state_samples).mean(1)  # [n]
        rewards = problem.rewards - problem.discounts * next_cost  # [n] r_pi
        initial_cost = step_cost[m_next:].mean()  # []
        with torch.no_grad():
            q, mu, residual, iterations = self._solve(problem, p_rows.detach(), eps0.detach(),
                                                      rewards.detach())
        p_times_q = self._p_matvec(problem, p_rows, q)  # [n], differentiable in p_rows
        surrogate = eps0 @ q + mu @ (p_times_q + rewards) - initial_cost
        return_estimate = (eps0 @ q - initial_cost).detach()
        loss = -(return_estimate + surrogate - surrogate.detach())
        return TensorDict({
            "loss_objective": loss.to(self._actor_dtype()),
            "return_estimate": return_estimate,
            "q": q, "mu": mu,
            "solver_residual": torch.as_tensor(residual, dtype=torch.float64),
            "solver_iterations": torch.as_tensor(iterations),
        }, batch_size=[])

    def value(self, states: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """``V(s) = eps(s)^T q`` at ``states [m, obs_dim]``, with ``q`` from :meth:`forward`."""
        return self._weights_at(states) @ q.to(torch.float64)

    def state_visitation(self, states: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        """The state-visitation estimate ``eps(s)^T mu`` at ``states [m, obs_dim]`` (fig. 5.5)."""
        return self._weights_at(states) @ mu.to(torch.float64)

    @property
    def prepared_bandwidths(self) -> Bandwidths:
        """The bandwidths in use (given, or chosen from the last dataset)."""
        if self._problem is None:
            raise RuntimeError("no dataset seen yet: call the loss on a dataset first")
        return self._problem.bandwidths

    def _prepare(self, tensordict: TensorDictBase) -> _Problem:
        keys = self.tensor_keys
        entries = {key: _read(tensordict, key, 2) for key in
                   (keys.observation, keys.action, keys.next_observation, keys.reward,
                    keys.terminated)}
        # the raw entries identify the dataset: the same tensors, unmodified, reuse the cache
        fingerprint = tuple((t.data_ptr(), tuple(t.shape), t._version) for t in entries.values())
        if self._problem is not None and self._problem.fingerprint == fingerprint:
            return self._problem
        for key, value in entries.items():
            _check_finite(key, value)
        observation, action, next_observation, reward, terminated = entries.values()
        n = observation.shape[0]
        if next_observation.shape != observation.shape:
            raise ValueError(f"{keys.next_observation} has shape {tuple(next_observation.shape)}"
                             f" but {keys.observation} has {tuple(observation.shape)}")
        for key, value in ((keys.action, action), (keys.reward, reward),
                           (keys.terminated, terminated)):
            if value.shape[0] != n:
                raise ValueError(f"{key!r} has {value.shape[0]} rows but {keys.observation!r} "
                                 f"has {n}")
        for key, value in ((keys.reward, reward), (keys.terminated, terminated)):
            if value.shape[1] != 1:
                raise ValueError(f"{key!r} must have shape [n, 1], got {tuple(value.shape)}")
        reward = reward.squeeze(-1)  # [n]
        terminated = terminated.squeeze(-1).bool()  # [n]
        if self.initial_states.shape[1] != observation.shape[1]:
            raise ValueError(f"initial_states have {self.initial_states.shape[1]} dims, the "
                             f"observations {observation.shape[1]}")
        if n < 2:
            raise ValueError(f"NOPG needs at least two transitions, got {n}")
        bandwidths = self.bandwidths or select_bandwidths(
            observation, action, next_observation, state_factor=self.factors[0],
            action_factor=self.factors[1], next_state_factor=self.factors[2])
        bandwidths = Bandwidths(*(b.to(torch.float64) for b in
                                  (bandwidths.state, bandwidths.action, bandwidths.next_state)))
        for name, value, dim in (("state", bandwidths.state, observation.shape[1]),
                                 ("action", bandwidths.action, action.shape[1]),
                                 ("next-state", bandwidths.next_state, observation.shape[1])):
            check_bandwidth(value, dim, name=f"the {name} bandwidth")
        next_queries = self._next_state_queries(next_observation, bandwidths)
        queries = torch.cat([next_queries, self.initial_states])  # [m, ds]
        states = observation.to(torch.float64)
        if self.backend == "dense":
            neighbours, p_columns = None, None
            log_psi = -0.5 * scaled_sq_distances(queries, states, bandwidths.state)  # [m, n]
        else:
            neighbours, log_psi = _nearest(queries, states, bandwidths.state,
                                           min(self.num_neighbours, n))
            p_columns = neighbours[: n * self.next_state_samples].reshape(n, -1)
        actions = action.to(torch.float64)
        self._problem = _Problem(
            fingerprint=fingerprint, bandwidths=bandwidths, states=states, actions=actions,
            rewards=reward.to(torch.float64),
            discounts=(~terminated).to(torch.float64) * self.gamma,
            queries=queries, neighbours=neighbours,
            support_actions=actions if neighbours is None else actions[neighbours],
            log_psi=log_psi, p_columns=p_columns)
        if self._warm_start is not None and self._warm_start[0].shape[0] != n:
            self._warm_start = None  # a guess for another number of samples
        return self._problem

    def _next_state_queries(self, next_observation: torch.Tensor,
                            bandwidths: Bandwidths) -> torch.Tensor:
        """``[n * M, ds]``: the means of phi_i (M = 1) or M samples of each, row-major."""
        means = next_observation.to(torch.float64)
        if self.next_state_samples == 1:
            return means
        generator = torch.Generator().manual_seed(self.seed)
        noise = torch.randn(means.shape[0], self.next_state_samples, means.shape[1],
                            generator=generator, dtype=torch.float64)  # [n, M, ds]
        return (means[:, None] + noise * bandwidths.next_state).reshape(-1, means.shape[1])

    def _responsibilities(self, problem: _Problem) -> tuple[torch.Tensor, torch.Tensor]:
        """eps_j(x) at every query ``x`` over its neighbours ``j`` (``[m, k]`` or ``[m, n]``)
        and the policy's ``E||pi(x)||^2`` ``[m]``."""
        return self._weights(problem.queries, problem.log_psi, problem.support_actions,
                             problem.bandwidths)

    def _weights_at(self, states: torch.Tensor) -> torch.Tensor:
        """Dense eps(s) ``[m, n]`` at arbitrary states, for plots of V and mu."""
        problem = self._problem
        if problem is None:
            raise RuntimeError("no dataset seen yet: call the loss on a dataset first")
        states = states.to(torch.float64)
        log_psi = -0.5 * scaled_sq_distances(states, problem.states, problem.bandwidths.state)
        with torch.no_grad():
            return self._weights(states, log_psi, problem.actions, problem.bandwidths)[0]

    def _weights(self, queries: torch.Tensor, log_psi: torch.Tensor,
                 support_actions: torch.Tensor, bandwidths: Bandwidths
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Responsibilities at ``queries [m, ds]`` over their support: ``support_actions``
        ``[n, da]`` (every sample) or ``[m, k, da]`` (each query's neighbours); and the
        policy's mean squared action ``E||pi(x)||^2`` ``[m]`` there."""
        h_a = bandwidths.action
        td = TensorDict({self.tensor_keys.observation: queries.to(self._actor_dtype())},
                        batch_size=[queries.shape[0]])
        if not self.stochastic:
            policy_action = self.actor_network(td).get(self.tensor_keys.action).to(torch.float64)
            log_phi = _log_action_kernel(policy_action, support_actions, h_a)
            return torch.softmax(log_psi + log_phi, dim=-1), policy_action.pow(2).sum(-1)
        dist = self.actor_network.get_dist(td)
        if self.gaussian_closed_form:
            loc, scale = (x.to(torch.float64) for x in _gaussian_parameters(dist))
            widths = torch.sqrt(scale.pow(2) + h_a.pow(2))  # [m, da]
            log_phi = _log_action_kernel(loc, support_actions, widths)
            return (torch.softmax(log_psi + log_phi, dim=-1),
                    (loc.pow(2) + scale.pow(2)).sum(-1))
        samples = dist.rsample((self.policy_samples,)).to(torch.float64)  # [N, m, da]
        log_phi = torch.stack([_log_action_kernel(a, support_actions, h_a) for a in samples])
        return (torch.softmax(log_psi + log_phi, dim=-1).mean(0),
                samples.pow(2).sum(-1).mean(0))

    def _actor_dtype(self) -> torch.dtype:
        parameter = next(self.actor_network.parameters(), None)
        return torch.get_default_dtype() if parameter is None else parameter.dtype

    def _transition_rows(self, problem: _Problem, next_weights: torch.Tensor) -> torch.Tensor:
        """Rows of P: ``gamma_i`` times the mean of eps over the M samples of phi_i."""
        n, m_samples = problem.rewards.shape[0], self.next_state_samples
        if m_samples == 1:
            rows = next_weights  # [n, n] or [n, k]: the kernel mean is the only sample
        elif problem.neighbours is None:
            rows = next_weights.reshape(n, m_samples, n).mean(1)  # [n, n]
        else:
            rows = next_weights.reshape(n, m_samples * next_weights.shape[-1]) / m_samples
        return problem.discounts[:, None] * rows

    def _initial_weights(self, problem: _Problem, initial_weights: torch.Tensor) -> torch.Tensor:
        """eps_0: the mean responsibilities over the initial states, ``[n]``."""
        n = problem.rewards.shape[0]
        if problem.neighbours is None:
            return initial_weights.mean(0)
        columns = problem.neighbours[n * self.next_state_samples:]  # [n0, k]
        eps0 = torch.zeros(n, dtype=torch.float64).index_add(
            0, columns.flatten(), initial_weights.flatten())
        return eps0 / initial_weights.shape[0]

    def _p_matvec(self, problem: _Problem, p_rows: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``P x``, differentiable in ``p_rows``."""
        if problem.neighbours is None:
            return p_rows @ x
        return (p_rows * x[problem.p_columns]).sum(-1)

    def _solve(self, problem: _Problem, p_rows: torch.Tensor, eps0: torch.Tensor,
               r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float, tuple[int, ...]]:
        """``q = Lambda^{-1} r`` and ``mu = Lambda^{-T} eps_0``, the larger residual and the
        iterations of both solves."""
        if problem.neighbours is None:
            lam = torch.eye(r.shape[0], dtype=torch.float64) - p_rows
            lu, pivots = torch.linalg.lu_factor(lam)
            q = torch.linalg.lu_solve(lu, pivots, r[:, None]).squeeze(-1)
            mu = torch.linalg.lu_solve(lu, pivots, eps0[:, None], adjoint=True).squeeze(-1)
            residual = max(_relative_residual(lam @ q, r), _relative_residual(lam.T @ mu, eps0))
            return q, mu, residual, (0, 0)
        return self._solve_sparse(problem, p_rows, eps0, r)

    def _solve_sparse(self, problem: _Problem, p_rows: torch.Tensor, eps0: torch.Tensor,
                      r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float, tuple[int, ...]]:
        """Both systems by BiCGSTAB, reduced to the samples that carry weight.

        Entries of P below ``tol (1 - gamma) / (10 w)`` are left out: their sum over a row is
        below ``tol (1 - gamma) / 10``, so q moves by less than a tenth of the tolerance (in
        the max norm, mu in the 1-norm), as ``||Lambda^-1|| <= 1 / (1 - gamma)``; so are the
        entries of eps_0 below ``tol (1 - gamma) / (10 |supp eps_0|)`` (mu moves by less than
        ``tol / 10`` in the 1-norm, ``||eps_0||_1 = 1``). The action kernel leaves few samples
        with any weight (the set A: columns of P with an entry, and the support of eps_0);
        most weights underflow towards 0, and subnormal numbers make every product with them
        slow. Then exactly ``q_A = r_A + P_AA q_A``, ``q = r + P q_A`` and
        ``mu_A = eps0_A + P_AA^T mu_A``, ``mu = 0`` outside A, so BiCGSTAB runs on ``|A|``
        unknowns instead of n.
        """
        n, width = p_rows.shape
        p_columns = problem.p_columns
        assert p_columns is not None  # the sparse backend's problem
        margin = self.solver_tol * (1 - self.gamma) / 10
        drop_below = margin / width
        eps0 = torch.where(eps0 >= margin / max(int((eps0 > 0).sum()), 1), eps0, 0.0)
        flat = p_rows.flatten()  # [n w]
        keep = flat >= drop_below  # [n w]
        if not bool((~keep & (flat != 0)).any()):
            # nothing to drop but exact zeros (wide action kernels, terminal rows): the cached
            # structure of every candidate entry
            if problem.p_pattern is None:
                problem.p_pattern = CSRPattern.from_entries(
                    torch.arange(n).repeat_interleave(width), p_columns.flatten(), n)
            q, mu, residual, iterations = self._bicgstab_pair(
                problem.p_pattern.matrices(flat), r, eps0, self._warm_start)
            self._warm_start = (q, mu)
            return q, mu, residual, iterations
        kept = keep.nonzero().squeeze(1)  # [e] row-major positions
        rows, columns, entries = kept // width, p_columns.flatten()[kept], flat[kept]
        active = torch.zeros(n, dtype=torch.bool)
        active[columns] = True
        active |= eps0 > 0
        index = active.nonzero().squeeze(1)  # [a] the samples in A
        position = torch.full((n,), -1, dtype=torch.long)
        position[index] = torch.arange(index.shape[0])
        in_a = active[rows]  # [e] entries in the rows of A (their columns all are)
        pattern = CSRPattern.from_entries(position[rows[in_a]], position[columns[in_a]],
                                          index.shape[0])
        warm_start = None if self._warm_start is None else tuple(x[index]
                                                                 for x in self._warm_start)
        q_a, mu_a, residual, iterations = self._bicgstab_pair(
            pattern.matrices(entries[in_a]), r[index], eps0[index],
            warm_start)
        q_a = torch.zeros(n, dtype=torch.float64).index_copy_(0, index, q_a)
        q = r.index_add(0, rows, entries * q_a[columns])  # r + P q_A
        mu = torch.zeros(n, dtype=torch.float64).index_copy_(0, index, mu_a)
        self._warm_start = (q, mu)
        return q, mu, residual, iterations

    def _bicgstab_pair(self, matrices: tuple[torch.Tensor, torch.Tensor], r: torch.Tensor,
                       eps0: torch.Tensor, warm_start: tuple[torch.Tensor, ...] | None
                       ) -> tuple[torch.Tensor, torch.Tensor, float, tuple[int, ...]]:
        """``(I - P) q = r`` and ``(I - P^T) mu = eps_0`` from ``matrices = (P, P^T)``."""
        results = [solve_identity_minus(matrix, b, tol=self.solver_tol,
                                        max_iter=self.solver_max_iter,
                                        x_previous=None if warm_start is None else warm_start[k])
                   for k, (matrix, b) in enumerate(zip(matrices, (r, eps0), strict=True))]
        return (results[0].x, results[1].x, max(result.relative_residual for result in results),
                tuple(result.iterations for result in results))


def _log_action_kernel(policy_action: torch.Tensor, support_actions: torch.Tensor,
                       width: torch.Tensor) -> torch.Tensor:
    """Unnormalised log varphi between each query's action and its support's actions.

    ``policy_action [m, da]``; ``support_actions [n, da]`` (shared) or ``[m, k, da]``;
    ``width [da]`` or ``[m, da]`` -> ``[m, n]`` or ``[m, k]``.
    """
    if support_actions.ndim == 2 and width.ndim == 1:
        return -0.5 * scaled_sq_distances(policy_action, support_actions, width)
    support = support_actions if support_actions.ndim == 3 else support_actions[None]
    w = width if width.ndim == 1 else width[:, None, :]
    return -0.5 * ((policy_action[:, None, :] - support) / w).pow(2).sum(-1)


def _gaussian_parameters(dist: torch.distributions.Distribution) -> tuple[torch.Tensor,
                                                                          torch.Tensor]:
    base = dist.base_dist if isinstance(dist, torch.distributions.Independent) else dist
    if not isinstance(base, torch.distributions.Normal):
        raise ValueError("gaussian_closed_form needs a Normal (or Independent Normal) policy, "
                         f"got {type(dist).__name__}; use Monte-Carlo actions instead")
    return base.loc, base.scale


def _nearest(queries: torch.Tensor, states: torch.Tensor, bandwidth: torch.Tensor,
             k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` samples nearest each query under the state kernel: indices ``[m, k]``
    (ascending) and log psi ``[m, k]``.

    An exact k-d tree search in bandwidth units (``O(m log n)`` for low-dimensional states,
    where brute force would compute all ``m n`` distances).
    """
    scaled_states = (states / bandwidth).numpy()  # [n, ds]
    scaled_queries = (queries / bandwidth).numpy()  # [m, ds]
    distances, indices = cKDTree(scaled_states).query(scaled_queries, k=k,
                                                      workers=torch.get_num_threads())
    distances = torch.from_numpy(distances).reshape(queries.shape[0], k)  # [m, k]
    indices = torch.from_numpy(indices).reshape(queries.shape[0], k).to(torch.long)
    # ascending sample indices in each row: the CSR products then read x in memory order
    indices, by_index = torch.sort(indices, dim=1)
    return indices, -0.5 * distances.gather(1, by_index).pow(2)


def _read(tensordict: TensorDictBase, key: NestedKey, ndim: int) -> torch.Tensor:
    if key not in tensordict.keys(include_nested=True):
        raise KeyError(f"the dataset has no entry {key!r}; it has "
                       f"{sorted(map(str, tensordict.keys(True, True)))}. Remap with set_keys.")
    value = tensordict.get(key)
    if value.ndim != ndim:
        raise ValueError(f"{key!r} must have shape [n, d] ({ndim} dims), got {tuple(value.shape)}")
    return value


def _check_finite(key: NestedKey, value: torch.Tensor) -> None:
    if value.dtype.is_floating_point and not bool(value.isfinite().all()):
        bad = int((~value.isfinite()).sum())
        raise ValueError(f"{key!r} contains {bad} NaN or inf values")


def _relative_residual(lhs: torch.Tensor, rhs: torch.Tensor) -> float:
    denominator = torch.linalg.vector_norm(rhs)
    return float(torch.linalg.vector_norm(lhs - rhs) / denominator) if denominator > 0 else 0.0
