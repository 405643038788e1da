"""Metrics: MSE of means and Bhattacharyya distance between demonstrations and samples; MAE to the
closest demonstration and divergence of rollouts."""

from .distribution import (DEFAULT_BD_REG, bhattacharyya_distance, bhattacharyya_per_step,
                           distribution_metrics, gaussian_per_step, mse_of_means)
from .environments import evaluate_in_environments
from .trajectory import diverged, mae_to_closest

__all__ = ["DEFAULT_BD_REG", "bhattacharyya_distance", "bhattacharyya_per_step",
           "distribution_metrics", "gaussian_per_step", "mse_of_means", "diverged", "evaluate_in_environments",
           "mae_to_closest"]
