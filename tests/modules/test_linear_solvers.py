import pytest
import torch

from modules.linear_solvers import SolverError, bicgstab


def substochastic_system(n: int, gamma: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    p = torch.rand(n, n, generator=generator, dtype=torch.float64)
    p = gamma * p / p.sum(-1, keepdim=True)  # rows sum to gamma: Lambda = I - P is not symmetric
    b = torch.randn(n, generator=generator, dtype=torch.float64)
    return torch.eye(n, dtype=torch.float64) - p, b


def test_solves_a_non_symmetric_system():
    lam, b = substochastic_system(60, 0.95, seed=0)
    assert not torch.allclose(lam, lam.T)
    result = bicgstab(lambda x: lam @ x, b, tol=1e-12)
    torch.testing.assert_close(result.x, torch.linalg.solve(lam, b), rtol=1e-9, atol=1e-9)
    assert result.relative_residual <= 1e-12
    transposed = bicgstab(lambda x: lam.T @ x, b, tol=1e-12)
    torch.testing.assert_close(transposed.x, torch.linalg.solve(lam.T, b), rtol=1e-9, atol=1e-9)


def test_warm_start_at_the_solution_needs_no_iteration():
    lam, b = substochastic_system(20, 0.9, seed=1)
    exact = torch.linalg.solve(lam, b)
    assert bicgstab(lambda x: lam @ x, b, x0=exact, tol=1e-10).iterations == 0


def test_zero_right_hand_side_gives_zero():
    lam, _ = substochastic_system(5, 0.9, seed=2)
    result = bicgstab(lambda x: lam @ x, torch.zeros(5, dtype=torch.float64))
    assert torch.equal(result.x, torch.zeros(5, dtype=torch.float64))


def test_unconverged_solve_raises_with_the_residual():
    lam, b = substochastic_system(50, 0.999, seed=3)
    with pytest.raises(SolverError, match=r"did not reach tol=1e-14 in 2 iterations"):
        bicgstab(lambda x: lam @ x, b, tol=1e-14, max_iter=2)


def test_breakdown_of_a_sparse_right_hand_side_restarts_instead_of_failing():
    """A cyclic shift moves the support of b = e_0 away: r_hat . r = 0 after one step."""
    n, gamma = 6, 0.9
    shift = torch.roll(torch.eye(n, dtype=torch.float64), 1, dims=0)  # e_i -> e_{i+1}
    lam = torch.eye(n, dtype=torch.float64) - gamma * shift
    b = torch.zeros(n, dtype=torch.float64)
    b[0] = 1.0
    result = bicgstab(lambda x: lam @ x, b, tol=1e-12)
    torch.testing.assert_close(result.x, torch.linalg.solve(lam, b), rtol=1e-10, atol=1e-12)
