"""Batched reparametrized rollouts of a linear-Gaussian policy through linear dynamics.

The closed loop of a time-dependent feedback policy u_t = −K_t ξ_t + k_t + S_t ε_t on linear
dynamics ξ_{t+1} = A ξ_t + B (u_t + σ_f η_t) is linear in the state and in the noise,

    ξ_{t+1} = (A − B K_t) ξ_t + B (k_t + S_t ε_t + σ_f η_t),

with the same K_t, k_t, S_t for every sample. It runs as one autograd Function: a compiled
forward loop and a hand-written adjoint loop that returns the gradients of K_t, k_t, S_t
directly (the loss reaches the policy through these T small terms only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch


# Kernels use the (time, coordinate, sample) layout: the innermost loops run over the N
# independent samples, so they vectorize instead of waiting on one accumulator.

@numba.njit(cache=True)
def _policy_command(K, k, S, eps, Z, t, n):
    """Z[t, n:] = k_t − K_t Z[t, :n] + S_t ε_t: the linear-Gaussian command at step t, written
    into Z (indexed in place: slices would lose the contiguous layout that lets the sample loops
    vectorize). S_t (d_u, d_ε) may have more noise columns than commands (a per-trajectory latent
    beside the per-step noise). Shared by the linear and the ensemble rollouts."""
    du, de, N = K.shape[1], eps.shape[1], eps.shape[2]
    for a in range(du):
        for i in range(N):
            Z[t, n + a, i] = k[t, a]
        for j in range(n):
            c = K[t, a, j]
            for i in range(N):
                Z[t, n + a, i] -= c * Z[t, j, i]
        for j in range(de):
            c = S[t, a, j]
            if c != 0.0:
                for i in range(N):
                    Z[t, n + a, i] += c * eps[t, j, i]


@numba.njit(cache=True)
def _linear_step(A, B, Z, applied, t):
    """Z[t + 1, :n] = A Z[t, :n] + B applied (the ZOH step of the point mass)."""
    n, du = B.shape
    N = applied.shape[1]
    for j in range(n):
        for i in range(N):
            Z[t + 1, j, i] = 0.0
        for m in range(n):
            c = A[j, m]
            if c != 0.0:
                for i in range(N):
                    Z[t + 1, j, i] += c * Z[t, m, i]
        for a in range(du):
            c = B[j, a]
            if c != 0.0:
                for i in range(N):
                    Z[t + 1, j, i] += c * applied[a, i]


@numba.njit(cache=True)
def _rollout_forward(K, k, S, A, B, xi0, eps, eta, sigma_f, Z):
    """X[0] = ξ0; U[t] = k_t − K_t X[t] + S_t ε_t; X[t+1] = A X[t] + B (U[t] + σ_f η_t).
    Z (T, n + d_u, N) holds [X; U]; eps (T, d_ε, N), eta (T, d_u, N), sigma_f (N,)."""
    T, du, N = eta.shape
    n = A.shape[0]
    applied = np.empty((du, N))
    Z[0, :n] = xi0
    for t in range(T):
        _policy_command(K, k, S, eps, Z, t, n)
        if t + 1 < T:
            for a in range(du):
                for i in range(N):
                    applied[a, i] = Z[t, n + a, i] + sigma_f[i] * eta[t, a, i]
            _linear_step(A, B, Z, applied, t)


@numba.njit(cache=True, fastmath=True)
def _force_adjoint(B, lam_next, out, last):
    """out = Bᵀ λ_{t+1} (dL/d applied force; zero at the last step)."""
    n, du = B.shape
    N = out.shape[1]
    for a in range(du):
        for i in range(N):
            out[a, i] = 0.0
        if not last:
            for j in range(n):
                c = B[j, a]
                if c != 0.0:
                    for i in range(N):
                        out[a, i] += c * lam_next[j, i]


@numba.njit(cache=True, fastmath=True)
def _policy_gradients(mu, Z, eps, t, gK, gk, gS):
    """dk_t = Σ μ_t, dK_t = −Σ μ_t ξ_tᵀ, dS_t = Σ μ_t ε_tᵀ (sums over samples), μ_t = dL/du_t."""
    du, N = mu.shape
    n, de = gK.shape[2], gS.shape[2]
    for a in range(du):
        acc = 0.0
        for i in range(N):
            acc += mu[a, i]
        gk[t, a] = acc
        for j in range(n):
            acc = 0.0
            for i in range(N):
                acc += mu[a, i] * Z[t, j, i]
            gK[t, a, j] = -acc
        for j in range(de):
            acc = 0.0
            for i in range(N):
                acc += mu[a, i] * eps[t, j, i]
            gS[t, a, j] = acc


@numba.njit(cache=True, fastmath=True)
def _state_adjoint(A, K, gZ, mu, lam_next, lam, t, last):
    """λ_t = gX_t + Aᵀ λ_{t+1} − K_tᵀ μ_t (the λ_{t+1} term absent at the last step)."""
    n, N = lam.shape
    du = mu.shape[0]
    for j in range(n):
        for i in range(N):
            lam[j, i] = gZ[t, j, i]
        if not last:
            for m in range(n):
                c = A[m, j]
                if c != 0.0:
                    for i in range(N):
                        lam[j, i] += c * lam_next[m, i]
        for a in range(du):
            c = K[t, a, j]
            for i in range(N):
                lam[j, i] -= c * mu[a, i]


@numba.njit(cache=True, fastmath=True)
def _rollout_backward(K, A, B, Z, eps, gZ, gK, gk, gS, gxi0):
    """Adjoint of _rollout_forward. With λ_t = dL/dξ_t and μ_t = dL/du_t (totals):
    μ_t = gU_t + Bᵀ λ_{t+1},  λ_t = gX_t + Aᵀ λ_{t+1} − K_tᵀ μ_t,
    dk_t = Σ μ_t,  dK_t = −Σ μ_t ξ_tᵀ,  dS_t = Σ μ_t ε_tᵀ,  dξ0 = λ_0 (sums over samples)."""
    T, du, n = K.shape
    N = Z.shape[2]
    # X = Z[:, :n], gX = gZ[:, :n], gU = gZ[:, n:], indexed in place (see _rollout_forward).
    lam = np.zeros((n, N))
    lam_next = np.zeros((n, N))
    mu = np.empty((du, N))
    for t in range(T - 1, -1, -1):
        _force_adjoint(B, lam_next, mu, t + 1 == T)
        for a in range(du):
            for i in range(N):
                mu[a, i] += gZ[t, n + a, i]
        _policy_gradients(mu, Z, eps, t, gK, gk, gS)
        _state_adjoint(A, K, gZ, mu, lam_next, lam, t, t + 1 == T)
        lam, lam_next = lam_next, lam
    gxi0[:] = lam_next


def _np(x, dtype=np.float64):
    return np.ascontiguousarray(x.detach().numpy(), dtype=dtype)


class LinearGaussianRollout(torch.autograd.Function):
    """Closed loop of u_t = −K_t ξ_t + k_t + S_t ε_t on ξ_{t+1} = A ξ_t + B (u_t + σ_f η_t).

    Differentiable in K (T, d_u, n), k (T, d_u), S (T, d_u, d_ε) and ξ0 (n, N); A, B, the noise
    ε (T, d_ε, N), η (T, d_u, N) and σ_f (N,) are constants. Returns the trajectory Z (T, n + d_u, N) = [ξ_t; u_t]
    in one tensor (the discriminator's features [ξ_t, u_t] without a copy).
    Forward and adjoint are compiled loops (numba): the rollout is sequential in time and a
    per-step torch graph costs tens of microseconds per op.
    """

    @staticmethod
    def forward(ctx, K, k, S, xi0, A, B, eps, eta, sigma_f):
        K_np, k_np, S_np, xi0_np, A_np, B_np = (_np(x) for x in (K, k, S, xi0, A, B))
        # Noise keeps its own dtype (float32 draws are exact in float64 arithmetic).
        eps_np, eta_np = (np.ascontiguousarray(x.numpy()) for x in (eps, eta))
        T, du, N = eta_np.shape
        Z = np.empty((T, A_np.shape[0] + du, N))
        _rollout_forward(K_np, k_np, S_np, A_np, B_np, xi0_np, eps_np, eta_np, _np(sigma_f), Z)
        ctx.arrays = (K_np, A_np, B_np, Z, eps_np)
        return torch.from_numpy(Z)

    @staticmethod
    def backward(ctx, grad_Z):
        K, A, B, Z, eps = ctx.arrays
        gK, gk = np.empty_like(K), np.empty(K.shape[:2])
        gS = np.empty((K.shape[0], K.shape[1], eps.shape[1]))
        gxi0 = np.empty((K.shape[2], Z.shape[2]))
        _rollout_backward(K, A, B, Z, eps, _np(grad_Z), gK, gk, gS, gxi0)
        t = torch.from_numpy
        return t(gK), t(gk), t(gS), t(gxi0), None, None, None, None, None


@dataclass
class RolloutNoise:
    """Standard-normal noise that fully determines a batch of rollouts (reparametrization).

    Layout (time, coordinate, sample), N = L·M trajectories ordered dynamics-major
    (sample index l·M + m): initial (n, N) for p(ξ1); policy (T, d_u + d_w, N) for S_t ε_t, the
    per-step draws in its first d_u rows and, for policies with a trajectory latent, its d_w
    draws w (one per trajectory, the same at every step) in the rest; force (T, d_u, N) for the
    dynamics' force noise σ_f η_t.
    """

    initial: torch.Tensor
    policy: torch.Tensor
    force: torch.Tensor
    n_dynamics: int

    @classmethod
    def sample(cls, n_dynamics, n_samples, n_steps, state_dim, control_dim,
               generator: torch.Generator, latent_dim: int = 0) -> "RolloutNoise":
        # float32 draws: torch's vectorized sampler is ~4× faster than float64 draws here; the
        # rollouts run in float64, where float32 values are exact.
        n = n_dynamics * n_samples
        draw = lambda *shape: torch.randn(shape, generator=generator, dtype=torch.float32)
        initial, policy, force = draw(state_dim, n).double(), draw(n_steps, control_dim, n), draw(n_steps, control_dim, n)
        if latent_dim:  # drawn last: the other draws do not depend on whether a policy has one
            latent = draw(latent_dim, n)
            policy = torch.cat([policy, latent.expand(n_steps, latent_dim, n)], dim=1)
        return cls(initial, policy, force, n_dynamics)

    @property
    def n_samples(self) -> int:
        return self.initial.shape[1] // self.n_dynamics

    @property
    def latent(self) -> torch.Tensor:
        """The trajectory latents w (d_w, N) (empty for policies without one)."""
        return self.policy[0, self.force.shape[1]:]


def check_noise_shapes(gains, noise_chol, policy_noise, force_noise) -> None:
    """The compiled loops index S by the noise's width and read η by the command's, unchecked:
    the shapes must agree (K (T, d_u, n), S (T, d_u, d_ε), ε (T, d_ε, N), η (T, d_u, N))."""
    T, du = gains.shape[:2]
    de = noise_chol.shape[2]
    N = policy_noise.shape[2]
    if tuple(noise_chol.shape) != (T, du, de) or de < du:
        raise ValueError(f"noise_chol: expected ({T}, {du}, ≥ {du}) beside the gains, got {tuple(noise_chol.shape)}")
    if tuple(policy_noise.shape) != (T, de, N):
        raise ValueError(f"policy_noise: expected ({T}, {de}, N) for a noise factor of {de} columns, got "
                         f"{tuple(policy_noise.shape)}")
    if tuple(force_noise.shape) != (T, du, N):
        raise ValueError(f"force_noise: expected ({T}, {du}, {N}), got {tuple(force_noise.shape)}")


def rollout_linear_gaussian(gains, feedforward, noise_chol, A, B, xi0, policy_noise,
                            force_noise_std, force_noise):
    """Roll out u_t = −K_t ξ_t + k_t + S_t ε_t through ξ_{t+1} = A ξ_t + B (u_t + σ_f η_t).

    gains K (T, d_u, n), feedforward k (T, d_u), noise_chol S (T, d_u, d_ε): torch, may carry
    gradients (d_ε > d_u: a trajectory latent's columns, see RolloutNoise). A (n, n), B (n, d_u): dynamics matrices. Batches of N trajectories in the
    (time, coordinate, sample) layout: xi0 (n, N) initial states; policy_noise ε (T, d_ε, N) and
    force_noise η (T, d_u, N) standard normal; force_noise_std σ_f (N,) per trajectory.
    Returns the trajectory (T, n + d_u, N): states ξ_t in its first n rows, commanded controls
    u_t in the rest (the command is the policy's output; the force noise acts on the plant, not
    on what the policy commands). `split_trajectory` gives the two parts.
    """
    check_noise_shapes(gains, noise_chol, policy_noise, force_noise)
    as_t = lambda x: torch.as_tensor(x, dtype=torch.float64)
    return LinearGaussianRollout.apply(gains, feedforward, noise_chol, as_t(xi0), as_t(A), as_t(B),
                                       torch.as_tensor(policy_noise), torch.as_tensor(force_noise),
                                       as_t(force_noise_std))


def split_trajectory(trajectory, state_dim: int):
    """(T, n + d_u, N) → states (T, n, N), controls (T, d_u, N) (views)."""
    return trajectory[:, :state_dim], trajectory[:, state_dim:]


def batch_major(x, n_dynamics: int):
    """(T, k, L·M) → (L, M, T, k) view."""
    T, k, N = x.shape
    return x.reshape(T, k, n_dynamics, N // n_dynamics).permute(2, 3, 0, 1)


def rollout_policy(sample_command, dynamics, xi0, policy_noise, force_noise_std, force_noise):
    """Reparametrized rollout of any stochastic policy through `dynamics`, one step at a time
    (torch autograd; for nonlinear policies such as MLPs or products of experts, whose closed
    loop is not linear — keep horizons short, e.g. training chunks).

    sample_command(t, state (N, n), noise (N, d_u)) → command (N, d_u); xi0 (N, n);
    policy_noise, force_noise (T, N, d_u); force_noise_std (N,). Returns states (T, N, n) and
    commands (T, N, d_u), batch-major in the sample axis (unlike the compiled linear rollout).
    """
    xi = torch.as_tensor(xi0, dtype=torch.float64)
    sigma = torch.as_tensor(force_noise_std, dtype=torch.float64).unsqueeze(-1)
    states, commands = [], []
    T = policy_noise.shape[0]
    for t in range(T):
        u = sample_command(t, xi, torch.as_tensor(policy_noise[t], dtype=torch.float64))
        states.append(xi)
        commands.append(u)
        if t + 1 < T:
            xi = dynamics.step(xi, u + sigma * torch.as_tensor(force_noise[t], dtype=torch.float64))
    return torch.stack(states), torch.stack(commands)
