"""Gaussian primitives shared across the package (one implementation of each)."""

from __future__ import annotations

import math

import numpy as np
import torch

LOG_2PI = math.log(2.0 * math.pi)


def cholesky_log_prob(x, mean, chol):
    """log N(x; mean, S Sᵀ) for lower-triangular S (torch).

    x, mean: (*E, *C, d); chol: (*C, d, d), its batch shape C a suffix of x's (e.g. one factor per
    time step, C = (T,), shared by E samples; or one per point, E = ()). The E samples are
    gathered into the right-hand side of one triangular solve per factor, so chol is never
    expanded."""
    diff = x - mean
    d = diff.shape[-1]
    C = chol.shape[:-2]
    E = diff.shape[:diff.ndim - 1 - len(C)]
    n = int(torch.tensor(E).prod()) if E else 1
    rhs = diff.reshape((n,) + C + (d,)).movedim(0, -1)  # (*C, d, n)
    z = torch.linalg.solve_triangular(chol, rhs, upper=False)
    quad = (z ** 2).sum(-2).movedim(-1, 0).reshape(E + C)
    half_logdet = torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * quad - half_logdet - 0.5 * d * LOG_2PI


def bhattacharyya(mean1, cov1, mean2, cov2) -> np.ndarray:
    """Bhattacharyya distance between N(mean1, cov1) and N(mean2, cov2), batched over leading axes
    (numpy): D_B = ⅛ Δμᵀ Σ⁻¹ Δμ + ½ ln(|Σ| / √(|Σ1||Σ2|)), Σ = (Σ1 + Σ2)/2."""
    mean1, cov1, mean2, cov2 = (np.asarray(a, float) for a in (mean1, cov1, mean2, cov2))
    cov = 0.5 * (cov1 + cov2)
    chol = np.linalg.cholesky(cov)
    # A triangular solve with the Cholesky factor rather than an explicit inverse.
    y = np.linalg.solve(chol, (mean1 - mean2)[..., None])[..., 0]
    logdet = lambda c: 2.0 * np.log(np.diagonal(np.linalg.cholesky(c), axis1=-2, axis2=-1)).sum(-1)
    return 0.125 * (y ** 2).sum(-1) + 0.5 * (logdet(cov) - 0.5 * (logdet(cov1) + logdet(cov2)))
