"""A time-varying linear-Gaussian controller given per step: u_t = −K_t ξ_t + k_t + S_t ε_t.

The common runtime form of the baselines (ProMP controller, LQT trackers): it plugs into the same
rollouts as the GAMP policies (TrajectoryGenerator), so every method is evaluated by one code path.
"""

from __future__ import annotations

import numpy as np
import torch

from .basis import phase_of_steps


class LinearGaussianController:
    """K (T, d_u, n), k (T, d_u), S (T, d_u, d_u) at the T steps of phase 0 … 1; between steps the
    nearest step's terms hold (zero-order hold)."""

    def __init__(self, gains, feedforward, noise_chol=None, name: str = ""):
        self.K = np.asarray(gains, float)
        self.k = np.asarray(feedforward, float)
        T, du, n = self.K.shape
        self.S = np.zeros((T, du, du)) if noise_chol is None else np.asarray(noise_chol, float)
        if self.k.shape != (T, du) or self.S.shape != (T, du, du):
            raise ValueError(f"feedforward/noise_chol: expected ({T}, {du}) and ({T}, {du}, {du}), "
                             f"got {self.k.shape} and {self.S.shape}")
        self.name = name

    @property
    def n_steps(self) -> int:
        return self.K.shape[0]

    @property
    def state_dim(self) -> int:
        return self.K.shape[2]

    @property
    def control_dim(self) -> int:
        return self.K.shape[1]

    def step_phase(self, n_steps: int) -> np.ndarray:
        return phase_of_steps(n_steps)

    def basis_matrix(self, phase) -> np.ndarray:
        """Phase features of this controller: the nearest step index of each phase."""
        phase = np.clip(np.asarray(phase, float), 0.0, 1.0)
        return np.rint(phase * (self.n_steps - 1)).astype(int)

    def linear_gaussian(self, phase=None, basis=None):
        index = self.basis_matrix(phase) if basis is None else basis
        t = lambda a: torch.as_tensor(a[index])
        return t(self.K), t(self.k), t(self.S)
