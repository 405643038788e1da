"""Finite-horizon linear quadratic tracking (backward Riccati recursion)."""

from __future__ import annotations

import numpy as np
import scipy.linalg


def linear_quadratic_tracker(A, B, targets, precisions, control_cost):
    """Feedback u_t = −K_t ξ_t + k_t minimizing
        Σ_t (ξ_t − r_t)ᵀ Q_t (ξ_t − r_t) + Σ_{t<T−1} u_tᵀ R u_t,  ξ_{t+1} = A ξ_t + B u_t.

    targets r (T, n), precisions Q (T, n, n) (e.g. the inverse covariances of a GMR or HMM
    reference), control_cost R (d_u, d_u) or a scalar. Returns K (T, d_u, n), k (T, d_u); the last
    step's command (no successor state) is zero.
    Recursion on the value V_t(ξ) = ξᵀ P_t ξ − 2 ξᵀ p_t + const:
        P_{T−1} = Q_{T−1}, p_{T−1} = Q_{T−1} r_{T−1};
        K_t = (R + BᵀP_{t+1}B)⁻¹ BᵀP_{t+1}A,  k_t = (R + BᵀP_{t+1}B)⁻¹ Bᵀ p_{t+1},
        P_t = Q_t + AᵀP_{t+1}(A − B K_t),     p_t = Q_t r_t + (A − B K_t)ᵀ p_{t+1}.
    """
    A, B = np.asarray(A, float), np.asarray(B, float)
    r, Q = np.asarray(targets, float), np.asarray(precisions, float)
    T, n = r.shape
    du = B.shape[1]
    R = np.asarray(control_cost, float) * (np.eye(du) if np.ndim(control_cost) == 0 else 1.0)
    K, k = np.zeros((T, du, n)), np.zeros((T, du))
    P, p = Q[-1].copy(), Q[-1] @ r[-1]
    for t in range(T - 2, -1, -1):
        H = R + B.T @ P @ B
        factor = scipy.linalg.cho_factor(H)
        K[t] = scipy.linalg.cho_solve(factor, B.T @ P @ A)
        k[t] = scipy.linalg.cho_solve(factor, B.T @ p)
        A_cl = A - B @ K[t]
        P = Q[t] + A.T @ P @ A_cl
        P = 0.5 * (P + P.T)
        p = Q[t] @ r[t] + A_cl.T @ p
    return K, k
