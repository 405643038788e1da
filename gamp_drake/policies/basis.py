"""Normalized Gaussian basis functions of phase (the one implementation: policies and ProMPs)."""

from __future__ import annotations

import numpy as np
import torch


class NormalizedGaussianBasis:
    """φ_i(s) = exp(−(s − c_i)² / (2 h²)) / Σ_j exp(−(s − c_j)² / (2 h²)) over phase s ∈ [0, 1].

    Centres c_i are evenly spaced on [−margin, 1 + margin]; h = width_factor × spacing, so that
    neighbouring functions overlap smoothly and a linear combination can follow the
    demonstrations' curvature.
    """

    def __init__(self, n_basis: int, width_factor: float = 1.0, margin: float = 0.0,
                 width: float | None = None):
        if n_basis < 1:
            raise ValueError(f"n_basis: expected ≥ 1, got {n_basis}")
        if not width_factor > 0:
            raise ValueError(f"width_factor: expected > 0, got {width_factor}")
        self.n_basis = int(n_basis)
        self.width_factor = float(width_factor)
        self.margin = float(margin)
        self.centers = np.linspace(-margin, 1.0 + margin, n_basis)
        spacing = (1.0 + 2 * margin) / max(n_basis - 1, 1)
        self.width = width_factor * spacing if width is None else float(width)

    def __call__(self, phase) -> np.ndarray:
        """(len(phase), n_basis) activations, rows summing to 1."""
        s = np.atleast_1d(np.asarray(phase, float))[:, None]
        logits = -0.5 * ((s - self.centers[None]) / self.width) ** 2
        logits -= logits.max(axis=1, keepdims=True)
        w = np.exp(logits)
        return w / w.sum(axis=1, keepdims=True)

    def derivative(self, phase) -> np.ndarray:
        """dφ_i/ds (len(phase), n_basis): φ_i (g_i'/g_i − Σ_j φ_j g_j'/g_j), g_i'/g_i = −(s − c_i)/h²."""
        s = np.atleast_1d(np.asarray(phase, float))[:, None]
        phi = self(phase)
        dlog = -(s - self.centers[None]) / self.width ** 2
        return phi * (dlog - (phi * dlog).sum(axis=1, keepdims=True))

    def torch(self, phase, dtype=torch.float64) -> torch.Tensor:
        return torch.as_tensor(self(phase), dtype=dtype)

    def fit(self, phase, values, reg: float = 1e-8) -> np.ndarray:
        """Least-squares weights W (n_basis, k) with Φ W ≈ values (len(phase), k), ridge `reg`."""
        Phi = self(phase)
        gram = Phi.T @ Phi + reg * np.eye(self.n_basis)
        return np.linalg.solve(gram, Phi.T @ np.asarray(values, float).reshape(len(Phi), -1))

    def to_dict(self) -> dict:
        return {"n_basis": self.n_basis, "width_factor": self.width_factor, "margin": self.margin,
                "width": self.width}


def phase_of_steps(n_steps: int) -> np.ndarray:
    """Phase of the n_steps time indices of a demonstration: 0 … 1."""
    return np.linspace(0.0, 1.0, n_steps)
