import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import IndependentNormal

from modules.kernels import cross_validated_bandwidth
from modules.nopg import Bandwidths, NOPGLoss, _Problem

F64 = torch.float64


def transitions(obs, act, next_obs, reward, terminated=None):
    n = obs.shape[0]
    if terminated is None:
        terminated = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): next_obs,
                       ("next", "reward"): reward, ("next", "terminated"): terminated}, [n])


class ConstantAction(torch.nn.Module):
    """pi(s) = theta for every state."""

    def __init__(self, theta: float) -> None:
        super().__init__()
        self.theta = torch.nn.Parameter(torch.tensor([theta], dtype=F64))

    def forward(self, obs):
        return self.theta.expand(obs.shape[0], 1)


def one_state_two_actions(terminal_second: bool = False):
    """Two samples at the same state s = 0 with actions -1 and +1, rewards 1 and 0, self-loops.

    With h_a = 1, eps_1(0) = sigma(-2 theta) for pi = theta: the state kernel is equal for
    both samples and log varphi_1 - log varphi_2 = ((theta - 1)^2 - (theta + 1)^2) / 2.
    """
    zeros = torch.zeros(2, 1, dtype=F64)
    terminated = torch.tensor([[False], [terminal_second]])
    data = transitions(zeros, torch.tensor([[-1.0], [1.0]], dtype=F64), zeros,
                       torch.tensor([[1.0], [0.0]], dtype=F64), terminated)
    bandwidths = Bandwidths(state=torch.ones(1, dtype=F64), action=torch.ones(1, dtype=F64),
                            next_state=torch.ones(1, dtype=F64))
    return data, bandwidths


@pytest.mark.parametrize("backend", ["dense", "sparse"])
def test_two_sample_mdp_matches_the_hand_computed_solution(backend):
    gamma, theta = 0.9, 0.3
    data, bandwidths = one_state_two_actions()
    policy = ConstantAction(theta)
    actor = TensorDictModule(policy, ["observation"], ["action"])
    loss = NOPGLoss(actor, gamma=gamma, initial_states=torch.zeros(1, 1), bandwidths=bandwidths,
                    backend=backend, solver_tol=1e-14)
    out = loss(data)
    e1 = 1 / (1 + math.exp(2 * theta))
    e = torch.tensor([e1, 1 - e1], dtype=F64)
    # P = gamma 1 e^T, so q = r + gamma/(1-gamma) (e^T r) 1, mu = e / (1 - gamma), J = e1/(1-g)
    torch.testing.assert_close(out["q"], torch.tensor([1.0, 0.0], dtype=F64)
                               + gamma / (1 - gamma) * e1)
    torch.testing.assert_close(out["mu"], e / (1 - gamma))
    torch.testing.assert_close(out["return_estimate"], torch.tensor(e1 / (1 - gamma), dtype=F64))
    out["loss_objective"].backward()
    grad = policy.theta.grad
    torch.testing.assert_close(grad, torch.tensor([2 * e1 * (1 - e1) / (1 - gamma)], dtype=F64))


def test_terminal_transition_has_no_future():
    gamma, theta = 0.9, -0.2
    data, bandwidths = one_state_two_actions(terminal_second=True)
    actor = TensorDictModule(ConstantAction(theta), ["observation"], ["action"])
    out = NOPGLoss(actor, gamma=gamma, initial_states=torch.zeros(1, 1),
                   bandwidths=bandwidths)(data)
    e1 = 1 / (1 + math.exp(2 * theta))
    # q_2 = r_2 = 0 (gamma_2 = 0) and q_1 = 1 + gamma e1 q_1
    torch.testing.assert_close(out["q"], torch.tensor([1 / (1 - gamma * e1), 0.0], dtype=F64))
    torch.testing.assert_close(out["return_estimate"],
                               torch.tensor(e1 / (1 - gamma * e1), dtype=F64))


@pytest.mark.parametrize("backend", ["dense", "sparse"])
def test_action_cost_of_a_constant_action_is_paid_at_every_step(backend):
    # pi = theta everywhere costs c theta^2 per step: r_pi = r - gamma c theta^2 1 and, with
    # P = gamma 1 e^T, q and J fall by c theta^2 times the discounted number of future steps
    gamma, theta, cost = 0.9, 0.3, 0.5
    data, bandwidths = one_state_two_actions()
    policy = ConstantAction(theta)
    actor = TensorDictModule(policy, ["observation"], ["action"])
    loss = NOPGLoss(actor, gamma=gamma, initial_states=torch.zeros(1, 1), bandwidths=bandwidths,
                    backend=backend, action_cost=cost, solver_tol=1e-14)
    out = loss(data)
    e1 = 1 / (1 + math.exp(2 * theta))
    torch.testing.assert_close(out["q"], torch.tensor([1.0, 0.0], dtype=F64)
                               + gamma / (1 - gamma) * (e1 - cost * theta**2))
    torch.testing.assert_close(out["return_estimate"],
                               torch.tensor((e1 - cost * theta**2) / (1 - gamma), dtype=F64))
    out["loss_objective"].backward()
    torch.testing.assert_close(policy.theta.grad, torch.tensor(
        [(2 * e1 * (1 - e1) + 2 * cost * theta) / (1 - gamma)], dtype=F64))


def test_action_cost_stops_at_a_terminal_transition():
    gamma, theta, cost = 0.9, -0.2, 0.5
    data, bandwidths = one_state_two_actions(terminal_second=True)
    actor = TensorDictModule(ConstantAction(theta), ["observation"], ["action"])
    out = NOPGLoss(actor, gamma=gamma, initial_states=torch.zeros(1, 1), bandwidths=bandwidths,
                   action_cost=cost)(data)
    e1 = 1 / (1 + math.exp(2 * theta))
    # q_2 = r_2 = 0, q_1 = 1 - gamma c theta^2 + gamma e1 q_1, J = e1 q_1 - c theta^2
    q1 = (1 - gamma * cost * theta**2) / (1 - gamma * e1)
    torch.testing.assert_close(out["q"], torch.tensor([q1, 0.0], dtype=F64))
    torch.testing.assert_close(out["return_estimate"],
                               torch.tensor(e1 * q1 - cost * theta**2, dtype=F64))


@pytest.mark.parametrize("closed_form", [True, False])
def test_action_cost_of_a_gaussian_policy_is_its_mean_squared_action(closed_form):
    # one_state_three_actions: J = (eps^T r - c E[a^2]) / (1 - gamma); closed form
    # E[a^2] = loc^2 + std^2, Monte Carlo the mean over the fixed samples' squares
    gamma, h_a, cost, loc, std = 0.9, 0.4, 0.3, 0.2, 0.5
    noise = torch.tensor([-1.3, 0.4, 1.1, 2.0], dtype=F64)
    data, bandwidths = one_state_three_actions(h_a)
    plain, costly = (NOPGLoss(constant_gaussian_actor(loc, std, FixedNoiseNormal, noise=noise),
                              gamma=gamma, initial_states=torch.zeros(1, 1, dtype=F64),
                              bandwidths=bandwidths, gaussian_closed_form=closed_form,
                              policy_samples=4, action_cost=c) for c in (0.0, cost))
    squared = loc**2 + std**2 if closed_form else float((loc + std * noise).pow(2).mean())
    torch.testing.assert_close(costly(data)["return_estimate"],
                               plain(data)["return_estimate"] - cost * squared / (1 - gamma))


def random_problem(n=40, seed=0, dtype=F64):
    generator = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 2, generator=generator, dtype=dtype) * 4 - 2
    act = torch.rand(n, 1, generator=generator, dtype=dtype) * 2 - 1
    next_obs = obs + 0.3 * act + 0.1 * torch.randn(n, 2, generator=generator, dtype=dtype)
    reward = -(obs.pow(2).sum(-1, keepdim=True)) - 0.1 * act.pow(2)
    terminated = torch.rand(n, 1, generator=generator) < 0.1
    s0 = torch.rand(4, 2, generator=generator, dtype=dtype) * 2 - 1
    return transitions(obs, act, next_obs, reward, terminated), s0


def prepared(loss: NOPGLoss) -> _Problem:
    """The kernel problem the loss prepared in its last forward."""
    assert loss._problem is not None, "the loss has not been called yet"
    return loss._problem


def deterministic_actor(seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    return TensorDictModule(net.double(), ["observation"], ["action"])


def gaussian_actor(std: float, seed=0):
    torch.manual_seed(seed)

    class MeanAndScale(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.mean = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.Tanh(),
                                            torch.nn.Linear(8, 1))
            self.log_std = torch.nn.Parameter(torch.tensor([math.log(std)]))

        def forward(self, obs):
            loc = self.mean(obs)
            return loc, self.log_std.exp().expand_as(loc)

    module = TensorDictModule(MeanAndScale().double(), ["observation"], ["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                              distribution_class=IndependentNormal, return_log_prob=False)


BANDWIDTHS = Bandwidths(state=torch.tensor([0.5, 0.5], dtype=F64),
                        action=torch.tensor([0.3], dtype=F64),
                        next_state=torch.tensor([0.5, 0.5], dtype=F64))


def parameters_vector(module):
    return torch.cat([p.detach().flatten() for p in module.parameters()])


def set_parameters(module, vector):
    offset = 0
    for p in module.parameters():
        p.data.copy_(vector[offset : offset + p.numel()].view_as(p))
        offset += p.numel()


def finite_difference_gradient(loss, data, module, step=1e-6, seed=None):
    theta = parameters_vector(module)
    grad = torch.zeros_like(theta)
    for i in range(theta.numel()):
        values = []
        for sign in (1, -1):
            shifted = theta.clone()
            shifted[i] += sign * step
            set_parameters(module, shifted)
            if seed is not None:
                torch.manual_seed(seed)
            values.append(loss(data)["return_estimate"].item())
        grad[i] = (values[0] - values[1]) / (2 * step)
    set_parameters(module, theta)
    return grad


def autograd_gradient(loss, data, module, seed=None):
    module.zero_grad()
    if seed is not None:
        torch.manual_seed(seed)
    (-loss(data)["loss_objective"]).backward()
    return torch.cat([p.grad.flatten() for p in module.parameters()])


@pytest.mark.parametrize("action_cost", [0.0, 0.3])
@pytest.mark.parametrize("backend", ["dense", "sparse"])
def test_deterministic_gradient_matches_finite_differences(backend, action_cost):
    data, s0 = random_problem()
    actor = deterministic_actor()
    loss = NOPGLoss(actor, gamma=0.95, initial_states=s0, bandwidths=BANDWIDTHS,
                    backend=backend, num_neighbours=40, solver_tol=1e-13,
                    action_cost=action_cost)
    # the iterative solver's tolerance (1e-13 relative) bounds the finite differences' accuracy
    torch.testing.assert_close(autograd_gradient(loss, data, actor),
                               finite_difference_gradient(loss, data, actor, step=1e-5),
                               rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("action_cost", [0.0, 0.3])
@pytest.mark.parametrize("closed_form", [True, False])
def test_stochastic_gradient_matches_finite_differences(closed_form, action_cost):
    data, s0 = random_problem(seed=1)
    actor = gaussian_actor(std=0.4)
    loss = NOPGLoss(actor, gamma=0.9, initial_states=s0, bandwidths=BANDWIDTHS,
                    gaussian_closed_form=closed_form, policy_samples=8,
                    action_cost=action_cost)
    seed = None if closed_form else 123  # the same Monte-Carlo noise at every evaluation
    torch.testing.assert_close(autograd_gradient(loss, data, actor, seed),
                               finite_difference_gradient(loss, data, actor, seed=seed),
                               rtol=1e-5, atol=1e-7)


def test_gradient_has_both_terms_of_eq_5_9():
    """The full gradient differs from the semi-gradient that ignores dP (term B)."""
    data, s0 = random_problem(seed=2)
    actor = deterministic_actor(seed=3)
    loss = NOPGLoss(actor, gamma=0.95, initial_states=s0, bandwidths=BANDWIDTHS)
    full = autograd_gradient(loss, data, actor)
    out = loss(data)
    problem = prepared(loss)
    weights, _ = loss._responsibilities(problem)
    eps0 = loss._initial_weights(problem, weights[data.shape[0]:])
    actor.zero_grad()
    (eps0 @ out["q"]).backward()
    term_a = torch.cat([p.grad.flatten() for p in actor.parameters()])
    assert torch.linalg.vector_norm(full - term_a) > 1e-3 * torch.linalg.vector_norm(full)


def test_theorem_1_the_solution_satisfies_the_nonparametric_bellman_equation():
    data, s0 = random_problem(n=50, seed=4)
    actor = deterministic_actor(seed=5)
    loss = NOPGLoss(actor, gamma=0.95, initial_states=s0, bandwidths=BANDWIDTHS)
    out = loss(data)
    problem = prepared(loss)
    weights, _ = loss._responsibilities(problem)
    p = loss._transition_rows(problem, weights[: data.shape[0]])
    assert bool((p >= 0).all())
    torch.testing.assert_close(p.sum(-1), problem.discounts)  # strictly sub-stochastic rows
    lam = torch.eye(50, dtype=F64) - p
    assert torch.linalg.matrix_rank(lam) == 50
    # eq. 5.6 at arbitrary states: V(s) = eps(s)^T (r + gamma_i V(s'_i))
    states = torch.rand(20, 2, dtype=F64) * 4 - 2
    next_values = loss.value(data["next", "observation"], out["q"])
    rhs = loss._weights_at(states) @ (problem.rewards + problem.discounts * next_values)
    torch.testing.assert_close(loss.value(states, out["q"]), rhs, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out["return_estimate"], loss.value(s0, out["q"]).mean())


def test_stochastic_tends_to_deterministic_as_the_variance_vanishes():
    data, s0 = random_problem(seed=6)
    deterministic = deterministic_actor(seed=7)
    stochastic = gaussian_actor(std=1e-5, seed=7)
    stochastic.module[0].module.mean.load_state_dict(deterministic.module.state_dict())
    out_d = NOPGLoss(deterministic, gamma=0.9, initial_states=s0, bandwidths=BANDWIDTHS)(data)
    for closed_form in (True, False):
        loss_s = NOPGLoss(stochastic, gamma=0.9, initial_states=s0, bandwidths=BANDWIDTHS,
                          gaussian_closed_form=closed_form, policy_samples=4)
        out_s = loss_s(data)
        torch.testing.assert_close(out_s["return_estimate"], out_d["return_estimate"],
                                   rtol=1e-4, atol=1e-6)


class ConstantGaussian(torch.nn.Module):
    """pi(.|s) = N(loc, std^2) for every state, with parameters loc and log std."""

    def __init__(self, loc: float, std: float) -> None:
        super().__init__()
        self.loc = torch.nn.Parameter(torch.tensor([loc], dtype=F64))
        self.log_std = torch.nn.Parameter(torch.tensor([math.log(std)], dtype=F64))

    def forward(self, obs):
        n = obs.shape[0]
        return self.loc.expand(n, 1), self.log_std.exp().expand(n, 1)


class FixedNoiseNormal(torch.distributions.Normal):
    """A Normal whose N reparameterised samples are loc + scale z_k for given z_1..z_N."""

    def __init__(self, loc, scale, noise):
        super().__init__(loc, scale)
        self.noise = noise

    def rsample(self, sample_shape=()):
        assert tuple(sample_shape) == (self.noise.numel(),)
        return self.loc + self.scale * self.noise.reshape(-1, *[1] * self.loc.ndim)


def constant_gaussian_actor(loc, std, distribution_class=IndependentNormal, **kwargs):
    module = TensorDictModule(ConstantGaussian(loc, std), ["observation"], ["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                              distribution_class=distribution_class,
                              distribution_kwargs=kwargs or None, return_log_prob=False)


ACTIONS_3 = torch.tensor([-0.8, 0.1, 0.9], dtype=F64)
REWARDS_3 = torch.tensor([1.0, 0.0, 0.5], dtype=F64)


def one_state_three_actions(h_a):
    """Three samples at s = 0 with actions ACTIONS_3, rewards REWARDS_3 and self-loops.

    psi is equal for all samples, so eps(0) only depends on the action kernel; every query
    (next states and s_0) is 0, so P = gamma 1 eps^T, q = r + gamma / (1 - gamma) (eps^T r) 1,
    mu = eps / (1 - gamma) and J = eps^T r / (1 - gamma) for every policy parameter.
    """
    zeros = torch.zeros(3, 1, dtype=F64)
    data = transitions(zeros, ACTIONS_3[:, None], zeros, REWARDS_3[:, None])
    bandwidths = Bandwidths(state=torch.ones(1, dtype=F64), action=torch.tensor([h_a], dtype=F64),
                            next_state=torch.ones(1, dtype=F64))
    return data, bandwidths


def check_single_state_solution(loss, data, actor, gamma, eps, loc, log_std):
    """q, mu, J of one_state_three_actions from the hand-computed eps (a function of the
    leaf tensors loc, log_std), and the gradient of -J from autograd through that formula."""
    out = loss(data)
    j = eps @ REWARDS_3 / (1 - gamma)
    torch.testing.assert_close(out["q"], REWARDS_3 + gamma * j.detach(), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out["mu"], eps.detach() / (1 - gamma), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out["return_estimate"], j.detach(), rtol=1e-10, atol=1e-12)
    out["loss_objective"].backward()
    j.backward()
    module = actor.module[0].module
    torch.testing.assert_close(module.loc.grad, -loc.grad.reshape(1), rtol=1e-8, atol=1e-12)
    torch.testing.assert_close(module.log_std.grad, -log_std.grad.reshape(1), rtol=1e-8,
                               atol=1e-12)


def test_closed_form_responsibilities_integrate_the_action_kernel_against_the_gaussian():
    # gaussian_closed_form (NOPGLoss doc): E_{a ~ N(mu, s^2)} varphi_i(a) = N(a_i; mu, s^2 + h^2),
    # then normalised over the samples (psi cancels): eps_i = N(a_i; mu, s^2 + h^2) / sum_j ...
    gamma, h_a = 0.9, 0.4
    data, bandwidths = one_state_three_actions(h_a)
    actor = constant_gaussian_actor(0.2, 0.5)
    loss = NOPGLoss(actor, gamma=gamma, initial_states=torch.zeros(1, 1, dtype=F64),
                    bandwidths=bandwidths, gaussian_closed_form=True)
    loc = torch.tensor(0.2, dtype=F64, requires_grad=True)
    log_std = torch.tensor(math.log(0.5), dtype=F64, requires_grad=True)
    variance = (2 * log_std).exp() + h_a**2  # 0.25 + 0.16
    density = (-(ACTIONS_3 - loc).pow(2) / (2 * variance)).exp() / (2 * math.pi * variance).sqrt()
    eps = density / density.sum()
    check_single_state_solution(loss, data, actor, gamma, eps, loc, log_std)


def test_monte_carlo_responsibilities_average_the_normalised_weights_over_the_samples():
    # eq. 5.5: eps_i(s) = E_{a ~ pi(.|s)} [psi_i(s) varphi_i(a) / sum_j psi_j(s) varphi_j(a)],
    # estimated by the mean over the policy_samples actions a_k = mu + s z_k (z fixed here)
    gamma, h_a = 0.9, 0.4
    noise = torch.tensor([-1.3, 0.4, 1.1, 2.0], dtype=F64)
    data, bandwidths = one_state_three_actions(h_a)
    actor = constant_gaussian_actor(0.2, 0.5, FixedNoiseNormal, noise=noise)
    loss = NOPGLoss(actor, gamma=gamma, initial_states=torch.zeros(1, 1, dtype=F64),
                    bandwidths=bandwidths, policy_samples=4)
    loc = torch.tensor(0.2, dtype=F64, requires_grad=True)
    log_std = torch.tensor(math.log(0.5), dtype=F64, requires_grad=True)
    actions = loc + log_std.exp() * noise  # [4]
    kernel = (-(actions[:, None] - ACTIONS_3).pow(2) / (2 * h_a**2)).exp()  # [4, 3]
    eps = (kernel / kernel.sum(1, keepdim=True)).mean(0)
    check_single_state_solution(loss, data, actor, gamma, eps, loc, log_std)


def test_monte_carlo_responsibilities_converge_to_the_integral_of_eq_5_5():
    loc, std, h_a, n_samples = 0.2, 0.5, 0.4, 2000
    data, bandwidths = one_state_three_actions(h_a)
    loss = NOPGLoss(constant_gaussian_actor(loc, std), gamma=0.9,
                    initial_states=torch.zeros(1, 1, dtype=F64), bandwidths=bandwidths,
                    policy_samples=n_samples)
    loss(data)
    torch.manual_seed(0)
    estimate = loss._weights_at(torch.zeros(8, 1, dtype=F64))  # [8 queries, 3]: 8 estimates
    # eq. 5.5's integral over a = loc + std z by a Riemann sum on a fine grid of z (the
    # integrand is smooth and its Gaussian factor negligible beyond |z| = 12)
    z = torch.linspace(-12, 12, 4801, dtype=F64)
    weight = (-z.pow(2) / 2).exp() / math.sqrt(2 * math.pi) * (z[1] - z[0])  # [G]
    kernel = (-(loc + std * z[:, None] - ACTIONS_3).pow(2) / (2 * h_a**2)).exp()  # [G, 3]
    ratio = kernel / kernel.sum(1, keepdim=True)  # [G, 3] each in [0, 1]
    exact = weight @ ratio
    sd = (weight @ ratio.pow(2) - exact.pow(2)).sqrt()  # of a single sample's ratio
    assert bool(((estimate - exact).abs() <= 5 * sd / math.sqrt(n_samples)).all())


def test_next_state_queries_spread_with_the_next_state_bandwidth_times_its_factor():
    generator = torch.Generator().manual_seed(22)
    n, m_samples, factor = 30, 400, torch.tensor([2.0, 0.5], dtype=F64)
    obs = torch.rand(n, 2, generator=generator, dtype=F64)
    next_obs = obs * torch.tensor([4.0, 0.25], dtype=F64) + 0.01 * torch.randn(
        n, 2, generator=generator, dtype=F64)
    data = transitions(obs, torch.rand(n, 1, generator=generator, dtype=F64), next_obs,
                       torch.zeros(n, 1, dtype=F64))
    loss = NOPGLoss(deterministic_actor(), gamma=0.9, initial_states=obs[:2],
                    next_state_factor=factor.tolist(), next_state_samples=m_samples)
    loss(data)
    # select_bandwidths: h_next = CV bandwidth of the next observations times next_state_factor
    h_next = cross_validated_bandwidth(next_obs) * factor
    torch.testing.assert_close(loss.prepared_bandwidths.next_state, h_next, rtol=1e-12, atol=0)
    for other in (cross_validated_bandwidth(obs) * factor, loss.prepared_bandwidths.state,
                  cross_validated_bandwidth(next_obs)):
        assert bool(((other / h_next).log().abs() > 0.5).all())  # the data tell them apart
    # the M samples of phi_i are s'_i + h_next z: per dimension mean 0 and standard deviation
    # h_next (sampling errors ~ h / sqrt(N) and h / sqrt(2 N) for N = n M draws)
    offsets = (prepared(loss).queries[: n * m_samples].reshape(n, m_samples, 2)
               - next_obs[:, None]).reshape(-1, 2)
    draws = offsets.shape[0]
    assert bool((offsets.mean(0).abs() < 5 * h_next / math.sqrt(draws)).all())
    assert bool(((offsets.std(0) / h_next - 1).abs() < 5 / math.sqrt(2 * draws)).all())


def test_sparse_backend_agrees_with_the_exact_one():
    data, s0 = random_problem(n=300, seed=8)
    actor = deterministic_actor(seed=9)
    narrow = Bandwidths(state=torch.tensor([0.15, 0.15], dtype=F64),
                        action=torch.tensor([0.3], dtype=F64),
                        next_state=torch.tensor([0.15, 0.15], dtype=F64))
    dense = NOPGLoss(actor, gamma=0.9, initial_states=s0, bandwidths=narrow)
    sparse = NOPGLoss(actor, gamma=0.9, initial_states=s0, bandwidths=narrow, backend="sparse",
                      num_neighbours=60)
    grad_dense = autograd_gradient(dense, data, actor)
    grad_sparse = autograd_gradient(sparse, data, actor)
    torch.testing.assert_close(sparse(data)["return_estimate"], dense(data)["return_estimate"],
                               rtol=1e-3, atol=1e-6)
    cosine = torch.nn.functional.cosine_similarity(grad_dense, grad_sparse, dim=0)
    assert cosine > 0.999


def test_float32_dataset_and_actor_are_accepted():
    data, s0 = random_problem(seed=10, dtype=torch.float32)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    actor = TensorDictModule(net, ["observation"], ["action"])
    out = NOPGLoss(actor, gamma=0.9, initial_states=s0)(data)
    assert out["loss_objective"].dtype == torch.float32
    assert out["return_estimate"].dtype == F64
    out["loss_objective"].backward()
    assert all(p.grad is not None and p.grad.isfinite().all() for p in net.parameters())


def test_bandwidths_are_chosen_from_the_data_and_scaled_by_the_factors():
    data, s0 = random_problem(seed=11)
    actor = deterministic_actor()
    plain = NOPGLoss(actor, gamma=0.9, initial_states=s0)
    plain(data)
    scaled = NOPGLoss(actor, gamma=0.9, initial_states=s0, state_factor=2.0, action_factor=10.0)
    scaled(data)
    torch.testing.assert_close(scaled.prepared_bandwidths.state,
                               2.0 * plain.prepared_bandwidths.state)
    torch.testing.assert_close(scaled.prepared_bandwidths.action,
                               10.0 * plain.prepared_bandwidths.action)


def test_keys_can_be_remapped():
    data, s0 = random_problem(seed=12)
    data.rename_key_(("next", "reward"), "cost")
    loss = NOPGLoss(deterministic_actor(), gamma=0.9, initial_states=s0, bandwidths=BANDWIDTHS)
    with pytest.raises(KeyError, match=r"no entry .*reward.*set_keys"):
        loss(data)
    loss.set_keys(reward="cost")
    assert loss(data)["return_estimate"].isfinite()


@pytest.mark.parametrize("mutate, error, message", [
    (lambda d: d["observation"].__setitem__((0, 0), float("nan")), ValueError,
     "'observation' contains 1 NaN or inf"),
    (lambda d: d.set("action", d["action"].squeeze(-1)), ValueError, r"shape \[n, d\]"),
    (lambda d: d.set(("next", "reward"), d["next", "reward"].expand(-1, 2)), ValueError,
     r"'reward'\) must have shape \[n, 1\], got \(40, 2\)"),
    (lambda d: d.set(("next", "terminated"), d["next", "terminated"].expand(-1, 3)), ValueError,
     r"'terminated'\) must have shape \[n, 1\], got \(40, 3\)"),
])
@pytest.mark.parametrize("backend", ["dense", "sparse"])
def test_bad_datasets_are_refused(mutate, error, message, backend):
    data, s0 = random_problem(seed=13)
    mutate(data)
    with pytest.raises(error, match=message):
        NOPGLoss(deterministic_actor(), gamma=0.9, initial_states=s0, backend=backend)(data)


@pytest.mark.parametrize("bandwidths, message", [
    (Bandwidths(BANDWIDTHS.state[:1], BANDWIDTHS.action, BANDWIDTHS.next_state),
     r"the state bandwidth must have shape \[2\], got \(1,\)"),
    (Bandwidths(BANDWIDTHS.state, BANDWIDTHS.action.repeat(3), BANDWIDTHS.next_state),
     r"the action bandwidth must have shape \[1\], got \(3,\)"),
    (Bandwidths(-BANDWIDTHS.state, BANDWIDTHS.action, BANDWIDTHS.next_state),
     "the state bandwidth must be positive and finite"),
    (Bandwidths(BANDWIDTHS.state, BANDWIDTHS.action, BANDWIDTHS.next_state * float("inf")),
     "the next-state bandwidth must be positive and finite"),
])
@pytest.mark.parametrize("backend", ["dense", "sparse"])
def test_bad_bandwidths_are_refused_by_both_backends(bandwidths, message, backend):
    data, s0 = random_problem(seed=13)
    loss = NOPGLoss(deterministic_actor(), gamma=0.9, initial_states=s0, bandwidths=bandwidths,
                    backend=backend)
    with pytest.raises(ValueError, match=message):
        loss(data)


@pytest.mark.parametrize("kwargs, message", [
    (dict(gamma=1.0), r"gamma must be in \(0, 1\)"),
    (dict(initial_states=torch.zeros(3)), r"initial_states must have shape \[n0, obs_dim\]"),
    (dict(backend="gpu"), "backend must be 'dense' or 'sparse'"),
    (dict(num_neighbours=0), "num_neighbours must be >= 1"),
    (dict(gaussian_closed_form=True), "needs a stochastic"),
    (dict(action_cost=-0.1), r"action_cost must be finite and >= 0, got -0.1"),
    (dict(action_cost=float("nan")), "action_cost must be finite and >= 0, got nan"),
])
def test_bad_arguments_are_refused(kwargs, message):
    arguments = dict(gamma=0.9, initial_states=torch.zeros(2, 2)) | kwargs
    with pytest.raises(ValueError, match=message):
        NOPGLoss(deterministic_actor(), **arguments)


def test_sparse_backend_with_several_next_state_samples_matches_dense():
    """M > 1 puts repeated neighbours in a row of P: the CSR products must still sum them."""
    data, s0 = random_problem(n=60, seed=14)
    actor = deterministic_actor(seed=15)
    kwargs = dict(gamma=0.9, initial_states=s0, bandwidths=BANDWIDTHS, next_state_samples=3)
    dense = NOPGLoss(actor, **kwargs)(data)
    sparse = NOPGLoss(actor, backend="sparse", num_neighbours=60, solver_tol=1e-13,
                      **kwargs)(data)
    torch.testing.assert_close(sparse["return_estimate"], dense["return_estimate"],
                               rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(sparse["mu"], dense["mu"], rtol=1e-8, atol=1e-10)


NARROW_ACTION = Bandwidths(state=torch.tensor([0.5, 0.5], dtype=F64),
                           action=torch.tensor([0.02], dtype=F64),
                           next_state=torch.tensor([0.5, 0.5], dtype=F64))


def test_sparse_solve_reduced_to_the_weighted_samples_equals_the_dense_solve():
    """A narrow action kernel leaves most entries of P below the drop threshold: the sparse
    backend (here with every sample a neighbour) then solves on the few samples with weight,
    and q, mu, J and the gradient must still be the dense backend's."""
    data, s0 = random_problem(n=200, seed=16)
    actor = deterministic_actor(seed=17)
    kwargs = dict(gamma=0.9, initial_states=s0, bandwidths=NARROW_ACTION)
    dense = NOPGLoss(actor, **kwargs)
    sparse = NOPGLoss(actor, backend="sparse", num_neighbours=200, solver_tol=1e-12, **kwargs)
    out_dense, out_sparse = dense(data), sparse(data)
    assert prepared(sparse).p_pattern is None  # the reduced path, not the full pattern
    assert int((out_sparse["mu"] == 0).sum()) > 100  # samples outside A: mu exactly 0
    torch.testing.assert_close(out_sparse["q"], out_dense["q"], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out_sparse["mu"], out_dense["mu"], rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(out_sparse["return_estimate"], out_dense["return_estimate"],
                               rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(autograd_gradient(sparse, data, actor),
                               autograd_gradient(dense, data, actor), rtol=1e-7, atol=1e-9)


def test_sparse_solve_with_nothing_to_drop_uses_the_cached_pattern():
    data, s0 = random_problem(n=50, seed=18)
    actor = deterministic_actor(seed=19)
    wide = Bandwidths(state=torch.tensor([5.0, 5.0], dtype=F64),
                      action=torch.tensor([5.0], dtype=F64),
                      next_state=torch.tensor([5.0, 5.0], dtype=F64))
    kwargs = dict(gamma=0.9, initial_states=s0, bandwidths=wide)
    sparse = NOPGLoss(actor, backend="sparse", num_neighbours=50, solver_tol=1e-12, **kwargs)
    out_sparse = sparse(data)
    assert prepared(sparse).p_pattern is not None
    out_dense = NOPGLoss(actor, **kwargs)(data)
    torch.testing.assert_close(out_sparse["q"], out_dense["q"], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out_sparse["mu"], out_dense["mu"], rtol=1e-9, atol=1e-11)
    assert out_sparse["solver_iterations"].tolist()[0] > 0
    assert out_dense["solver_iterations"].tolist() == [0, 0]


def test_sparse_neighbours_are_the_nearest_under_the_state_kernel():
    data, s0 = random_problem(n=300, seed=20)
    loss = NOPGLoss(deterministic_actor(), gamma=0.9, initial_states=s0, backend="sparse",
                    bandwidths=BANDWIDTHS, num_neighbours=7)
    loss(data)
    problem = prepared(loss)
    queries = torch.cat([data["next", "observation"], s0])
    sq = ((queries[:, None] - data["observation"][None]) / BANDWIDTHS.state).pow(2).sum(-1)
    expected = torch.topk(sq, 7, dim=1, largest=False).indices.sort(dim=1).values
    assert problem.neighbours is not None and torch.equal(problem.neighbours, expected)
    torch.testing.assert_close(problem.log_psi, -0.5 * sq.gather(1, problem.neighbours))
