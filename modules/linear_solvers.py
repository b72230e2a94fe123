"""Iterative solvers for the non-symmetric linear systems of NOPG (``Lambda q = r``).

``Lambda = I - P`` with ``P`` strictly sub-stochastic is not symmetric, so plain conjugate
gradient does not apply; BiCGSTAB (van der Vorst, 1992) needs only products with ``Lambda``
(or its transpose), which the sparse backend computes by gather and scatter without forming
the matrix.
"""

from __future__ import annotations

import math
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
