"""A runtime monitor of how demonstration-like an execution is: the close-to-optimal
discriminator's log-densities accumulated over the run."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem

from ..discriminators import TimeGaussian
from ..discriminators.loss import time_scale


class DiscriminatorSystem(LeafSystem):
    """Consumes `state` (ξ) and `command` (u); every `period` (the models' step) it adds the
    step's log q_data and log q_samples of z_t = [ξ_t, u_t] (or ξ_t with features="state") to its
    discrete state. Output `log_densities` = [Σ log q_data, Σ log q_samples, log D_q], with
    log D_q = a − logaddexp(a, b) on the time-averaged (time_reduction="mean") or summed
    log-densities so far.
    """

    def __init__(self, q_data: TimeGaussian, q_samples: TimeGaussian, state_dim: int,
                 control_dim: int, period: float, features: str = "state_control",
                 time_reduction: str = "mean"):
        super().__init__()
        time_scale(time_reduction, 1)  # validated before any run
        self.features, self.time_reduction = features, time_reduction
        self.set_models(q_data, q_samples)
        self.state_port = self.DeclareVectorInputPort("state", state_dim)
        self.command_port = self.DeclareVectorInputPort("command", control_dim)
        # [Σ log q_data, Σ log q_samples, number of steps]
        self._sums = self.DeclareDiscreteState(3)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareVectorOutputPort("log_densities", 3, self._output, {self.xd_ticket()})

    def set_models(self, q_data: TimeGaussian, q_samples: TimeGaussian) -> None:
        """Monitor with other q_data, q_samples (between runs of a built diagram)."""
        if q_data.batched or q_samples.batched:
            raise ValueError("q_data/q_samples: expected unbatched models (one per run)")
        if hasattr(self, "n_steps") and q_data.n_steps != self.n_steps:
            raise ValueError(f"q_data: expected {self.n_steps} steps, as the diagram's, got {q_data.n_steps}")
        self.models = [(m._mean[:, 0], m._precision[:, 0], m._const[:, 0]) for m in (q_data, q_samples)]
        self.n_steps = q_data.n_steps

    def _update(self, context, discrete_state):
        sums = context.get_discrete_state(self._sums).get_value().copy()
        k = int(sums[2])
        if k >= self.n_steps:
            return
        z = self.state_port.Eval(context)
        if self.features == "state_control":
            z = np.concatenate([z, self.command_port.Eval(context)])
        for i, (mean, precision, const) in enumerate(self.models):
            d = z - mean[k]
            sums[i] += const[k] - 0.5 * d @ precision[k] @ d
        sums[2] = k + 1
        discrete_state.set_value(sums)

    def _output(self, context, output):
        sum_data, sum_samples, n = context.get_discrete_state(self._sums).get_value()
        if n == 0:
            output.SetFromVector([0.0, 0.0, 0.0])
            return
        scale = time_scale(self.time_reduction, int(n))
        a, b = scale * sum_data, scale * sum_samples
        output.SetFromVector([sum_data, sum_samples, a - np.logaddexp(a, b)])
