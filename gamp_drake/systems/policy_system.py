"""Drake LeafSystems for gamp_drake policies and dynamics models."""

from __future__ import annotations

import inspect

import numpy as np
import torch
from pydrake.systems.framework import BasicVector, LeafSystem

from ..dynamics.parameters import per_axis_std
from ..policies import (LinearGaussianController, MLPGaussianPolicy, ProductOfPolicies,
                        TimeFeedbackPolicy, TimeProductOfPolicies)


class LinearGaussianSnapshot:
    """Numpy snapshot of a time-dependent linear-Gaussian policy u = −K(t) ξ + k(t) + S(t) ε,
    tabulated at the update times t_j = j · period (one table lookup per step)."""

    def __init__(self, policy, period: float, duration: float):
        n_steps = int(round(duration / period)) + 1
        times = np.arange(n_steps) * period
        with torch.no_grad():
            if isinstance(policy, TimeFeedbackPolicy):
                K, k, S = policy.linear_gaussian(policy.phase(times))
            elif isinstance(policy, LinearGaussianController):
                K, k, S = policy.linear_gaussian(np.clip(times / duration, 0.0, 1.0))
            else:
                raise TypeError(f"policy: no snapshot for {type(policy).__name__}")
        self.K, self.k, self.S = (np.ascontiguousarray(x.numpy()) for x in (K, k, S))
        self.period = float(period)
        self.state_dim, self.control_dim = self.K.shape[2], self.K.shape[1]

    def index(self, time: float) -> int:
        return min(int(time / self.period + 1e-9), len(self.k) - 1)

    def __call__(self, time: float, state, noise) -> np.ndarray:
        j = self.index(time)
        return self.k[j] - self.K[j] @ state + self.S[j] @ noise


class PolicySystem(LeafSystem):
    """A gamp_drake policy as a Drake system.

    Inputs: `state` (ξ), `noise` (standard normal, d_u; feed it from a RandomSource and seed runs
    with SetRandomContext), and `context` (e.g. an object pose) for policies that take one.
    Output: `command` (u). With `hold=True` (for continuous plants) the
    command is a discrete state refreshed every `period` (zero-order hold); with `hold=False`
    (for discrete-time models that hold the command themselves) it is computed directly from
    the inputs. The policy runs as a numpy snapshot taken at construction.
    """

    def __init__(self, policy, period: float = 1e-3, duration: float | None = None,
                 hold: bool = True):
        super().__init__()
        self.period, self.hold, self.duration = float(period), bool(hold), duration
        self.snapshot = self._snapshot(policy)
        n, du = self.snapshot.state_dim, self.snapshot.control_dim
        self.state_port = self.DeclareVectorInputPort("state", n)
        self.noise_port = self.DeclareVectorInputPort("noise", du)
        context_dim = getattr(self.snapshot, "context_dim", 0)
        self.context_port = (self.DeclareVectorInputPort("context", context_dim) if context_dim
                             else None)
        if hold:
            self._command = self.DeclareDiscreteState(du)
            self.DeclarePeriodicDiscreteUpdateEvent(self.period, 0.0, self._update)
            self.DeclareStateOutputPort("command", self._command)
        else:
            self.DeclareVectorOutputPort("command", du, self._calc_command)

    def _snapshot(self, policy):
        if isinstance(policy, (MLPGaussianPolicy, ProductOfPolicies)):
            return policy.snapshot()  # time-independent
        if isinstance(policy, TimeProductOfPolicies):
            return policy.snapshot(self.period, self.duration)
        duration = self.duration if self.duration is not None else getattr(policy, "duration", None)
        if duration is None:
            raise ValueError("duration: give the movement's duration for this policy")
        return LinearGaussianSnapshot(policy, self.period, duration)

    def set_policy(self, policy) -> None:
        """Swap the policy between runs of a built diagram (e.g. one sampled trajectory tracker
        per execution); it must have the same state, command and context sizes."""
        snapshot = self._snapshot(policy)
        old = self.snapshot
        if (snapshot.state_dim, snapshot.control_dim, getattr(snapshot, "context_dim", 0)) != \
                (old.state_dim, old.control_dim, getattr(old, "context_dim", 0)):
            raise ValueError("policy: expected the same state, command and context sizes as the diagram's")
        self.snapshot = snapshot

    def _evaluate(self, context) -> np.ndarray:
        extra = () if self.context_port is None else (self.context_port.Eval(context),)
        return self.snapshot(context.get_time(), self.state_port.Eval(context),
                             self.noise_port.Eval(context), *extra)

    def _update(self, context, discrete_state):
        discrete_state.set_value(self._evaluate(context))

    def _calc_command(self, context, output: BasicVector):
        output.SetFromVector(self._evaluate(context))


class LearnedDynamicsSystem(LeafSystem):
    """A gamp_drake dynamics model as a discrete-time system, usable in place of the plant.

    ξ_{k+1} = model.step(ξ_k, u_k + σ_f ⊙ η_k) every `period`; inputs `command` (u) and
    `force_noise` (η, standard normal; optional, zero when unconnected); output `state`.
    A model whose step takes a `command` (a learned ensemble member,
    PerturbedPointMassEnsemble.snapshot(j)) gets u there: its perturbation reads the command,
    not the noisy force, as in the torch rollouts.
    """

    def __init__(self, dynamics, initial_state, force_noise_std=0.0):
        super().__init__()
        self.dynamics = dynamics
        du = dynamics.control_dim
        # σ_f: one std for every axis, or one per axis (a learned ensemble member's).
        self.force_noise_std = per_axis_std(force_noise_std, du)
        self.command_port = self.DeclareVectorInputPort("command", du)
        self.noise_port = self.DeclareVectorInputPort("force_noise", du)
        self._state = self.DeclareDiscreteState(np.asarray(initial_state, float))
        self.DeclarePeriodicDiscreteUpdateEvent(dynamics.dt, 0.0, self._update)
        self.DeclareStateOutputPort("state", self._state)
        self._takes_command = "command" in inspect.signature(dynamics.step).parameters

    def set_initial_state(self, context, state) -> None:
        context.SetDiscreteState(self._state, np.asarray(state, float))

    def _update(self, context, discrete_state):
        command = self.command_port.Eval(context)
        force = command
        if self.force_noise_std.any() and self.noise_port.HasValue(context):
            force = command + self.force_noise_std * self.noise_port.Eval(context)
        xi = context.get_discrete_state(self._state).get_value()
        if self._takes_command:
            discrete_state.set_value(self.dynamics.step(xi, force, command=command))
        else:
            discrete_state.set_value(self.dynamics.step(xi, force))
