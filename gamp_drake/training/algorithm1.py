"""Algorithm 1: robust adversarial training of a policy over dynamics parameters θ_f ~ p(θ_f)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..discriminators.loss import time_scale
from ..discriminators import (NeuralDiscriminator, TimeGaussian, fused_generator_loss,
                              parameter_features, relative_reg, trajectory_features)
from .generator import TrajectoryGenerator
from .loop import TrainingLoop, adam


FEATURES = ("state_control", "state")


@dataclass
class Algorithm1Config:
    """Settings of Algorithm 1 (see RobustTrainer)."""

    n_dynamics: int = 3            # L parameter sets θ_f per iteration
    n_samples: int = 32            # M trajectories per θ_f
    learning_rate: float = 0.01    # Adam on the policy parameters
    memory: float = 0.5            # q_samples update: weight of the previous model
    resample_every: int = 1        # redraw the L θ_f every this many iterations (q_samples
                                   # restarts then: memory acts between redraws only)
    time_reduction: str | float = "mean"  # "mean", "sum" or a temperature in steps (see time_scale)
    q_reg: float = 0.01            # covariance floor of q_data and q_samples, as a fraction of
                                   # each coordinate's time-averaged demo variance
    q_data_shrinkage: float = 0.0  # blend q_data's covariances with their diagonals (few demos)
    features: str = "state_control"  # discriminator features: [ξ_t, u_t] (eq. 5) or "state" ξ_t
    grad_clip: float = 10.0        # max gradient norm (0 disables)
    seed: int = 0

    def __post_init__(self):
        for name in ("n_dynamics", "n_samples", "resample_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected ≥ 1, got {getattr(self, name)}")
        if self.n_samples < 2:
            raise ValueError(f"n_samples: expected ≥ 2 to fit q_samples, got {self.n_samples}")
        if not 0.0 <= self.memory < 1.0:
            raise ValueError(f"memory: expected 0 ≤ memory < 1, got {self.memory}")
        time_scale(self.time_reduction, 1)  # validates: "sum", "mean" or a temperature > 0
        if self.features not in FEATURES:
            raise ValueError(f"features: expected one of {FEATURES}, got {self.features!r}")
        for name in ("learning_rate", "q_reg"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {getattr(self, name)}")
        if not 0.0 <= self.q_data_shrinkage <= 1.0:
            raise ValueError(f"q_data_shrinkage: expected 0 ≤ q_data_shrinkage ≤ 1, got {self.q_data_shrinkage}")
        if not (np.isfinite(self.grad_clip) and self.grad_clip >= 0):
            raise ValueError(f"grad_clip: expected a finite number ≥ 0 (0: off), got {self.grad_clip}")


class RobustTrainer(TrainingLoop):
    """Algorithm 1 as a trainer object.

    fit_q_data() fits q_data once on the demonstrations; each step() samples M trajectories for
    each of the L dynamics parameter sets, refits each q_samples^(j) on its samples (stochastic ML
    with memory) and takes one optimizer step on −log D_q. train() alternates steps until an
    iteration count or a wall-clock budget.
    """

    def __init__(self, policy, dynamics, initial_state, parameter_distribution, demos,
                 config: Algorithm1Config | None = None, generator=None, parameters=None):
        """generator: a generator with TrajectoryGenerator's interface (default: the compiled
        linear one for `dynamics`), e.g. EnsembleTrajectoryGenerator for learned dynamics.
        parameters: what the optimizer trains (default: the policy's). Algorithm 2's dynamics
        update is this trainer with `demos` the executions and `parameters` the ensemble's."""
        self.config = config or Algorithm1Config()
        self.demos = demos
        self.generator = generator or TrajectoryGenerator(policy, dynamics, initial_state, demos.n_steps)
        self.parameter_distribution = parameter_distribution
        self.parameters = list(policy.parameters() if parameters is None else parameters)
        self.optimizer = adam(self.parameters, self.config.learning_rate)
        # Separate streams for θ_f draws and rollout noise, both from the config's seed.
        self.rng = np.random.default_rng(self.config.seed)
        self.noise_rng = torch.Generator().manual_seed(self.config.seed)
        self.q_data: TimeGaussian | None = None
        self.q_samples: TimeGaussian | None = None
        self.params = None
        self.iteration = 0
        self.history: dict[str, list] = {"loss": [], "seconds": []}
        self.neural: NeuralDiscriminator | None = None
        self.fit_q_data()

    def enable_neural_discriminator(self, config=None) -> NeuralDiscriminator:
        """From now on the loss is −log D_q − log D_φ (eq. 8), D_φ a classifier of whole
        trajectories fed θ_f, trained a few steps per policy step; the policy's learning rate is
        scaled by config.policy_lr_scale (the paper's schedule: D_q alone first)."""
        from dataclasses import replace
        from ..discriminators import NeuralDiscriminatorConfig
        config = replace(config or NeuralDiscriminatorConfig(), seed=self.config.seed)  # varies with the run's seed
        self.neural = NeuralDiscriminator(self.demo_features(), parameter_dim=2, config=config)
        self.scale_learning_rate(config.policy_lr_scale)
        return self.neural

    @property
    def policy(self):
        return self.generator.policy

    @property
    def feature_blocks(self):
        """Widths of independently modelled feature groups (a generator's task spaces), or None."""
        return getattr(self.generator, "feature_blocks", None)

    def fit_q_data(self) -> TimeGaussian:
        z = self.demo_features()
        self.q_reg = relative_reg(z, self.config.q_reg)
        self.q_data = TimeGaussian.fit(z, reg=self.q_reg, shrinkage=self.config.q_data_shrinkage,
                                       blocks=self.feature_blocks)
        return self.q_data

    def features(self, trajectory):
        """The discriminator's per-step features z_t (T, D, N) from rollouts (T, n + d_u, N):
        the generator's own (task-space states) when it defines them, else config.features."""
        if hasattr(self.generator, "features"):
            return self.generator.features(trajectory)
        if self.config.features == "state":
            return trajectory[:, :self.generator.dynamics.state_dim]
        return trajectory

    def demo_features(self) -> np.ndarray:
        """The demonstrations' features, batch-major (n_demos, T, D)."""
        if hasattr(self.generator, "demo_features"):
            return self.generator.demo_features(self.demos)
        if self.config.features == "state":
            return self.demos.state
        return trajectory_features(self.demos.state, self.demos.control)

    def _draw_parameters(self) -> bool:
        """Redraw the L θ_f every `resample_every` iterations; True when they changed."""
        if self.params is None or self.iteration % self.config.resample_every == 0:
            new = self.parameter_distribution.sample(self.config.n_dynamics, self.rng)
            changed = new != self.params
            self.params = new
            return changed
        return False

    def train_discriminator(self, z, restart: bool = False) -> TimeGaussian:
        """Refit q_samples^(j) for every j on z (L, M, T, D) (detached): with memory while the
        θ_f^(j) stay the same, from scratch when they were redrawn (restart), so that each
        q_samples^(j) models the samples of its own dynamics rather than a blend of past ones."""
        z = z.detach()
        if self.q_samples is None or restart:
            self.q_samples = TimeGaussian.fit(z, reg=self.q_reg, blocks=self.feature_blocks)
        else:
            self.q_samples.update(z, self.config.memory)
        return self.q_samples

    def step(self) -> float:
        """One iteration of Algorithm 1; returns the generator loss."""
        cfg = self.config
        redrawn = self._draw_parameters()
        noise = self.generator.noise(cfg.n_dynamics, cfg.n_samples, self.noise_rng)
        trajectory = self.generator.rollout_time_major(self.params, noise)  # (T, n + d_u, L·M)
        if not torch.isfinite(trajectory).all():
            return self.reject_step("the rollouts diverged to non-finite states")
        z = self.features(trajectory)  # (T, D, L·M)
        T, D, N = z.shape
        z_groups = z.view(T, D, cfg.n_dynamics, cfg.n_samples)
        try:
            self.train_discriminator(z_groups.permute(2, 3, 0, 1), restart=redrawn)
        except np.linalg.LinAlgError:  # samples so spread (or collapsed) that no Gaussian fits them
            self.q_samples = None
            return self.reject_step("the samples' covariance is degenerate (the rollouts blew up or collapsed)")
        loss = fused_generator_loss(z_groups, self.q_data, self.q_samples, cfg.time_reduction)
        if self.neural is not None:
            samples = z.permute(2, 0, 1)  # (N, T, D), dynamics-major as the θ_f rows below
            theta = np.repeat(parameter_features(self.params), cfg.n_samples, axis=0)
            data = self.demo_features()
            try:
                self.neural.train_step(data, samples, theta[self.rng.integers(0, N, len(data))], theta)
            except FloatingPointError as exc:
                return self.reject_step(str(exc))
            loss = loss - self.neural.log_d(samples, theta).mean()
        return self.descend(loss, self.parameters, cfg.grad_clip)
