"""Product of Gaussian policies over task spaces in closed form (paper, eqs. 3–4).

Each expert p scores a linearly transformed command: N(A_p u + b_p; μ_p, Σ_p). Their product is
Gaussian in u with
    Λ = Σ_p A_pᵀ Σ_p⁻¹ A_p (+ λ I),    μ = Λ⁻¹ Σ_p A_pᵀ Σ_p⁻¹ (μ_p − b_p),
computed with Cholesky factors and triangular solves (no explicit inverse). Control modes
(appendix A), `control_map`: velocity control ẏ_p = J_p ẋ (A_p = J_p, b_p = 0); acceleration
control ÿ_p = J_p ẍ + J̇_p ẋ (A_p = J_p, b_p = J̇_p ẋ); force control, where the command is the
generalized force τ of a system M(x) ẍ + h(x, ẋ) = τ, so ẍ = M⁻¹ (τ − h) and the experts' task-space
accelerations are ÿ_p = J_p M⁻¹ τ + J̇_p ẋ − J_p M⁻¹ h (A_p = J_p M⁻¹, b_p = J̇_p ẋ − J_p M⁻¹ h).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class GaussianExpert:
    """One expert's opinion on A u + b: mean (..., d_p), Cholesky factor of Σ_p (..., d_p, d_p),
    and the map A (..., d_p, d_u), b (..., d_p) (b defaults to 0). Instead of chol, an expert
    may give precision_factor R_p, any square root of its precision (R_pᵀ R_p = Σ_p⁻¹), which
    spares the product a triangular solve."""

    mean: torch.Tensor
    chol: torch.Tensor | None
    A: torch.Tensor
    b: torch.Tensor | None = None
    precision_factor: torch.Tensor | None = None


CONTROL_MODES = ("velocity", "acceleration", "force")


def control_map(mode: str, jacobian, jacobian_dot_velocity=None, mass_matrix=None, bias=None):
    """(A_p, b_p) that map the command u to what expert p scores, for one control mode.

    jacobian J (..., d_p, d); jacobian_dot_velocity J̇ẋ (..., d_p) (acceleration and force
    control; None: a linear map, J̇ = 0); mass_matrix M (..., d, d) and bias h (..., d) (force
    control; h None: no bias force). M enters through its Cholesky factor (no inverse).
    """
    if mode not in CONTROL_MODES:
        raise ValueError(f"mode: expected one of {CONTROL_MODES}, got {mode!r}")
    J = torch.as_tensor(jacobian, dtype=torch.float64)
    if mode == "velocity":
        return J, None
    b = None if jacobian_dot_velocity is None else torch.as_tensor(jacobian_dot_velocity, dtype=torch.float64)
    if mode == "acceleration":
        return J, b
    if mass_matrix is None:
        raise ValueError("mass_matrix: force control needs the system's mass matrix M (..., d, d)")
    M = torch.as_tensor(mass_matrix, dtype=torch.float64)
    if M.shape[-1] != J.shape[-1] or M.shape[-2] != J.shape[-1]:
        raise ValueError(f"mass_matrix: expected (..., {J.shape[-1]}, {J.shape[-1]}), got {tuple(M.shape)}")
    chol = torch.linalg.cholesky(M)
    # J M⁻¹ = (M⁻¹ Jᵀ)ᵀ since M is symmetric.
    A = torch.cholesky_solve(J.transpose(-1, -2), chol).transpose(-1, -2)
    if bias is not None:
        h = (A @ torch.as_tensor(bias, dtype=torch.float64).unsqueeze(-1)).squeeze(-1)
        b = -h if b is None else b - h
    return A, b


def product_of_experts(experts, prior_precision: float = 0.0):
    """(mean (..., d_u), Cholesky factor L of the product's precision Λ = L Lᵀ)."""
    precision, rhs = None, None
    for e in experts:
        target = e.mean if e.b is None else e.mean - e.b
        A = e.A.expand(target.shape[:-1] + e.A.shape[-2:])
        # One triangular solve and one product per expert: L_p⁻¹ [A_p, μ_p − b_p], then
        # [A_pᵀ Σ_p⁻¹ A_p, A_pᵀ Σ_p⁻¹ (μ_p − b_p)].
        stacked = torch.cat([A, target.unsqueeze(-1)], -1)
        if e.precision_factor is not None:
            W = e.precision_factor @ stacked
        elif e.chol is not None:
            W = torch.linalg.solve_triangular(e.chol, stacked, upper=False)
        else:
            raise ValueError("experts: each expert needs chol or precision_factor")
        terms = W[..., :-1].transpose(-1, -2) @ W
        precision = terms[..., :-1] if precision is None else precision + terms[..., :-1]
        rhs = terms[..., -1:] if rhs is None else rhs + terms[..., -1:]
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
