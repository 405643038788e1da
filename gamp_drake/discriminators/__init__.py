"""Close-to-optimal discriminators D_q = q_data / (q_data + q_samples)."""

from .gmm import BatchedGMM, kmeans
from .loss import TIME_REDUCTIONS, generator_loss, log_discriminator
from .neural import NeuralDiscriminator, NeuralDiscriminatorConfig, TrajectoryClassifier, parameter_features
from .time_gaussian import TimeGaussian, fused_generator_loss, relative_reg, trajectory_features

__all__ = ["BatchedGMM", "kmeans", "NeuralDiscriminator", "NeuralDiscriminatorConfig", "TrajectoryClassifier",
           "parameter_features", "TIME_REDUCTIONS", "generator_loss", "log_discriminator", "TimeGaussian", "fused_generator_loss", "relative_reg",
           "trajectory_features"]
