"""The generator p(τ | θ_f, θ) = p(ξ1) Π p(ξ_{t+1} | ξ_t, u_t, θ_f) π_θ(u_t | ξ_t, t)."""

from __future__ import annotations

import numpy as np
import torch

from ..dynamics import (RolloutNoise, batch_major, rollout_linear_gaussian, split_trajectory,
                        stack_parameters)


class TrajectoryGenerator:
    """Reparametrized sampling of a linear-Gaussian policy through linear dynamics from p(ξ1)."""

    def __init__(self, policy, dynamics, initial_state, n_steps: int):
        if policy.state_dim != dynamics.state_dim or policy.control_dim != dynamics.control_dim:
            raise ValueError(
                f"policy: state/control dims ({policy.state_dim}, {policy.control_dim}) do not "
                f"match the dynamics ({dynamics.state_dim}, {dynamics.control_dim})")
        self.policy, self.dynamics, self.initial_state = policy, dynamics, initial_state
        self.n_steps = int(n_steps)
        self.phase = policy.step_phase(self.n_steps)
        self.basis = policy.basis_matrix(self.phase)

    def noise(self, n_dynamics: int, n_samples: int, generator: torch.Generator) -> RolloutNoise:
        return RolloutNoise.sample(n_dynamics, n_samples, self.n_steps, self.dynamics.state_dim,
                                   self.dynamics.control_dim, generator)

    def rollout_time_major(self, params, noise: RolloutNoise):
        """Trajectories (T, n + d_u, N) = [ξ_t; u_t], N = L·M, for the L θ_f in `params` (torch,
        differentiable in the policy parameters)."""
        if len(params) != noise.n_dynamics:
            raise ValueError(f"params: expected {noise.n_dynamics} parameter sets, got {len(params)}")
        batch = stack_parameters(params)
        M = noise.n_samples
        n = noise.initial.shape[0]
        xi0 = self.initial_state.sample(noise.initial.T.reshape(len(params), M, n),
                                        batch["init_position_noise_std"]).reshape(-1, n).T
        K, k, S = self.policy.linear_gaussian(basis=self.basis)
        sigma_f = torch.as_tensor(np.repeat(batch["force_noise_std"], M))
        return rollout_linear_gaussian(K, k, S, self.dynamics.A, self.dynamics.B, xi0, noise.policy,
                                       sigma_f, noise.force)

    def rollout(self, params, noise: RolloutNoise):
        """States (L, M, T, n) and commands (L, M, T, d_u) (batch-major views)."""
        states, controls = split_trajectory(self.rollout_time_major(params, noise),
                                            self.dynamics.state_dim)
        return batch_major(states, noise.n_dynamics), batch_major(controls, noise.n_dynamics)

    def sample(self, params, n_samples: int, seed: int = 0):
        """Numpy samples without gradients: states (L, M, T, n), commands (L, M, T, d_u)."""
        generator = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            states, controls = self.rollout(params, self.noise(len(params), n_samples, generator))
        return states.numpy().copy(), controls.numpy().copy()
