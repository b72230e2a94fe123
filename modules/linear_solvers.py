"""Iterative solvers for the non-symmetric linear systems of NOPG (``Lambda q = r``).

``Lambda = I - P`` with ``P`` strictly sub-stochastic is not symmetric, so plain conjugate
gradient does not apply; BiCGSTAB (van der Vorst, 1992) needs only products with ``Lambda``
(or its transpose). :class:`CSRPattern` holds where the entries of a sparse ``P`` sit, so that
``P`` and ``P^T`` are rebuilt from new values alone at every policy update, and
:func:`solve_identity_minus` solves ``(I - P) x = b`` from the previous update's solution.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class SolveResult:
    """A solution ``x``, its relative residual ``||b - A x|| / ||b||`` and the iterations used."""

    x: torch.Tensor
    relative_residual: float
    iterations: int


class SolverError(RuntimeError):
    """The iterative solver did not reach its tolerance."""


def bicgstab(matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, *,
             x0: torch.Tensor | None = None, tol: float = 1e-10, max_iter: int = 1000,
             max_restarts: int = 20) -> SolveResult:
    """Solve ``A x = b`` for a non-singular, possibly non-symmetric ``A`` given as ``matvec``.

    ``b [n]``; ``x0`` is the warm start (zeros by default). Stops when the relative residual
    is below ``tol``. A breakdown (the shadow residual orthogonal to the residual) restarts the
    iteration with the current residual as the shadow, at most ``max_restarts`` times. Raises
    :class:`SolverError` after ``max_iter`` iterations or too many breakdowns, with the
    residual reached, rather than return an unconverged answer. The vectors are updated in
    place and the scalars are Python floats: for the small systems of the sparse backend the
    cost of an iteration is mostly the number of tensor operations.
    """
    b_norm = float(torch.linalg.vector_norm(b))
    if b_norm == 0:
        return SolveResult(torch.zeros_like(b), 0.0, 0)
    x = torch.zeros_like(b) if x0 is None else x0.clone()
    r = b - matvec(x)
    r_hat = r.clone()
    rho = alpha = omega = 1.0
    v, p = torch.zeros_like(b), torch.zeros_like(b)
    restarts = 0
    for iteration in range(max_iter + 1):
        residual = float(torch.linalg.vector_norm(r)) / b_norm
        if residual <= tol:
            return SolveResult(x, residual, iteration)
        if iteration == max_iter:
            break
        rho_next = float(torch.dot(r_hat, r))
        if rho_next == 0 or omega == 0 or not math.isfinite(rho_next):
            # Breakdown: the shadow residual became orthogonal to the residual (a sparse
            # right-hand side whose support the matrix moves away). Restart from here with
            # the current residual as the shadow, for which r_hat . r = ||r||^2 > 0.
            restarts += 1
            if restarts > max_restarts:
                raise SolverError(f"BiCGSTAB broke down {restarts} times, last at iteration "
                                  f"{iteration} (relative residual {residual:.3e})")
            r_hat = r.clone()
            rho = alpha = omega = 1.0
            v.zero_()
            p.zero_()
            rho_next = (residual * b_norm) ** 2  # r_hat . r
        beta = (rho_next / rho) * (alpha / omega)
        rho = rho_next
        p.sub_(v, alpha=omega).mul_(beta).add_(r)  # p = r + beta (p - omega v)
        v = matvec(p)
        r_hat_v = float(torch.dot(r_hat, v))
        if r_hat_v == 0 or not math.isfinite(r_hat_v):
            omega = 0.0  # a breakdown: the next iteration restarts
            continue
        alpha = rho / r_hat_v
        s = r.sub_(v, alpha=alpha)  # s = r - alpha v, in r's storage
        t = matvec(s)
        t_norm_sq = float(torch.dot(t, t))
        omega = float(torch.dot(t, s)) / t_norm_sq if t_norm_sq > 0 else 0.0
        x.add_(p, alpha=alpha).add_(s, alpha=omega)
        r = s.sub_(t, alpha=omega)  # r = s - omega t
    raise SolverError(f"BiCGSTAB did not reach tol={tol:g} in {max_iter} iterations "
                      f"(relative residual {residual:.3e}); raise max_iter or check that the "
                      "system is well conditioned (gamma close to 1 slows convergence)")


def scaled_warm_start(matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor,
                      x_previous: torch.Tensor) -> torch.Tensor | None:
    """The multiple ``c x_previous`` closest to solving ``A x = b`` in the least-squares sense
    (``None`` if ``A x_previous = 0``): its residual is never above that of zero, which the
    unscaled previous solution can exceed after a large change of ``A`` or ``b``."""
    a_x = matvec(x_previous)
    a_x_sq = torch.dot(a_x, a_x)
    return x_previous * (torch.dot(a_x, b) / a_x_sq) if a_x_sq > 0 else None


def solve_identity_minus(matrix: torch.Tensor, b: torch.Tensor, *,
                         x_previous: torch.Tensor | None = None, tol: float = 1e-10,
                         max_iter: int = 1000) -> SolveResult:
    """``(I - M) x = b`` by BiCGSTAB for ``M [n, n]`` (dense or CSR), warm-started from the
    :func:`scaled_warm_start` of ``x_previous`` when given."""
    def matvec(x: torch.Tensor) -> torch.Tensor:
        return torch.addmv(x, matrix, x, alpha=-1)  # x - M x

    x0 = None if x_previous is None else scaled_warm_start(matvec, b, x_previous)
    return bicgstab(matvec, b, x0=x0, tol=tol, max_iter=max_iter)


@dataclass(frozen=True)
class CSRPattern:
    """Where the entries of a square matrix M and of M^T sit, as CSR indices.

    Built from the entries' rows (ascending) and columns; ``order`` lists M's entries in the
    row-major order of M^T, so both CSR matrices are rebuilt from M's values alone. Indices are
    int32: torch's CSR product converts int64 ones on every call.
    """

    size: int
    crow: torch.Tensor  # [size + 1] int32
    columns: torch.Tensor  # [e] int32
    crow_t: torch.Tensor  # [size + 1] int32
    columns_t: torch.Tensor  # [e] int32: the row of each entry, in the order of M^T
    order: torch.Tensor  # [e]

    @classmethod
    def from_entries(cls, rows: torch.Tensor, columns: torch.Tensor, size: int) -> CSRPattern:
        """From the row ``[e]`` (ascending) and column ``[e]`` of each entry of a
        ``[size, size]`` matrix."""
        if rows.shape != columns.shape or rows.ndim != 1:
            raise ValueError(f"rows and columns must be [e] of the same length, got "
                             f"{tuple(rows.shape)} and {tuple(columns.shape)}")
        if rows.numel() and bool((rows[1:] < rows[:-1]).any()):
            raise ValueError("the entries' rows must be in ascending order")
        order = torch.argsort(columns, stable=True)  # [e]
        return cls(size=size, crow=_crow(rows, size), columns=columns.to(torch.int32),
                   crow_t=_crow(columns, size), columns_t=rows[order].to(torch.int32),
                   order=order)

    def matrices(self, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """M and M^T (CSR) for M with entries ``values [e]`` (in the given order)."""
        shape = (self.size, self.size)
        with warnings.catch_warnings():  # torch calls its CSR support "beta", once per process
            warnings.simplefilter("ignore", UserWarning)
            return (torch.sparse_csr_tensor(self.crow, self.columns, values, shape,
                                            check_invariants=False),
                    torch.sparse_csr_tensor(self.crow_t, self.columns_t, values[self.order],
                                            shape, check_invariants=False))


def _crow(rows: torch.Tensor, size: int) -> torch.Tensor:
    """CSR row pointers ``[size + 1]`` (int32) from the row of each entry."""
    counts = torch.bincount(rows, minlength=size)  # [size]
    return torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)]).to(torch.int32)
