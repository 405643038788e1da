"""Product of Gaussian policies over task spaces in closed form (paper, eqs. 3–4).

Each expert p scores a linearly transformed command: N(A_p u + b_p; μ_p, Σ_p). Their product is
Gaussian in u with
    Λ = Σ_p A_pᵀ Σ_p⁻¹ A_p (+ λ I),    μ = Λ⁻¹ Σ_p A_pᵀ Σ_p⁻¹ (μ_p − b_p),
computed with Cholesky factors and triangular solves (no explicit inverse). Control modes
(appendix A): velocity control ẏ_p = J_p ẋ (A_p = J_p, b_p = 0); acceleration control
ÿ_p = J_p ẍ + J̇_p ẋ (A_p = J_p, b_p = J̇_p ẋ).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class GaussianExpert:
    """One expert's opinion on A u + b: mean (..., d_p), Cholesky factor of Σ_p (..., d_p, d_p),
    and the map A (..., d_p, d_u), b (..., d_p) (b defaults to 0)."""

    mean: torch.Tensor
    chol: torch.Tensor
    A: torch.Tensor
    b: torch.Tensor | None = None


def product_of_experts(experts, prior_precision: float = 0.0):
    """(mean (..., d_u), Cholesky factor L of the product's precision Λ = L Lᵀ)."""
    precision, rhs = None, None
    for e in experts:
        target = e.mean if e.b is None else e.mean - e.b
        W = torch.linalg.solve_triangular(e.chol, e.A, upper=False)            # L_p⁻¹ A_p
        r = torch.linalg.solve_triangular(e.chol, target.unsqueeze(-1), upper=False)  # L_p⁻¹ (μ_p − b_p)
        term, vec = W.transpose(-1, -2) @ W, W.transpose(-1, -2) @ r
        precision = term if precision is None else precision + term
        rhs = vec if rhs is None else rhs + vec
    if precision is None:
        raise ValueError("experts: expected at least one expert")
    if prior_precision > 0:
        precision = precision + prior_precision * torch.eye(precision.shape[-1], dtype=precision.dtype)
    L = torch.linalg.cholesky(precision)
    mean = torch.cholesky_solve(rhs, L).squeeze(-1)
    return mean, L


def sample_product(mean, precision_chol, noise):
    """Reparametrized u = μ + L⁻ᵀ ε ~ N(μ, Λ⁻¹) for Λ = L Lᵀ and standard-normal ε (..., d_u)."""
    return mean + torch.linalg.solve_triangular(precision_chol.transpose(-1, -2), noise.unsqueeze(-1),
                                                upper=True).squeeze(-1)


def product_log_prob(u, mean, precision_chol):
    """log N(u; μ, Λ⁻¹) with Λ = L Lᵀ."""
    from ..gaussian import LOG_2PI
    z = (precision_chol.transpose(-1, -2) @ (u - mean).unsqueeze(-1)).squeeze(-1)
    return (-0.5 * (z ** 2).sum(-1) + torch.log(torch.diagonal(precision_chol, dim1=-2, dim2=-1)).sum(-1)
            - 0.5 * u.shape[-1] * LOG_2PI)
