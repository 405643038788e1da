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

    def snapshot(self, period: float, duration: float):
        """Numpy table at the update times j · period over a movement of `duration` seconds
        (its steps spread over phase 0 … 1)."""
        if duration is None:
            raise ValueError("duration: give the movement's duration for this controller")
        times = LinearGaussianSnapshot.update_times(period, duration)
        K, k, S = self.linear_gaussian(np.clip(times / duration, 0.0, 1.0))
        return LinearGaussianSnapshot(K.numpy(), k.numpy(), S.numpy(), period)


class LinearGaussianSnapshot:
    """Numpy table of a time-dependent linear-Gaussian policy u = −K(t) ξ + k(t) + S(t) ε at the
    update times t_j = j · period (one table lookup per step), for Drake systems. S (·, d_u, d_ε):
    d_ε = d_u + latent_dim, ε = [per-step noise; a per-trajectory latent] (see TimeFeedbackPolicy)."""

    def __init__(self, K, k, S, period: float):
        self.K, self.k, self.S = (np.ascontiguousarray(np.asarray(x, float)) for x in (K, k, S))
        self.period = float(period)
        self.state_dim, self.control_dim = self.K.shape[2], self.K.shape[1]
        n, du = self.K.shape[:2]
        if self.k.shape != (n, du) or self.S.ndim != 3 or self.S.shape[:2] != (n, du) or self.S.shape[2] < du:
            raise ValueError(f"k/S: expected ({n}, {du}) and ({n}, {du}, ≥ {du}) beside K {self.K.shape}, "
                             f"got {self.k.shape} and {self.S.shape}")
        self.latent_dim = self.S.shape[2] - du

    @staticmethod
    def update_times(period: float, duration: float) -> np.ndarray:
        if not (np.isfinite(period) and period > 0):
            raise ValueError(f"period: expected > 0 seconds, got {period}")
        return np.arange(int(round(duration / period)) + 1) * period

    def index(self, time: float) -> int:
        return min(max(int(time / self.period + 1e-9), 0), len(self.k) - 1)

    def __call__(self, time: float, state, noise) -> np.ndarray:
        j = self.index(time)
        return self.k[j] - self.K[j] @ state + self.S[j] @ noise
