"""GAMP for a time-dependent product of eq.-15 experts over task spaces (the paper's painting,
section 4.1): behaviour cloning of the product, then Algorithm 1 with one Gaussian per step in
each task space (eq. 6)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..dynamics import DoubleIntegrator, DynamicsParameters, FixedParameterSets, GaussianInitialState
from ..policies import TimeProductOfPolicies
from .algorithm1 import Algorithm1Config, RobustTrainer
from .behaviour_cloning import fit_behaviour_cloning
from .generator import ProductTrajectoryGenerator


@dataclass
class TimeProductConfig:
    """Settings of build_time_product_trainer (defaults: measured on the painting task, 7 demos,
    joint space and two tool-pose spaces of the Panda at dt = 0.02 s)."""

    n_basis: int = 20
    kp_init: float = 50.0
    kp_max: float = 400.0             # bounds keep the discrete closed loop stable at dt = 0.02 s
    kv_max: float = 40.0
    full_noise: bool = False          # diagonal Σ_p(t): full factors overfit 7 demos (test BD ×2)
    bc_iterations: int = 300          # diagonal noise: 250–400 fit best (600 overfits the 7 demos)
    bc_learning_rate: float = 0.05
    n_samples: int = 28               # rollouts per iteration (four per demonstrated box pose)
    learning_rate: float = 0.001
    q_reg: float = 0.01
    q_data_shrinkage: float = 0.3
    # Per-space [y_p, ẏ_p, ÿ_p], ÿ_p = J_p u + J̇_p q̇ (eq. 7): the joint accelerations constrain the
    # feed-forward that states leave free (painting, 450 iterations, seeds 0 and 1: lower BD than
    # "state", [y_p, ẏ_p], in every column, docs/experiments.md).
    features: str = "state_control"
    # Eq. 8's per-step log-densities: averaged over the 225 steps ("mean"), summed ("sum") or a
    # temperature in steps (Algorithm1Config.time_reduction).
    time_reduction: str | float = "mean"
    compiled: bool = True             # the compiled rollout and adjoint (False: the torch graph)
    seed: int = 0

    def __post_init__(self):
        for name in ("n_basis", "n_samples"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name}: expected ≥ 2, got {getattr(self, name)}")
        for name in ("kp_init", "kp_max", "kv_max", "bc_learning_rate", "learning_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if self.bc_iterations < 0:
            raise ValueError(f"bc_iterations: expected ≥ 0, got {self.bc_iterations}")
        from .algorithm1 import FEATURES
        if self.features not in FEATURES:
            raise ValueError(f"features: expected one of {FEATURES}, got {self.features!r}")
        from ..discriminators.loss import time_scale
        time_scale(self.time_reduction, 1)  # validates: "sum", "mean" or a temperature > 0


def build_time_product_trainer(demos, task_maps, config: TimeProductConfig | None = None):
    """(trainer, BC negative log-likelihoods): the product of eq.-15 experts over `task_maps`
    initialized from the demos and fitted by behaviour cloning, then Algorithm 1 on a double
    integrator in the demos' coordinates (acceleration control), one context per rollout from
    the demos' contexts. trainer.policy is the policy; train it with trainer.train(...)."""
    cfg = config or TimeProductConfig()
    torch.manual_seed(cfg.seed)
    policy = TimeProductOfPolicies.from_demonstrations(task_maps, demos, n_basis=cfg.n_basis, kp_init=cfg.kp_init,
                                                       kp_max=cfg.kp_max, kv_max=cfg.kv_max,
                                                       full_noise=cfg.full_noise)
    nll = fit_behaviour_cloning(policy, demos, iterations=cfg.bc_iterations, learning_rate=cfg.bc_learning_rate)
    dynamics = DoubleIntegrator(demos.control_dim, demos.dt)
    initial = GaussianInitialState.fit(demos)
    generator = ProductTrajectoryGenerator(policy, dynamics, initial, demos.n_steps, demos.context,
                                           compiled=cfg.compiled, features=cfg.features)
    trainer = RobustTrainer(policy, dynamics, initial, FixedParameterSets([DynamicsParameters()]), demos,
                            Algorithm1Config(n_dynamics=1, n_samples=cfg.n_samples, learning_rate=cfg.learning_rate,
                                             q_reg=cfg.q_reg, q_data_shrinkage=cfg.q_data_shrinkage, seed=cfg.seed,
                                             time_reduction=cfg.time_reduction),
                            generator=generator)
    trainer.progress_label = "GAMP (time-dependent product)"
    return trainer, nll
