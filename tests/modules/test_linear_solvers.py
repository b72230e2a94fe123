import pytest
import torch

from modules.linear_solvers import (
    CSRPattern,
    SolverError,
    bicgstab,
    scaled_warm_start,
    solve_identity_minus,
)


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


def test_scaled_warm_start_is_never_worse_than_zero():
    lam, b = substochastic_system(30, 0.9, seed=21)
    far = 50 * torch.randn(30, generator=torch.Generator().manual_seed(22), dtype=torch.float64)
    x0 = scaled_warm_start(lambda x: lam @ x, b, far)  # a poor previous solution, rescaled
    assert x0 is not None
    assert torch.linalg.vector_norm(b - lam @ x0) <= torch.linalg.vector_norm(b)
    assert torch.linalg.vector_norm(b - lam @ far) > torch.linalg.vector_norm(b)
    exact = torch.linalg.solve(lam, b)
    torch.testing.assert_close(scaled_warm_start(lambda x: lam @ x, b, exact), exact)
    assert scaled_warm_start(lambda x: lam @ x, b, torch.zeros(30, dtype=torch.float64)) is None


def test_csr_pattern_rebuilds_the_matrix_and_its_transpose_from_values():
    # M [4, 4] with entries (0,1)=1, (0,3)=2, (2,0)=3, (2,1)=4, (3,3)=5 (row 1 empty)
    rows = torch.tensor([0, 0, 2, 2, 3])
    columns = torch.tensor([1, 3, 0, 1, 3])
    values = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    dense = torch.zeros(4, 4, dtype=torch.float64)
    dense[rows, columns] = values
    pattern = CSRPattern.from_entries(rows, columns, 4)
    matrix, transposed = pattern.matrices(values)
    assert torch.equal(matrix.to_dense(), dense)
    assert torch.equal(transposed.to_dense(), dense.T)
    again, again_t = pattern.matrices(2 * values)  # new values, same structure
    assert torch.equal(again.to_dense(), 2 * dense)
    assert torch.equal(again_t.to_dense(), 2 * dense.T)


def test_csr_pattern_refuses_unsorted_rows_and_mismatched_entries():
    with pytest.raises(ValueError, match="ascending"):
        CSRPattern.from_entries(torch.tensor([1, 0]), torch.tensor([0, 1]), 2)
    with pytest.raises(ValueError, match="same length"):
        CSRPattern.from_entries(torch.tensor([0, 1]), torch.tensor([0]), 2)


@pytest.mark.parametrize("layout", ["dense", "csr"])
def test_solve_identity_minus_solves_with_and_without_a_warm_start(layout):
    lam, b = substochastic_system(25, 0.9, seed=5)
    p = torch.eye(25, dtype=torch.float64) - lam
    matrix = p if layout == "dense" else p.to_sparse_csr()
    exact = torch.linalg.solve(lam, b)
    cold = solve_identity_minus(matrix, b, tol=1e-12)
    torch.testing.assert_close(cold.x, exact, rtol=1e-9, atol=1e-9)
    assert cold.iterations > 0
    assert solve_identity_minus(matrix, b, x_previous=exact, tol=1e-10).iterations == 0
    halved = solve_identity_minus(matrix, b, x_previous=exact / 2, tol=1e-10)  # rescaled to exact
    assert halved.iterations == 0
