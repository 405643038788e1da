"""Probabilistic movement primitives (Paraschos, Daniel, Peters, Neumann, NeurIPS 2013).

Positions y_t = Ψ_t w with w ~ N(μ_w, Σ_w), Ψ_t = I_d ⊗ φ(s_t)ᵀ (weights ordered dimension-major,
as in movement_primitives); velocities ẏ_t = Ψ̇_t w with Ψ̇ = I_d ⊗ φ'(s_t)ᵀ / duration. The
state ξ_t = [y_t, ẏ_t] is jointly Gaussian over time, which gives the stochastic feedback
controller that reproduces it on known linear dynamics.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ..policies import LinearGaussianController, NormalizedGaussianBasis, phase_of_steps


class ProMP:
    """A ProMP over `dim` positions with weight distribution N(weight_mean, weight_cov)."""

    def __init__(self, basis: NormalizedGaussianBasis, dim: int, duration: float, weight_mean,
                 weight_cov):
        self.basis, self.dim, self.duration = basis, int(dim), float(duration)
        self.weight_mean = np.asarray(weight_mean, float)
        self.weight_cov = np.asarray(weight_cov, float)
        n = self.dim * basis.n_basis
        if self.weight_mean.shape != (n,) or self.weight_cov.shape != (n, n):
            raise ValueError(f"weight_mean/weight_cov: expected ({n},) and ({n}, {n}), got "
                             f"{self.weight_mean.shape} and {self.weight_cov.shape}")

    # Learning ------------------------------------------------------------------------------
    @classmethod
    def fit(cls, demos, n_basis: int = 30, reg: float = 1e-6, basis=None) -> "ProMP":
        """Regularized maximum likelihood: ridge weights per demonstration (positions), then their
        sample mean and covariance + reg·I."""
        basis = basis or NormalizedGaussianBasis(n_basis)
        d = demos.state_dim // 2
        phase = phase_of_steps(demos.n_steps)
        weights = np.stack([basis.fit(phase, y, reg=1e-10).T.ravel() for y in demos.positions])
        cov = np.cov(weights, rowvar=False, bias=True) + reg * np.eye(weights.shape[1])
        return cls(basis, d, demos.time_span, weights.mean(0), cov)

    # Features ------------------------------------------------------------------------------
    def position_features(self, phase) -> np.ndarray:
        """Ψ (T, d, d·n_basis)."""
        return _block(self.basis(phase), self.dim)

    def velocity_features(self, phase) -> np.ndarray:
        return _block(self.basis.derivative(phase) / self.duration, self.dim)

    def state_features(self, phase) -> np.ndarray:
        """(T, 2d, d·n_basis) mapping w to ξ_t = [y_t, ẏ_t]."""
        return np.concatenate([self.position_features(phase), self.velocity_features(phase)], axis=1)

    # Distributions -------------------------------------------------------------------------
    def mean_trajectory(self, phase) -> np.ndarray:
        return self.position_features(phase) @ self.weight_mean

    def cov_trajectory(self, phase) -> np.ndarray:
        """Per-step position covariances (T, d, d)."""
        Psi = self.position_features(phase)
        return Psi @ self.weight_cov @ Psi.transpose(0, 2, 1)

    def state_distribution(self, phase):
        """Per-step mean (T, 2d) and covariance (T, 2d, 2d) of ξ_t = [y_t, ẏ_t]."""
        F = self.state_features(phase)
        return F @ self.weight_mean, F @ self.weight_cov @ F.transpose(0, 2, 1)

    def sample_trajectories(self, phase, n_samples: int, rng: np.random.Generator) -> np.ndarray:
        """(n_samples, T, d) position trajectories from weight samples."""
        w = rng.multivariate_normal(self.weight_mean, self.weight_cov, size=n_samples)
        return np.einsum("tdk,nk->ntd", self.position_features(phase), w)

    def condition_position(self, y, y_cov=None, phase: float = 0.0) -> "ProMP":
        """A new ProMP conditioned on passing through y (d,) at `phase`, with observation
        covariance y_cov (d, d) (0: exact via-point). Paper eqs. (5)–(6)."""
        Psi = self.position_features([phase])[0]  # (d, n)
        y_cov = np.zeros((self.dim, self.dim)) if y_cov is None else np.asarray(y_cov, float)
        S = y_cov + Psi @ self.weight_cov @ Psi.T
        gain = scipy.linalg.solve(S, Psi @ self.weight_cov, assume_a="pos").T  # Σ_w Ψᵀ S⁻¹
        mean = self.weight_mean + gain @ (np.asarray(y, float) - Psi @ self.weight_mean)
        cov = self.weight_cov - gain @ Psi @ self.weight_cov
        return ProMP(self.basis, self.dim, self.duration, mean, 0.5 * (cov + cov.T))

    # Control -------------------------------------------------------------------------------
    def controller(self, dynamics, n_steps: int, reg: float = 1e-8) -> LinearGaussianController:
        """Stochastic feedback controller u_t = −K_t ξ_t + k_t + S_t ε_t that reproduces the ProMP's
        state distribution under the nominal linear dynamics ξ_{t+1} = A ξ_t + B u_t.

        Discrete counterpart of Paraschos et al.'s derivation: with Σ_t = cov(ξ_t),
        C_t = cov(ξ_{t+1}, ξ_t) from the ProMP, matching the closed loop
            (A − B K_t) Σ_t = C_t,  μ_{t+1} = (A − B K_t) μ_t + B k_t,
            B S_t S_tᵀ Bᵀ ≈ Σ_{t+1} − (A − B K_t) Σ_t (A − B K_t)ᵀ
        in the least-squares sense of B (d_u < n), the last one projected to the closest PSD
        matrix. reg·I keeps Σ_t invertible where the ProMP is nearly deterministic.
        """
        phase = phase_of_steps(n_steps)
        F = self.state_features(phase)
        mean = F @ self.weight_mean
        A, B = dynamics.A, dynamics.B
        n, du = B.shape
        B_pinv = np.linalg.pinv(B)
        K, k, S = np.zeros((n_steps, du, n)), np.zeros((n_steps, du)), np.zeros((n_steps, du, du))
        for t in range(n_steps - 1):
            cov_t = F[t] @ self.weight_cov @ F[t].T + reg * np.eye(n)
            cross = F[t + 1] @ self.weight_cov @ F[t].T  # cov(ξ_{t+1}, ξ_t)
            cov_next = F[t + 1] @ self.weight_cov @ F[t + 1].T + reg * np.eye(n)
            A_target = scipy.linalg.solve(cov_t, cross.T, assume_a="pos").T  # C Σ⁻¹
            K[t] = B_pinv @ (A - A_target)
            A_cl = A - B @ K[t]
            k[t] = B_pinv @ (mean[t + 1] - A_cl @ mean[t])
            residual = B_pinv @ (cov_next - A_cl @ cov_t @ A_cl.T) @ B_pinv.T
            vals, vecs = np.linalg.eigh(0.5 * (residual + residual.T))
            S[t] = vecs * np.sqrt(np.clip(vals, 0.0, None))
        return LinearGaussianController(K, k, S, name="promp")


class ContextualProMP:
    """A joint Gaussian over [w, c]: a ProMP's weights and the demonstrations' context (e.g. the
    6-DoF pose of an object), fitted on demos that carry a context. Conditioning on a new context
    gives a ProMP (Gaussian conditioning, a linear regression of the weights on the context):
        μ_w|c = μ_w + Σ_wc Σ_cc⁻¹ (c − μ_c),   Σ_w|c = Σ_ww − Σ_wc Σ_cc⁻¹ Σ_cw.
    """

    def __init__(self, basis: NormalizedGaussianBasis, dim: int, duration: float, mean, cov):
        self.basis, self.dim, self.duration = basis, int(dim), float(duration)
        self.mean, self.cov = np.asarray(mean, float), np.asarray(cov, float)
        self.n_weights = self.dim * basis.n_basis
        if self.mean.ndim != 1 or self.mean.shape[0] <= self.n_weights or self.cov.shape != (self.mean.shape[0],) * 2:
            raise ValueError(f"mean/cov: expected ({self.n_weights} + context,) and a square covariance, got "
                             f"{self.mean.shape} and {self.cov.shape}")

    @property
    def context_dim(self) -> int:
        return self.mean.shape[0] - self.n_weights

    @classmethod
    def fit(cls, demos, n_basis: int = 30, reg: float = 1e-6, context_reg: float = 1e-6,
            basis=None) -> "ContextualProMP":
        """Ridge weights per demonstration (as ProMP.fit) stacked with each demo's context; their
        sample mean and covariance, + reg·I on the weights and context_reg·I on the context."""
        if demos.context is None:
            raise ValueError("demos.context: a contextual ProMP needs demonstrations with a context")
        basis = basis or NormalizedGaussianBasis(n_basis)
        phase = phase_of_steps(demos.n_steps)
        weights = np.stack([basis.fit(phase, y, reg=1e-10).T.ravel() for y in demos.positions])
        joint = np.concatenate([weights, demos.context], 1)
        cov = np.cov(joint, rowvar=False, bias=True)
        cov += np.diag(np.r_[np.full(weights.shape[1], reg), np.full(demos.context.shape[1], context_reg)])
        return cls(basis, demos.state_dim // 2, demos.time_span, joint.mean(0), cov)

    @classmethod
    def choose_context_reg(cls, demos, candidates, n_basis: int = 30) -> tuple[float, dict]:
        """The context ridge of `candidates` with the smallest leave-one-out error: for each
        demo, fit on the others, condition on its context and compare the conditioned mean
        trajectory with its positions (mean squared error). Returns (best, {reg: error})."""
        if demos.n_demos < 3:
            raise ValueError(f"demos: leave-one-out needs at least 3 demonstrations, got {demos.n_demos}")
        phase = phase_of_steps(demos.n_steps)
        errors = {}
        for reg in candidates:
            sq = []
            for i in range(demos.n_demos):
                rest = demos.subset([j for j in range(demos.n_demos) if j != i])
                promp = cls.fit(rest, n_basis=n_basis, context_reg=float(reg)).condition(demos.context[i])
                sq.append(np.mean((promp.mean_trajectory(phase) - demos.positions[i]) ** 2))
            errors[float(reg)] = float(np.mean(sq))
        return min(errors, key=errors.get), errors

    def condition(self, context) -> ProMP:
        """The ProMP of the weights given the context (c,)."""
        c = np.asarray(context, float)
        if c.shape != (self.context_dim,):
            raise ValueError(f"context: expected shape ({self.context_dim},), got {c.shape}")
        n = self.n_weights
        S_ww, S_wc, S_cc = self.cov[:n, :n], self.cov[:n, n:], self.cov[n:, n:]
        gain = scipy.linalg.solve(S_cc, S_wc.T, assume_a="pos").T  # Σ_wc Σ_cc⁻¹
        mean = self.mean[:n] + gain @ (c - self.mean[n:])
        cov = S_ww - gain @ S_wc.T
        return ProMP(self.basis, self.dim, self.duration, mean, 0.5 * (cov + cov.T))


def _block(phi, dim: int) -> np.ndarray:
    """(T, n_basis) → (T, dim, dim·n_basis) with φ on the dimension-major block diagonal."""
    T, nb = phi.shape
    out = np.zeros((T, dim, dim * nb))
    for d in range(dim):
        out[:, d, d * nb:(d + 1) * nb] = phi
    return out


def promp_tracker(promp, n_steps: int, dt: float, gains, rng: np.random.Generator, n_samples: int):
    """n_samples joint PD + feed-forward trackers u = q̈* + K_p (q* − q) + K_v (q̇* − q̇) of
    trajectories sampled from a ProMP (a weight draw each): LinearGaussianControllers (S = 0)."""
    from ..policies import LinearGaussianController, phase_of_steps
    phase = phase_of_steps(n_steps)
    kp, kv = gains
    d = promp.dim
    K = np.tile(np.hstack([kp * np.eye(d), kv * np.eye(d)]), (n_steps, 1, 1))
    out = []
    for q in promp.sample_trajectories(phase, n_samples, rng):
        qd = np.gradient(q, dt, axis=0)
        qdd = np.gradient(qd, dt, axis=0)
        out.append(LinearGaussianController(K, qdd + kp * q + kv * qd, np.zeros((n_steps, d, d)), name="promp"))
    return out
