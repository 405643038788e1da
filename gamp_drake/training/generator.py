"""The generator p(τ | θ_f, θ) = p(ξ1) Π p(ξ_{t+1} | ξ_t, u_t, θ_f) π_θ(u_t | ξ_t, t)."""

from __future__ import annotations

import numpy as np
import torch

from ..dynamics import (RolloutNoise, batch_major, rollout_linear_gaussian, split_trajectory,
                        stack_parameters)
from ..policies.time_feedback import latent_size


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
        self.basis = policy.basis_matrix(self.phase) if hasattr(policy, "basis_matrix") else None

    def noise(self, n_dynamics: int, n_samples: int, generator: torch.Generator) -> RolloutNoise:
        return RolloutNoise.sample(n_dynamics, n_samples, self.n_steps, self.dynamics.state_dim,
                                   self.dynamics.control_dim, generator,
                                   latent_dim=latent_size(self.policy))

    def initial_states(self, params, noise: RolloutNoise, initial_states=None):
        """ξ1 (L, M, n) of a batch: drawn from p(ξ1) with each θ_f's extra position noise, or the
        given initial_states (N, n) (N = L·M, dynamics-major)."""
        L, M, n = len(params), noise.n_samples, noise.initial.shape[0]
        if initial_states is not None:
            xi0 = torch.as_tensor(np.asarray(initial_states, float))
            if xi0.shape != (L * M, n):
                raise ValueError(f"initial_states: expected shape ({L * M}, {n}), got {tuple(xi0.shape)}")
            return xi0.reshape(L, M, n)
        batch = stack_parameters(params)
        return torch.as_tensor(self.initial_state.sample(noise.initial.T.reshape(L, M, n),
                                                         batch["init_position_noise_std"]))

    def rollout_time_major(self, params, noise: RolloutNoise, initial_states=None):
        """Trajectories (T, n + d_u, N) = [ξ_t; u_t], N = L·M, for the L θ_f in `params` (torch,
        differentiable in the policy parameters); initial_states (N, n) replace draws from p(ξ1)."""
        if len(params) != noise.n_dynamics:
            raise ValueError(f"params: expected {noise.n_dynamics} parameter sets, got {len(params)}")
        batch = stack_parameters(params)
        M = noise.n_samples
        n = noise.initial.shape[0]
        xi0 = self.initial_states(params, noise, initial_states).reshape(-1, n).T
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


class PerSampleControllerGenerator(TrajectoryGenerator):
    """Samples of a method that runs its own linear controller in each sample, e.g. PD trackers
    of trajectories sampled from a ProMP: controllers(n, rng) → n LinearGaussianControllers.
    Each rolls out through the same compiled rollout, from the same p(ξ1), with the same noise
    draws as TrajectoryGenerator.sample with the same seed (sample m gets column m); the
    controllers are drawn with numpy's generator seeded by the seed."""

    def __init__(self, controllers, dynamics, initial_state, n_steps: int):
        self.controllers = controllers
        super().__init__(controllers(1, np.random.default_rng(0))[0], dynamics, initial_state, n_steps)

    def sample(self, params, n_samples: int, seed: int = 0):
        generator = torch.Generator().manual_seed(int(seed))
        noise = self.noise(len(params), n_samples, generator)
        controllers = self.controllers(n_samples, np.random.default_rng(int(seed)))
        L, M = len(params), n_samples
        states, commands = [], []
        with torch.no_grad():
            for m, controller in enumerate(controllers):
                columns = [l * M + m for l in range(L)]
                column_noise = RolloutNoise(noise.initial[:, columns], noise.policy[:, :, columns],
                                            noise.force[:, :, columns], L)
                one = TrajectoryGenerator(controller, self.dynamics, self.initial_state, self.n_steps)
                x, u = one.rollout(params, column_noise)
                states.append(x.numpy().copy())
                commands.append(u.numpy().copy())
        return np.concatenate(states, axis=1), np.concatenate(commands, axis=1)


class EnsembleTrajectoryGenerator(TrajectoryGenerator):
    """TrajectoryGenerator's interface for a time-dependent linear-Gaussian policy driving the L
    members of a learned-dynamics ensemble (e.g. PerturbedPointMassEnsemble): sample group j of
    a batch runs through member j, with member j's learned force noise σ_j (the parameter sets
    give the initial-position noise only). The dynamics are nonlinear, so the rollout is a step-by-step
    torch loop (differentiable in the policy and in the ensemble's parameters).
    freeze_policy: evaluate the policy's gains without gradients (Algorithm 2's dynamics update).
    """

    def __init__(self, policy, ensemble, initial_state, n_steps: int, freeze_policy: bool = False,
                 compiled: bool = True):
        super().__init__(policy, ensemble, initial_state, n_steps)
        self.freeze_policy = freeze_policy
        # The compiled rollout and adjoint (two hidden layers); the torch loop is the reference
        # and the general path.
        self.compiled = compiled and len(getattr(ensemble, "weights", ())) == 3

    def rollout_time_major(self, params, noise: RolloutNoise, initial_states=None):
        L = self.dynamics.n_members
        if len(params) != L or noise.n_dynamics != L:
            raise ValueError(f"params: expected one parameter set per ensemble member ({L}), got "
                             f"{len(params)} sets and noise for {noise.n_dynamics}")
        M, n = noise.n_samples, noise.initial.shape[0]
        xi = self.initial_states(params, noise, initial_states)
        if self.freeze_policy:
            with torch.no_grad():
                K, k, S = self.policy.linear_gaussian(basis=self.basis)
        else:
            K, k, S = self.policy.linear_gaussian(basis=self.basis)
        if self.compiled:
            from ..dynamics.ensemble_rollout import rollout_ensemble
            return rollout_ensemble(K, k, S, self.dynamics, torch.as_tensor(xi).reshape(L * M, n).T,
                                    noise.policy, noise.force)
        du = self.dynamics.control_dim
        sigma = self.dynamics.force_noise_std.reshape(L, 1, du)
        rows = []
        for t in range(self.n_steps):
            eps = noise.policy[t].T.reshape(L, M, -1).double()  # [ε_t; w]
            u = k[t] - xi @ K[t].transpose(0, 1) + eps @ S[t].transpose(0, 1)
            rows.append(torch.cat([xi, u], -1))
            if t + 1 < self.n_steps:
                eta = noise.force[t].T.reshape(L, M, du).double()
                xi = self.dynamics.step(xi, u + sigma * eta, command=u)
        # (T, L, M, n + d_u) → (T, n + d_u, L·M), dynamics-major as in the linear rollout.
        return torch.stack(rows).permute(0, 3, 1, 2).reshape(self.n_steps, -1, L * M)


class ProductTrajectoryGenerator(TrajectoryGenerator):
    """TrajectoryGenerator's interface for a TimeProductOfPolicies driving a double integrator
    in x (acceleration control), one context per rollout: rollout m of every group runs with
    contexts[m % n_contexts] (the demonstrations' object poses, so that the samples' contexts
    follow the demos' and q_samples can be compared with q_data, which ignores the context).

    The discriminator's features are the states in the task spaces of `discriminator_maps`
    (default: the policy's), concatenated, with `feature_blocks` their widths: a TimeGaussian
    with these blocks is the product of per-space densities of eq. (6). features="state_control"
    appends each space's command ÿ_p = J_p u + J̇_p q̇ (eq. 7's T_u; the demos' from their joint
    accelerations): [y_p, ẏ_p, ÿ_p] per space.
    The policy's product is nonlinear in the state: the rollout is one compiled pass with a
    hand-written adjoint (dynamics.rollout_kinematic_product) for products of affine and pose maps
    on a double integrator (`compiled`, the default), else a torch step loop (compiled=False: the
    reference); the compiled pass also returns the features of the policy's own maps.
    """

    def __init__(self, policy, dynamics, initial_state, n_steps: int, contexts,
                 discriminator_maps=None, compiled: bool = True, features: str = "state"):
        from ..dynamics import kinematic_rollout_supports
        from .algorithm1 import FEATURES
        if features not in FEATURES:
            raise ValueError(f"features: expected one of {FEATURES}, got {features!r}")
        super().__init__(policy, dynamics, initial_state, n_steps)
        self.with_commands = features == "state_control"
        self.compiled = bool(compiled) and kinematic_rollout_supports(policy, dynamics)
        self._last_features = None
        self.contexts = torch.as_tensor(np.asarray(contexts, float))
        if self.contexts.ndim != 2 or self.contexts.shape[1] != policy.context_dim:
            raise ValueError(f"contexts: expected (n, {policy.context_dim}), got {tuple(self.contexts.shape)}")
        self.discriminator_maps = list(discriminator_maps or policy.task_maps)
        self.feature_blocks = tuple((3 if self.with_commands else 2) * m.dim for m in self.discriminator_maps)
        self._last_contexts = None

    def __getstate__(self) -> dict:
        # The last rollout's features belong to its autograd graph, not to the generator.
        return dict(self.__dict__, _last_features=None)

    def rollout_contexts(self, n: int) -> torch.Tensor:
        return self.contexts[torch.arange(n) % len(self.contexts)]

    def rollout_time_major(self, params, noise: RolloutNoise, initial_states=None):
        from ..dynamics.rollout import rollout_policy
        if len(params) != noise.n_dynamics:
            raise ValueError(f"params: expected {noise.n_dynamics} parameter sets, got {len(params)}")
        batch = stack_parameters(params)
        L, M, n = len(params), noise.n_samples, noise.initial.shape[0]
        xi0 = self.initial_states(params, noise, initial_states).reshape(L * M, n)
        contexts = self.rollout_contexts(M).repeat(L, 1)
        self._last_contexts = contexts
        terms = self.policy.terms(self.phase)
        sigma = torch.as_tensor(np.repeat(batch["force_noise_std"], M))
        self._last_features = None
        if self.compiled:
            from ..dynamics import rollout_kinematic_product
            states, controls, features = rollout_kinematic_product(
                self.policy, self.dynamics, xi0, noise.policy.permute(0, 2, 1).double(), sigma,
                noise.force.permute(0, 2, 1).double(), contexts, terms, command_features=self.with_commands)
            trajectory = torch.cat([states, controls], -1).permute(0, 2, 1)  # (T, n + d_u, N)
            if self.discriminator_maps == self.policy.task_maps:
                self._last_features = (trajectory, trajectory._version, features)
            return trajectory
        states, controls = rollout_policy(
            lambda t, x, e: self.policy.sample(x, e, self.policy.at(terms, t), contexts),
            self.dynamics, xi0, noise.policy.permute(0, 2, 1).double(), sigma,
            noise.force.permute(0, 2, 1).double())
        return torch.cat([states, controls], -1).permute(0, 2, 1)  # (T, n + d_u, N)

    def task_features(self, states, contexts, controls=None):
        """[z_1, …, z_P] concatenated for states (..., n) with contexts broadcastable to them; with
        commands (features="state_control"; controls (..., d_u)) [z_1, ÿ_1, …, z_P, ÿ_P]."""
        from ..taskspaces.maps import task_space_accelerations, task_space_states
        if not self.with_commands:
            return torch.cat([z for z, _ in task_space_states(self.discriminator_maps, states, contexts)], -1)
        if controls is None:
            raise ValueError("controls: features='state_control' needs the commands with the states")
        pairs = task_space_accelerations(self.discriminator_maps, states, controls, contexts)
        return torch.cat([torch.cat([z, ydd], -1) for z, ydd in pairs], -1)

    def features(self, trajectory):
        """(T, D, N) task-space features of the last rollout (T, n + d_u, N) (its contexts)."""
        T, _, N = trajectory.shape
        cached = self._last_features
        if cached is not None and cached[0] is trajectory and cached[1] == trajectory._version:
            return cached[2].permute(0, 2, 1)  # computed by the compiled rollout, unchanged since
        if self._last_contexts is None or len(self._last_contexts) != N:
            raise ValueError("trajectory: features need the contexts of the rollout that made it")
        n = self.dynamics.state_dim
        states = trajectory[:, :n].permute(0, 2, 1)  # (T, N, n)
        ctx = self._last_contexts.unsqueeze(0).expand(T, N, -1)
        return self.task_features(states, ctx, trajectory[:, n:].permute(0, 2, 1)).permute(0, 2, 1)

    def demo_features(self, demos) -> np.ndarray:
        """(n_demos, T, D) task-space features of the demonstrations (with their contexts)."""
        with torch.no_grad():
            return self.task_features(torch.as_tensor(demos.state), torch.tensor(demos.step_context()),
                                      torch.as_tensor(demos.control)).numpy()
