"""Gaussian policies (time-dependent feedback, eq. 15) and their basis functions."""

from .basis import NormalizedGaussianBasis, phase_of_steps
from .time_feedback import TimeFeedbackPolicy

__all__ = ["NormalizedGaussianBasis", "phase_of_steps", "TimeFeedbackPolicy"]
