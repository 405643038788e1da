"""Metrics: MSE of means and Bhattacharyya distance between demonstrations and samples."""

from .distribution import (DEFAULT_BD_REG, bhattacharyya_distance, bhattacharyya_per_step,
                           distribution_metrics, gaussian_per_step, mse_of_means)

__all__ = ["DEFAULT_BD_REG", "bhattacharyya_distance", "bhattacharyya_per_step",
           "distribution_metrics", "gaussian_per_step", "mse_of_means"]
