"""Batched torch dynamics models, dynamics parameters θ_f and their distributions, rollouts."""

from .double_integrator import DoubleIntegrator, GaussianInitialState, SimpleIntegrator
from .kinematic_rollout import kinematic_rollout_supports, rollout_kinematic_product
from .policy_rollout import compiled_rollout_supports, rollout_compiled
from .ensemble import EnsembleMemberSnapshot, PerturbedPointMassEnsemble
from .parameters import (DynamicsParameters, FixedParameterSets, UniformParameterDistribution,
                         distribution_from_dict, stack_parameters)
from .rollout import (LinearGaussianRollout, RolloutNoise, batch_major, rollout_linear_gaussian,
                      rollout_policy, split_trajectory)

__all__ = ["DoubleIntegrator", "SimpleIntegrator", "compiled_rollout_supports", "rollout_compiled",
           "kinematic_rollout_supports", "rollout_kinematic_product", "EnsembleMemberSnapshot", "GaussianInitialState", "PerturbedPointMassEnsemble", "DynamicsParameters", "FixedParameterSets",
           "UniformParameterDistribution", "distribution_from_dict", "stack_parameters",
           "LinearGaussianRollout", "RolloutNoise", "batch_major", "rollout_linear_gaussian",
           "split_trajectory", "rollout_policy"]
