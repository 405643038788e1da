"""Trajectory metrics of time-independent policies: MAE to the closest demonstration, divergence
and the spread of final states."""

from __future__ import annotations

import numpy as np


def mae_to_closest(positions, references) -> tuple[np.ndarray, np.ndarray]:
    """Mean absolute error (over time steps and coordinates) of each rollout (n, T, d) to its
    closest reference trajectory (m, T, d); returns (mae (n,), index of the closest (n,))."""
    x, ref = np.asarray(positions, float), np.asarray(references, float)
    if x.ndim != 3 or ref.ndim != 3 or x.shape[1:] != ref.shape[1:]:
        raise ValueError(f"positions, references: expected (n, T, d) and (m, T, d), got {x.shape} and {ref.shape}")
    err = np.abs(x[:, None] - ref[None]).mean((2, 3))  # (n, m)
    best = err.argmin(1)
    return err[np.arange(len(x)), best], best


def diverged(positions, references, margin: float = 1.0) -> np.ndarray:
    """Rollouts (n, T, d) that leave the references' bounding box enlarged by `margin` times its
    extent on every side (or become non-finite), as a boolean (n,)."""
    x, ref = np.asarray(positions, float), np.asarray(references, float)
    lo, hi = ref.min((0, 1)), ref.max((0, 1))
    pad = margin * (hi - lo)
    inside = (x >= lo - pad) & (x <= hi + pad)
    return ~(np.isfinite(x).all((1, 2)) & inside.all((1, 2)))
