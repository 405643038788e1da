"""Gaussian policies: time-dependent feedback (eq. 15), per-step linear-Gaussian controllers."""

from .basis import NormalizedGaussianBasis, phase_of_steps
from .linear_gaussian import LinearGaussianController
from .mlp import MLPGaussianPolicy, MLPSnapshot
from .time_feedback import TimeFeedbackPolicy

__all__ = ["NormalizedGaussianBasis", "phase_of_steps", "LinearGaussianController", "MLPGaussianPolicy", "MLPSnapshot",
           "TimeFeedbackPolicy"]
