"""Distribution-matching metrics between demonstrations and generated samples.

Convention (used for every method and table in this package):
  - both sets are trajectories of the state ξ_t = [x_t, ẋ_t], shape (n, T, d_ξ);
  - MSE: squared difference of the two sample means, averaged over time steps and the d_ξ
    coordinates (positions and velocities);
  - BD: at each time step, the Bhattacharyya distance between Gaussian approximations
    N(mean, cov + reg·I) of the two sets on ξ_t (full biased covariances), averaged over time.
    reg = 1e-4 by default, in squared state units (a 1 cm / 1 cm·s⁻¹ floor at the letters'
    scale): it keeps covariances from 13–20 samples well conditioned and stops near-deterministic
    phases (all demos start at almost the same point) from dominating the average.
"""

from __future__ import annotations

import numpy as np

from ..discriminators import TimeGaussian
from ..gaussian import bhattacharyya

DEFAULT_BD_REG = 1e-4


def _check_pair(reference, samples):
    reference, samples = np.asarray(reference, float), np.asarray(samples, float)
    for label, arr in (("reference", reference), ("samples", samples)):
        if arr.ndim != 3:
            raise ValueError(f"{label}: expected shape (n, n_steps, dim), got {arr.shape}")
    if reference.shape[1:] != samples.shape[1:]:
        raise ValueError(f"samples: expected (n, {reference.shape[1]}, {reference.shape[2]}) like "
                         f"the reference, got {samples.shape}")
    return reference, samples


def mse_of_means(reference, samples) -> float:
    """Mean over time and dimensions of (mean_ref,t − mean_samples,t)²."""
    reference, samples = _check_pair(reference, samples)
    return float(((reference.mean(0) - samples.mean(0)) ** 2).mean())


def gaussian_per_step(x, reg: float = DEFAULT_BD_REG):
    """Per-time-step mean (T, d) and regularized biased covariance (T, d, d) of x (n, T, d)."""
    model = TimeGaussian.fit(np.asarray(x, float), reg=reg)
    return model.mean, model.cov


def bhattacharyya_per_step(reference, samples, reg: float = DEFAULT_BD_REG) -> np.ndarray:
    reference, samples = _check_pair(reference, samples)
    return bhattacharyya(*gaussian_per_step(reference, reg), *gaussian_per_step(samples, reg))


def bhattacharyya_distance(reference, samples, reg: float = DEFAULT_BD_REG) -> float:
    """Time-averaged per-step Bhattacharyya distance (see the module's convention)."""
    return float(bhattacharyya_per_step(reference, samples, reg).mean())


def distribution_metrics(reference, samples, reg: float = DEFAULT_BD_REG) -> dict:
    return {"mse": mse_of_means(reference, samples), "bd": bhattacharyya_distance(reference, samples, reg)}
