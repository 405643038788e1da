"""Gaussian policies: time-dependent feedback (eq. 15), per-step linear-Gaussian controllers."""

from .basis import NormalizedGaussianBasis, phase_of_steps
from .linear_gaussian import LinearGaussianController
from .mlp import MLPGaussianPolicy, MLPSnapshot
from .product import (CONTROL_MODES, GaussianExpert, control_map, product_log_prob,
                      product_of_experts, sample_product)
from .task_product import ProductOfPolicies, TimeProductOfPolicies, TimeProductSnapshot
from .time_feedback import TimeFeedbackPolicy

__all__ = ["NormalizedGaussianBasis", "phase_of_steps", "LinearGaussianController", "MLPGaussianPolicy", "MLPSnapshot",
           "CONTROL_MODES", "GaussianExpert", "control_map", "ProductOfPolicies", "product_log_prob", "product_of_experts", "sample_product",
           "TimeFeedbackPolicy", "TimeProductOfPolicies", "TimeProductSnapshot"]
