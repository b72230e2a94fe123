"""Tests of pipeline.lqg: closed form, gradient, Monte Carlo, env, behaviour datasets."""

import importlib

import numpy as np
import pytest
import torch
from tensordict import NestedKey
from tensordict.nn import TensorDictModule
from torchrl.envs import check_env_specs

from pipeline.envs import known_envs, make_env
from pipeline.lqg import (
    OFF_POLICY_THETA,
    OPTIMIZATION_THETA,
    LQGEnv,
    LQGParams,
    behaviour_theta,
    exact_gradient,
    expected_return,
    lqg_behaviour_dataset,
    lqg_matrices,
    lqg_reward,
    monte_carlo_return,
)

PARAMS = LQGParams()
GAINS = [OPTIMIZATION_THETA, OFF_POLICY_THETA, (-1.0, -0.9)]


def _generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _random_params(seed: int, **kwargs) -> LQGParams:
    """A non-diagonal 2-d problem, to test the general-matrix formulas."""
    rng = np.random.default_rng(seed)

    def matrix(scale: float) -> tuple[tuple[float, ...], ...]:
        return tuple(map(tuple, scale * rng.standard_normal((2, 2))))

    def spd() -> tuple[tuple[float, ...], ...]:
        root = rng.standard_normal((2, 2))
        return tuple(map(tuple, root @ root.T + 0.1 * np.eye(2)))

    return LQGParams(
        a=matrix(0.7),
        b=matrix(1.0),
        q=spd(),
        r=spd(),
        sigma=matrix(0.5),
        s0=tuple(rng.standard_normal(2)),
        **kwargs,
    )


def _riccati_return(theta, params: LQGParams, policy_std: float) -> float:
    """Independent oracle: backward recursion of the quadratic value of the closed loop.

    With :math:`V_t(s) = -(s^T W_t s + c_t)`, :math:`W_H = 0`, :math:`c_H = 0`, ``K = diag(theta)``,
    ``M = A + B K`` and action-noise covariance ``N = std^2 Sigma Sigma^T``:
    ``W_t = Q + K^T R K + gamma M^T W_{t+1} M``,
    ``c_t = tr(R N) + gamma (tr(W_{t+1} B N B^T) + c_{t+1})``, and
    ``J = -(s0^T W_0 s0 + tr(W_0 P_0) + c_0)`` with ``P_0 = std_0^2 I``.
    """
    a, b, q, r, sigma = (
        np.array(m, dtype=np.float64)
        for m in (params.a, params.b, params.q, params.r, params.sigma)
    )
    s0 = np.array(params.s0, dtype=np.float64)
    k = np.diag(np.asarray(theta, dtype=np.float64))
    m = a + b @ k
    n = policy_std**2 * sigma @ sigma.T
    w, c = np.zeros((2, 2)), 0.0
    for _ in range(params.horizon):
        c = np.trace(r @ n) + params.gamma * (np.trace(w @ b @ n @ b.T) + c)
        w = q + k.T @ r @ k + params.gamma * m.T @ w @ m
    p0 = params.initial_state_std**2 * np.eye(2)
    return float(-(s0 @ w @ s0 + np.trace(w @ p0) + c))


# ---------------------------------------------------------------- closed form


def test_zero_gain_return_is_a_geometric_sum() -> None:
    # theta = 0: s_t = A^t s0 = -[1.2^t, 1.1^t], J = -sum_t 0.9^t (1.44^t + 1.21^t)
    expected = -sum(((0.9 * x) ** 50 - 1) / (0.9 * x - 1) for x in (1.44, 1.21))
    got = expected_return(torch.zeros(2), PARAMS).item()
    assert got == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("policy_std", [0.0, 0.5])
def test_one_and_two_step_returns_by_hand(policy_std: float) -> None:
    # s0 = [-1, -1], theta = [-0.6, -0.8]: a0 = [0.6, 0.8], r0 = -(2 + 0.1 * 1.0) = -2.1,
    # and the policy noise adds -tr(R std^2 I) = -0.2 std^2 to each expected reward.
    noise = 0.2 * policy_std**2
    one = expected_return(OPTIMIZATION_THETA, LQGParams(horizon=1), policy_std=policy_std)
    assert one.item() == pytest.approx(-2.1 - noise, rel=1e-14)
    if policy_std == 0.0:
        # s1 = [-0.6, -0.3], a1 = [0.36, 0.24], r1 = -(0.45 + 0.1 * 0.1872) = -0.46872
        two = expected_return(OPTIMIZATION_THETA, LQGParams(horizon=2))
        assert two.item() == pytest.approx(-2.1 + 0.9 * -0.46872, rel=1e-14)


@pytest.mark.parametrize("theta", GAINS)
@pytest.mark.parametrize("policy_std", [0.0, 1.0])
@pytest.mark.parametrize("params", [PARAMS, LQGParams(initial_state_std=0.3), _random_params(0)])
def test_expected_return_matches_riccati_oracle(theta, policy_std: float, params) -> None:
    got = expected_return(theta, params, policy_std=policy_std).item()
    assert got == pytest.approx(_riccati_return(theta, params, policy_std), rel=1e-12)


def test_expected_return_is_float64_and_differentiable_in_both_arguments() -> None:
    theta = torch.tensor(OPTIMIZATION_THETA, dtype=torch.float32, requires_grad=True)
    std = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    value = expected_return(theta, PARAMS, policy_std=std)
    assert value.dtype == torch.float64 and value.shape == ()
    value.backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()
    assert std.grad is not None and std.grad < 0  # more noise, more cost


# ---------------------------------------------------------------- gradient


@pytest.mark.parametrize("theta", GAINS)
@pytest.mark.parametrize("policy_std", [0.0, 1.0])
@pytest.mark.parametrize("params", [PARAMS, LQGParams(initial_state_std=0.3), _random_params(1)])
def test_exact_gradient_matches_central_differences(theta, policy_std: float, params) -> None:
    h = 1e-6
    theta = torch.tensor(theta, dtype=torch.float64)
    finite_diff = torch.stack(
        [
            (
                expected_return(theta + h * e, params, policy_std=policy_std)
                - expected_return(theta - h * e, params, policy_std=policy_std)
            )
            / (2 * h)
            for e in torch.eye(2, dtype=torch.float64)
        ]
    )
    grad = exact_gradient(theta, params, policy_std=policy_std)
    assert grad.dtype == torch.float64 and grad.shape == (2,)
    torch.testing.assert_close(grad, finite_diff, rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------- Monte Carlo


@pytest.mark.parametrize("theta", GAINS)
def test_monte_carlo_of_deterministic_policy_is_exact(theta) -> None:
    estimate = monte_carlo_return(theta, PARAMS, policy_std=0.0, episodes=4, generator=_generator())
    assert estimate.std_error.item() == 0.0
    assert estimate.mean.item() == pytest.approx(expected_return(theta, PARAMS).item(), rel=1e-12)


@pytest.mark.parametrize("theta", GAINS)
@pytest.mark.parametrize("params", [PARAMS, LQGParams(initial_state_std=0.3)])
def test_monte_carlo_of_stochastic_policy_agrees_with_closed_form(theta, params) -> None:
    estimate = monte_carlo_return(
        theta, params, policy_std=1.0, episodes=20_000, generator=_generator(1)
    )
    exact = expected_return(theta, params, policy_std=1.0)
    assert estimate.std_error > 0
    assert abs(estimate.mean - exact) < 4 * estimate.std_error


def test_monte_carlo_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="episodes"):
        monte_carlo_return(
            OPTIMIZATION_THETA, PARAMS, policy_std=1.0, episodes=1, generator=_generator()
        )
    with pytest.raises(TypeError, match="torch.Generator"):
        monte_carlo_return(OPTIMIZATION_THETA, PARAMS, policy_std=1.0, episodes=2,
                           generator=0)  # type: ignore[arg-type]


# ---------------------------------------------------------------- argument checks


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"a": ((1.0,),)}, "LQGParams.a must be 2 x 2"),
        ({"s0": ()}, "at least one entry"),
        ({"horizon": 0}, "horizon"),
        ({"gamma": 1.5}, "gamma"),
        ({"initial_state_std": -1.0}, "initial_state_std"),
    ],
)
def test_params_reject_bad_values(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LQGParams(**kwargs)


@pytest.mark.parametrize(
    ("theta", "policy_std", "match"),
    [
        ((1.0, 2.0, 3.0), 0.0, "theta must have shape"),
        ((float("nan"), 0.0), 0.0, "theta must be finite"),
        (OPTIMIZATION_THETA, -1.0, "policy_std"),
        (OPTIMIZATION_THETA, float("inf"), "policy_std"),
        (OPTIMIZATION_THETA, torch.ones(2), "policy_std must be a scalar"),
    ],
)
def test_closed_form_rejects_bad_arguments(theta, policy_std, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        expected_return(theta, PARAMS, policy_std=policy_std)
    with pytest.raises(ValueError, match=match):
        exact_gradient(theta, PARAMS, policy_std=policy_std)


# ---------------------------------------------------------------- env


def test_env_is_registered_once_and_reimport_is_harmless() -> None:
    importlib.import_module("pipeline.lqg")
    importlib.import_module("pipeline.lqg")
    assert "lqg" in known_envs()


def test_env_passes_check_env_specs() -> None:
    check_env_specs(make_env("lqg", seed=0), seed=0)
    check_env_specs(make_env("lqg", seed=0, params=LQGParams(initial_state_std=0.5)), seed=0)


@pytest.mark.parametrize("theta", GAINS)
def test_env_rollout_gives_the_closed_form_deterministic_return(theta) -> None:
    env = make_env("lqg")
    gain = torch.tensor(theta, dtype=torch.float32)
    policy = TensorDictModule(lambda obs: obs * gain, in_keys=["observation"], out_keys=["action"])
    rollout = env.rollout(1000, policy)

    assert rollout.shape == (PARAMS.horizon,)
    assert rollout["observation"][0].tolist() == list(PARAMS.s0)
    assert rollout["next", "step_count"][-1].item() == PARAMS.horizon
    assert rollout["next", "truncated"].squeeze(-1).tolist() == [False] * 49 + [True]
    assert rollout["next", "done"].squeeze(-1).tolist() == [False] * 49 + [True]
    assert not rollout["next", "terminated"].any()
    rewards = rollout["next", "reward"].squeeze(-1).to(torch.float64)  # [H]
    discounted = (rewards * PARAMS.gamma ** torch.arange(PARAMS.horizon)).sum()
    assert discounted.item() == pytest.approx(expected_return(theta, PARAMS).item(), rel=1e-5)


def test_env_reward_and_transition_of_one_step() -> None:
    env = LQGEnv()
    td = env.reset()
    assert td["observation"].dtype == torch.float64
    td = env.step(td.set("action", torch.tensor([0.6, 0.8], dtype=torch.float64)))
    assert td["next", "reward"].item() == pytest.approx(-2.1, rel=1e-15)
    torch.testing.assert_close(
        td["next", "observation"], torch.tensor([-0.6, -0.3], dtype=torch.float64)
    )


def test_env_horizon_and_max_steps_truncate() -> None:
    assert make_env("lqg", params=LQGParams(horizon=7)).rollout(100).shape == (7,)
    rollout = make_env("lqg", max_steps=10).rollout(100)
    assert rollout.shape == (10,) and rollout["next", "truncated"][-1].item()


def test_env_refuses_to_step_past_the_horizon() -> None:
    env = LQGEnv(LQGParams(horizon=2))
    td = env.reset()
    for _ in range(2):
        td = env.rand_step(td)["next"]
    with pytest.raises(RuntimeError, match="reset"):
        env.rand_step(td)


def test_env_initial_state_noise_follows_the_seed() -> None:
    params = LQGParams(initial_state_std=0.5)

    def first_obs(seed: int) -> torch.Tensor:
        return make_env("lqg", params=params, seed=seed).reset()["observation"]

    assert torch.equal(first_obs(3), first_obs(3))
    assert not torch.equal(first_obs(3), first_obs(4))
    assert not torch.equal(first_obs(3), torch.tensor(params.s0, dtype=torch.float32))


# ---------------------------------------------------------------- behaviour datasets


def test_behaviour_theta_interpolates_from_on_to_off_policy() -> None:
    torch.testing.assert_close(behaviour_theta(0.0), torch.tensor(OPTIMIZATION_THETA).double())
    torch.testing.assert_close(behaviour_theta(1.0), torch.tensor(OFF_POLICY_THETA).double())
    torch.testing.assert_close(
        behaviour_theta(0.5), torch.tensor([-0.475, -0.65], dtype=torch.float64)
    )


def test_dataset_keys_shapes_episodes_and_flags() -> None:
    td = lqg_behaviour_dataset(120, 0.5, PARAMS, policy_std=1.0, generator=_generator())
    assert td.batch_size == (120,)
    floats: list[NestedKey] = ["observation", "action", ("next", "observation")]
    for key in floats:
        assert td[key].shape == (120, 2) and td[key].dtype == torch.float32
    assert td["next", "reward"].shape == (120, 1) and td["next", "reward"].dtype == torch.float32
    for key in ("terminated", "truncated", "done"):
        assert td["next", key].shape == (120, 1) and td["next", key].dtype == torch.bool
    assert td["episode"].dtype == torch.int64
    # 3 episodes of 50 steps, the last one cut at 20
    assert td["episode"].tolist() == [0] * 50 + [1] * 50 + [2] * 20
    done = td["next", "done"].squeeze(-1)
    assert done.nonzero().squeeze(-1).tolist() == [49, 99, 119]
    assert torch.equal(td["next", "truncated"], td["next", "done"])
    assert not td["next", "terminated"].any()
    # episodes start at s0 and chain: the next observation is the following observation
    starts = torch.tensor([0, 50, 100])
    assert (td["observation"][starts] == torch.tensor(PARAMS.s0)).all()
    assert torch.equal(
        td["observation"][1:][~done[:-1]], td["next", "observation"][:-1][~done[:-1]]
    )


def test_dataset_shorter_than_an_episode() -> None:
    td = lqg_behaviour_dataset(10, 0.0, PARAMS, policy_std=1.0, generator=_generator())
    assert td["episode"].tolist() == [0] * 10
    assert td["next", "done"].squeeze(-1).tolist() == [False] * 9 + [True]


@pytest.mark.parametrize("params", [PARAMS, _random_params(2)])
def test_dataset_transitions_follow_dynamics_and_rewards(params: LQGParams) -> None:
    td = lqg_behaviour_dataset(200, 0.5, params, policy_std=1.0, generator=_generator())
    mats = lqg_matrices(params)
    obs, action = td["observation"].double(), td["action"].double()  # [n, 2]
    torch.testing.assert_close(
        td["next", "observation"].double(),
        obs @ mats.a.T + action @ mats.b.T,
        rtol=1e-5,
        atol=1e-5,
    )
    torch.testing.assert_close(
        td["next", "reward"].double().squeeze(-1),
        lqg_reward(obs, action, mats.q, mats.r),
        rtol=1e-5,
        atol=1e-5,
    )


@pytest.mark.parametrize(("alpha", "theta"), [(0.0, OPTIMIZATION_THETA), (1.0, OFF_POLICY_THETA)])
def test_deterministic_dataset_acts_with_the_behaviour_gain(alpha: float, theta) -> None:
    td = lqg_behaviour_dataset(100, alpha, PARAMS, policy_std=0.0, generator=_generator())
    expected = td["observation"] * torch.tensor(theta, dtype=torch.float32)
    torch.testing.assert_close(td["action"], expected, rtol=1e-6, atol=1e-7)


def test_stochastic_dataset_noise_is_standard_around_the_mixed_gain() -> None:
    td = lqg_behaviour_dataset(10_000, 0.5, PARAMS, policy_std=1.0, generator=_generator())
    residual = td["action"].double() - td["observation"].double() * behaviour_theta(0.5)
    assert residual.mean(0).abs().max() < 0.05
    assert (residual.std(0) - 1.0).abs().max() < 0.05


def test_dataset_is_reproducible_from_the_generator_seed() -> None:
    def make(seed: int):
        return lqg_behaviour_dataset(75, 0.3, PARAMS, policy_std=1.0, generator=_generator(seed))

    assert (make(5) == make(5)).all()
    assert not torch.equal(make(5)["action"], make(6)["action"])


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"num_samples": 0}, ValueError, "num_samples"),
        ({"num_samples": 2.5}, ValueError, "num_samples"),
        ({"alpha": -0.1}, ValueError, "alpha"),
        ({"alpha": 1.1}, ValueError, "alpha"),
        ({"policy_std": -1.0}, ValueError, "policy_std"),
        ({"policy_std": float("nan")}, ValueError, "policy_std"),
        ({"generator": None}, TypeError, "torch.Generator"),
        ({"theta": (1.0, 2.0, 3.0), "theta_off": (1.0, 2.0, 3.0)}, ValueError, "theta"),
        ({"theta_off": (1.0,)}, ValueError, "same length"),
    ],
)
def test_dataset_rejects_bad_arguments(kwargs: dict, error: type, match: str) -> None:
    args = {
        "num_samples": 10,
        "alpha": 0.5,
        "params": PARAMS,
        "policy_std": 1.0,
        "generator": _generator(),
    }
    with pytest.raises(error, match=match):
        lqg_behaviour_dataset(**{**args, **kwargs})
