"""Batched torch double integrator and the Gaussian initial-state distribution p(ξ1)."""

from __future__ import annotations

import numpy as np
import torch


class PositionVelocityDimensions:
    """state_dim and control_dim of a model or policy over ξ = [x, ẋ] ∈ R^(2·dim) with a command
    in R^dim, from its `dim`."""

    @property
    def state_dim(self) -> int:
        return 2 * self.dim

    @property
    def control_dim(self) -> int:
        return self.dim


class DoubleIntegrator(PositionVelocityDimensions):
    """A point mass in `dim` dimensions, state ξ = [x, ẋ], command u = force.

    Discretized exactly under a zero-order hold over dt:
        ξ_{t+1} = A ξ_t + B (u_t + ε_t),  A = [[I, dt I], [0, I]],  B = [[dt²/(2m) I], [dt/m I]],
    with ε_t ~ N(0, σ_f² I) the force noise of θ_f.
    """

    def __init__(self, dim: int, dt: float, mass: float = 1.0):
        if dim < 1:
            raise ValueError(f"dim: expected ≥ 1, got {dim}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a finite number > 0, got {dt}")
        if not (np.isfinite(mass) and mass > 0):
            raise ValueError(f"mass: expected a finite number > 0, got {mass}")
        self.dim, self.dt, self.mass = int(dim), float(dt), float(mass)
        eye = np.eye(self.dim)
        self.A = np.block([[eye, dt * eye], [np.zeros_like(eye), eye]])
        self.B = np.vstack([dt ** 2 / (2 * mass) * eye, dt / mass * eye])

    def step(self, state, force):
        """One step for any batch shape (numpy or torch): state (..., 2d), force (..., d)."""
        if isinstance(state, torch.Tensor):
            A = torch.as_tensor(self.A, dtype=state.dtype)
            B = torch.as_tensor(self.B, dtype=state.dtype)
            return state @ A.T + force @ B.T
        return np.asarray(state) @ self.A.T + np.asarray(force) @ self.B.T

    def to_dict(self) -> dict:
        return {"dim": self.dim, "dt": self.dt, "mass": self.mass}


class SimpleIntegrator:
    """A point commanded in velocity in `dim` dimensions (paper, eqs. 13–14): state x, command
    u = ẋ, x_{t+1} = x_t + dt (u_t + ε_t), with ε_t ~ N(0, σ_f² I) a velocity perturbation."""

    def __init__(self, dim: int, dt: float):
        if dim < 1:
            raise ValueError(f"dim: expected ≥ 1, got {dim}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a finite number > 0, got {dt}")
        self.dim, self.dt = int(dim), float(dt)
        self.A = np.eye(self.dim)
        self.B = dt * np.eye(self.dim)

    @property
    def state_dim(self) -> int:
        return self.dim

    @property
    def control_dim(self) -> int:
        return self.dim

    def step(self, state, velocity):
        """One step for any batch shape (numpy or torch): state (..., d), velocity (..., d)."""
        return state + self.dt * velocity

    def to_dict(self) -> dict:
        return {"dim": self.dim, "dt": self.dt}


class GaussianInitialState:
    """p(ξ1) = N(mean, cov), fitted on the demonstrations' first states.

    θ_f's init_position_noise_std σ_0 adds σ_0² I to the position block (the first `n_position`
    coordinates) of the covariance.
    """

    def __init__(self, mean, cov, n_position: int | None = None):
        self.mean = np.asarray(mean, float)
        self.cov = np.asarray(cov, float)
        n = self.mean.shape[0]
        if self.cov.shape != (n, n):
            raise ValueError(f"cov: expected shape ({n}, {n}), got {self.cov.shape}")
        self.n_position = n // 2 if n_position is None else int(n_position)

    @classmethod
    def fit(cls, demos, reg: float = 1e-8) -> "GaussianInitialState":
        first = demos.state[:, 0]
        cov = np.cov(first, rowvar=False, bias=True).reshape(first.shape[1], first.shape[1])
        return cls(first.mean(0), cov + reg * np.eye(first.shape[1]))

    def cholesky(self, init_position_noise_std) -> np.ndarray:
        """(L, n, n) Cholesky factors of the covariance for each θ_f's extra position noise."""
        sig = np.atleast_1d(np.asarray(init_position_noise_std, float))
        cov = np.repeat(self.cov[None], len(sig), axis=0)
        idx = np.arange(self.n_position)
        cov[:, idx, idx] += sig[:, None] ** 2
        return np.linalg.cholesky(cov)

    def sample(self, noise, init_position_noise_std) -> np.ndarray | torch.Tensor:
        """ξ1 = mean + chol · z for standard-normal z of shape (L, M, n)."""
        chol = self.cholesky(init_position_noise_std)
        if isinstance(noise, torch.Tensor):
            chol_t = torch.as_tensor(chol, dtype=noise.dtype)
            return torch.as_tensor(self.mean, dtype=noise.dtype) + torch.einsum("lij,lmj->lmi", chol_t, noise)
        return self.mean + np.einsum("lij,lmj->lmi", chol, noise)

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "cov": self.cov.tolist(), "n_position": self.n_position}

    @classmethod
    def from_dict(cls, data) -> "GaussianInitialState":
        return cls(data["mean"], data["cov"], data["n_position"])
