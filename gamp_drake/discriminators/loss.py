"""The generator loss of Algorithm 1 with the close-to-optimal discriminator D_q."""

from __future__ import annotations

import numpy as np
import torch

TIME_REDUCTIONS = ("sum", "mean")


def time_scale(time_reduction, n_steps: int) -> float:
    """The factor on Σ_t log N(z_t) that gives log q(τ): "sum" 1 (eq. 8 as written), "mean"
    1/T (a temperature of T on D_q's log-ratio), a number τ > 0: 1/τ (a temperature of τ)."""
    if time_reduction == "sum":
        return 1.0
    if time_reduction == "mean":
        return 1.0 / n_steps
    if isinstance(time_reduction, (int, float, np.integer, np.floating)) and not isinstance(time_reduction, bool) \
            and np.isfinite(time_reduction) and time_reduction > 0:
        return 1.0 / float(time_reduction)
    raise ValueError(f"time_reduction: expected one of {TIME_REDUCTIONS} or a temperature > 0 (steps), "
                     f"got {time_reduction!r}")


def log_discriminator(log_q_data, log_q_samples):
    """log D_q = log q_data − log(q_data + q_samples), computed with logaddexp."""
    return log_q_data - torch.logaddexp(log_q_data, log_q_samples)


def generator_loss(log_q_data_steps, log_q_samples_steps, time_reduction: str = "mean",
                   time_axis: int = -1):
    """Mean over trajectories of −log D_q = −log q_data + log(q_data + q_samples).

    Inputs are per-step log-densities with time on `time_axis`. time_reduction:
      "sum":  the exact eq.: log q(τ) = Σ_t log N(z_t). On 200-step products the log-ratio
              log q_data − log q_samples reaches hundreds, D_q saturates at 0 or 1 and the
              gradient of the samples that the discriminator already accepts vanishes;
      "mean": log-densities averaged over time (a temperature of T on the ratio,
              D_q = σ((log q_data − log q_samples)/T)); the ratio stays O(1), so every sample
              keeps a gradient. Same fixed point (q_samples = q_data gives D_q = ½ everywhere),
              better conditioned.
    """
    scale = time_scale(time_reduction, log_q_data_steps.shape[time_axis])
    a, b = scale * log_q_data_steps.sum(time_axis), scale * log_q_samples_steps.sum(time_axis)
    return -log_discriminator(a, b).mean()


def reduce_time(log_q_steps: np.ndarray, time_reduction, time_axis: int = 0) -> np.ndarray:
    return time_scale(time_reduction, log_q_steps.shape[time_axis]) * log_q_steps.sum(time_axis)


def generator_loss_and_step_weights(log_q_data_steps, log_q_samples_steps,
                                    time_reduction: str = "mean", time_axis: int = 0):
    """Numpy closed form of generator_loss and of its derivatives (same shapes as the inputs).

    With a, b the time-reduced log-densities of n trajectories and s = σ(b − a):
    loss = mean(−a + logaddexp(a, b)), ∂loss/∂a = −s/n, ∂loss/∂b = s/n, then spread over the
    steps (÷T for "mean"). Used by fused discriminator kernels that bypass autograd.
    """
    a = reduce_time(log_q_data_steps, time_reduction, time_axis)
    b = reduce_time(log_q_samples_steps, time_reduction, time_axis)
    loss = float(np.mean(-a + np.logaddexp(a, b)))
    s = 0.5 * (1.0 + np.tanh(0.5 * (b - a)))  # σ(b − a) without overflow
    per_step = time_scale(time_reduction, log_q_data_steps.shape[time_axis])
    w_samples = np.expand_dims(s * (per_step / a.size), time_axis)
    w_samples = np.ascontiguousarray(np.broadcast_to(w_samples, log_q_data_steps.shape))
    return loss, -w_samples, w_samples
