"""Compiled rollout of a time-dependent linear-Gaussian policy through a perturbed point-mass
ensemble (two tanh hidden layers), with a hand-written adjoint: the nonlinear counterpart of
LinearGaussianRollout, ~10× faster than the per-step torch graph for Algorithm 2.

Layout (time, coordinate, sample), N = L·M samples ordered member-major (sample i runs
through member i // M), as in RolloutNoise.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from .native import tanh64
from .rollout import (_force_adjoint, _linear_step, _np, _policy_command, _policy_gradients, check_noise_shapes,
                      _state_adjoint)


@numba.njit(cache=True, fastmath=True)
def _ensemble_forward(K, k, S, A, B, mean, scale, W1, b1, W2, b2, W3, b3, sigma, inv_mass, xi0, eps, eta,
                      surface, Z, H1, H2, F):
    """ξ_0 = xi0; u_t = k_t − K_t ξ_t + S_t ε_t;
    ξ_{t+1} = A ξ_t + B diag(inv_mass_j) (u_t + g_j(ξ_t) + diag(σ_j) η_t),
    g_j(z) = W3ᵀ tanh(W2ᵀ tanh(W1ᵀ ẑ + b1) + b2) + b3, ẑ = (z − mean) / scale, z = ξ_t or
    [ξ_t, u_t] (W1's input width says which).
    surface = (h, k, d, on): with on > 0, the contact force max(0, k (h − z) − d ż) for z < h is
    added along the third axis (a table under a 3-D point mass).
    Z (T, n + d_u, N) = [ξ; u]; H1, H2 (T, h, N) keep the hidden activations and F (T, d_u, N)
    the total force before the mass scaling, for the adjoint."""
    T, du, N = eta.shape
    n = A.shape[0]
    L = W1.shape[0]
    M = N // L
    n_in, h1, h2 = W1.shape[1], W1.shape[2], W2.shape[2]  # n_in = n ([ξ]) or n + d_u ([ξ, u])
    xh = np.empty((n_in, M))
    applied = np.empty((du, N))
    Z[0, :n] = xi0
    for t in range(T):
        _policy_command(K, k, S, eps, Z, t, n)
        if t + 1 == T:
            break
        for m in range(L):
            lo = m * M
            for c in range(n_in):  # Z's rows are [ξ_t; u_t]: the MLP's input is its first n_in
                for i in range(M):
                    xh[c, i] = (Z[t, c, lo + i] - mean[c]) / scale[c]
            for h in range(h1):
                for i in range(M):
                    H1[t, h, lo + i] = b1[m, 0, h]
                for c in range(n_in):
                    w = W1[m, c, h]
                    for i in range(M):
                        H1[t, h, lo + i] += w * xh[c, i]
                for i in range(M):
                    H1[t, h, lo + i] = tanh64(H1[t, h, lo + i])
            for h in range(h2):
                for i in range(M):
                    H2[t, h, lo + i] = b2[m, 0, h]
                for g in range(h1):
                    w = W2[m, g, h]
                    for i in range(M):
                        H2[t, h, lo + i] += w * H1[t, g, lo + i]
                for i in range(M):
                    H2[t, h, lo + i] = tanh64(H2[t, h, lo + i])
            for a in range(du):
                for i in range(M):
                    applied[a, lo + i] = Z[t, n + a, lo + i] + b3[m, 0, a] + sigma[m, a] * eta[t, a, lo + i]
                for h in range(h2):
                    w = W3[m, h, a]
                    for i in range(M):
                        applied[a, lo + i] += w * H2[t, h, lo + i]
        if surface[3] > 0:
            for i in range(N):
                z, zdot = Z[t, 2, i], Z[t, 5, i]
                f = surface[1] * (surface[0] - z) - surface[2] * zdot
                if z < surface[0] and f > 0:
                    applied[2, i] += f
        for m in range(L):
            for a in range(du):
                c = inv_mass[m, a]
                for i in range(m * M, (m + 1) * M):
                    F[t, a, i] = applied[a, i]
                    applied[a, i] *= c
        _linear_step(A, B, Z, applied, t)


@numba.njit(cache=True, fastmath=True)
def _ensemble_backward(K, A, B, mean, scale, W1, W2, W3, inv_mass, Z, H1, H2, F, eps, eta, surface, gZ,
                       gK, gk, gS, gW1, gb1, gW2, gb2, gW3, gb3, gsigma, ginv_mass):
    """Adjoint of _ensemble_forward. With λ_t = dL/dξ_t, φ_t = diag(inv_mass_j) Bᵀ λ_{t+1} =
    dL/d(total force)
    and (d_ξ, d_u) = J_gᵀ φ_t, g's input gradient:
    μ_t = gU_t + φ_t + d_u,  λ_t = gX_t + Aᵀ λ_{t+1} − K_tᵀ μ_t + d_ξ (+ the contact's terms),
    and the policy's, the MLPs' and σ's gradients accumulated over samples (gradients arrays
    must come zeroed)."""
    T, du, n = K.shape
    N = Z.shape[2]
    L = W1.shape[0]
    M = N // L
    n_in, h1, h2 = W1.shape[1], W1.shape[2], W2.shape[2]
    lam = np.zeros((n, N))
    lam_next = np.zeros((n, N))
    phi = np.zeros((du, N))
    mu = np.empty((du, N))
    dz = np.zeros((n_in, N))  # J_gᵀ φ over g's input [ξ] or [ξ, u]
    d2 = np.empty((h2, M))
    d1 = np.empty((h1, M))
    xh = np.empty((n_in, M))
    for t in range(T - 1, -1, -1):
        last = t + 1 == T
        _force_adjoint(B, lam_next, phi, last)
        if not last:  # through the mass scaling: its gradient, then φ for the unscaled force
            for m in range(L):
                for a in range(du):
                    acc = 0.0
                    for i in range(m * M, (m + 1) * M):
                        acc += phi[a, i] * F[t, a, i]
                    ginv_mass[m, a] += acc
                    c = inv_mass[m, a]
                    for i in range(m * M, (m + 1) * M):
                        phi[a, i] *= c
        for c in range(n_in):
            for i in range(N):
                dz[c, i] = 0.0
        if not last:
            for m in range(L):
                lo = m * M
                # σ_m and the output layer.
                for a in range(du):
                    acc = 0.0
                    for i in range(M):
                        acc += phi[a, lo + i] * eta[t, a, lo + i]
                    gsigma[m, a] += acc
                    acc = 0.0
                    for i in range(M):
                        acc += phi[a, lo + i]
                    gb3[m, 0, a] += acc
                    for h in range(h2):
                        acc = 0.0
                        for i in range(M):
                            acc += H2[t, h, lo + i] * phi[a, lo + i]
                        gW3[m, h, a] += acc
                for h in range(h2):
                    for i in range(M):
                        d2[h, i] = 0.0
                    for a in range(du):
                        w = W3[m, h, a]
                        for i in range(M):
                            d2[h, i] += w * phi[a, lo + i]
                    acc = 0.0
                    for i in range(M):
                        v = H2[t, h, lo + i]
                        d2[h, i] *= 1.0 - v * v
                        acc += d2[h, i]
                    gb2[m, 0, h] += acc
                    for g in range(h1):
                        acc = 0.0
                        for i in range(M):
                            acc += H1[t, g, lo + i] * d2[h, i]
                        gW2[m, g, h] += acc
                for g in range(h1):
                    for i in range(M):
                        d1[g, i] = 0.0
                    for h in range(h2):
                        w = W2[m, g, h]
                        for i in range(M):
                            d1[g, i] += w * d2[h, i]
                    acc = 0.0
                    for i in range(M):
                        v = H1[t, g, lo + i]
                        d1[g, i] *= 1.0 - v * v
                        acc += d1[g, i]
                    gb1[m, 0, g] += acc
                for c in range(n_in):
                    for i in range(M):
                        xh[c, i] = (Z[t, c, lo + i] - mean[c]) / scale[c]
                    for g in range(h1):
                        acc = 0.0
                        w = W1[m, c, g] / scale[c]
                        for i in range(M):
                            acc += xh[c, i] * d1[g, i]
                            dz[c, lo + i] += w * d1[g, i]
                        gW1[m, c, g] += acc
        for a in range(du):
            for i in range(N):
                mu[a, i] = gZ[t, n + a, i] + phi[a, i]
            if n_in > n:
                for i in range(N):
                    mu[a, i] += dz[n + a, i]
        _policy_gradients(mu, Z, eps, t, gK, gk, gS)
        _state_adjoint(A, K, gZ, mu, lam_next, lam, t, last)
        for j in range(n):
            for i in range(N):
                lam[j, i] += dz[j, i]
        if not last and surface[3] > 0:  # the active contact's ∂f/∂z = −k, ∂f/∂ż = −d
            for i in range(N):
                z, zdot = Z[t, 2, i], Z[t, 5, i]
                f = surface[1] * (surface[0] - z) - surface[2] * zdot
                if z < surface[0] and f > 0:
                    lam[2, i] -= surface[1] * phi[2, i]
                    lam[5, i] -= surface[2] * phi[2, i]
        lam, lam_next = lam_next, lam


class EnsembleRollout(torch.autograd.Function):
    """Differentiable in K, k, S (the policy), W1, b1, W2, b2, W3, b3, σ and the inverse mass
    ratios (the ensemble); the initial states, noise, A, B and the input normalization are
    constants."""

    @staticmethod
    def forward(ctx, K, k, S, W1, b1, W2, b2, W3, b3, sigma, inv_mass, xi0, eps, eta, A, B, mean, scale,
                surface):
        arrays = [_np(x) for x in (K, k, S, A, B, mean, scale, W1, b1, W2, b2, W3, b3, sigma, inv_mass, xi0)]
        K_, k_, S_, A_, B_, mean_, scale_, W1_, b1_, W2_, b2_, W3_, b3_, sigma_, inv_mass_, xi0_ = arrays
        eps_, eta_ = _np(eps), _np(eta)
        T, du, N = eta_.shape
        n = A_.shape[0]
        Z = np.empty((T, n + du, N))
        H1 = np.zeros((T, W1_.shape[2], N))
        H2 = np.zeros((T, W2_.shape[2], N))
        F = np.zeros((T, du, N))
        _ensemble_forward(K_, k_, S_, A_, B_, mean_, scale_, W1_, b1_, W2_, b2_, W3_, b3_, sigma_, inv_mass_,
                          xi0_, eps_, eta_, surface, Z, H1, H2, F)
        ctx.arrays = (K_, A_, B_, mean_, scale_, W1_, W2_, W3_, inv_mass_, Z, H1, H2, F, eps_, eta_,
                      b1_, b2_, b3_, sigma_)
        ctx.surface = surface
        return torch.from_numpy(Z)

    @staticmethod
    def backward(ctx, grad_Z):
        K, A, B, mean, scale, W1, W2, W3, inv_mass, Z, H1, H2, F, eps, eta, b1, b2, b3, sigma = ctx.arrays
        T, du, n = K.shape
        gK, gk, gS = np.zeros_like(K), np.zeros((T, du)), np.zeros((T, du, eps.shape[1]))
        grads = [np.zeros_like(x) for x in (W1, b1, W2, b2, W3, b3, sigma, inv_mass)]
        _ensemble_backward(K, A, B, mean, scale, W1, W2, W3, inv_mass, Z, H1, H2, F, eps, eta, ctx.surface,
                           _np(grad_Z), gK, gk, gS, *grads)
        t = torch.from_numpy
        return (t(gK), t(gk), t(gS), *(t(g) for g in grads), None, None, None, None, None, None, None, None)


def rollout_ensemble(K, k, S, ensemble, xi0, eps, eta):
    """Trajectories (T, n + d_u, L·M) of u_t = −K_t ξ_t + k_t + S_t ε_t through the members of a
    PerturbedPointMassEnsemble with two hidden layers (perturbation of the state, or of the
    state and the command); xi0 (n, L·M), eps (T, d_ε, L·M) (d_ε = d_u + a trajectory latent's
    size, see RolloutNoise), eta (T, d_u, L·M)."""
    if len(ensemble.weights) != 3:
        raise ValueError("ensemble: the compiled rollout supports two hidden layers")
    check_noise_shapes(K, S, eps, eta)
    surface = np.zeros(4) if ensemble.surface is None else np.array([*ensemble.surface, 1.0])
    W1, W2, W3 = ensemble.weights
    b1, b2, b3 = ensemble.biases
    return EnsembleRollout.apply(K, k, S, W1, b1, W2, b2, W3, b3, ensemble.force_noise_std,
                                 ensemble.inverse_mass_ratio, torch.as_tensor(xi0, dtype=torch.float64), eps, eta,
                                 torch.as_tensor(ensemble.A), torch.as_tensor(ensemble.B),
                                 ensemble.input_mean, ensemble.input_scale, surface)
