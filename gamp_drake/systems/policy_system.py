"""Drake LeafSystems for gamp_drake policies and dynamics models."""

from __future__ import annotations

import inspect

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ..dynamics.parameters import per_axis_std
from ..policies.time_feedback import latent_size


class FrozenPolicy:
    """A policy's numpy table at one (period, duration), standing in for the policy wherever it
    travels to other processes (executor workers): PolicySystem takes it like the policy, and
    what is pickled is arrays and configs, never torch modules."""

    def __init__(self, policy, period: float, duration: float | None):
        source = getattr(policy, "snapshot", None)
        if source is None:
            raise TypeError(f"policy: {type(policy).__name__} has no snapshot(period, duration)")
        self.period, self.duration = float(period), duration
        self.table = source(self.period, duration)
        self.state_dim, self.control_dim = self.table.state_dim, self.table.control_dim
        self.context_dim = getattr(self.table, "context_dim", 0)
        self.latent_dim = latent_size(self.table)

    def snapshot(self, period: float, duration: float | None = None):
        if float(period) != self.period or (duration is not None and duration != self.duration):
            raise ValueError(f"period/duration: this frozen policy was tabulated at {self.period} s over "
                             f"{self.duration} s, not {period} s over {duration} s")
        return self.table


class PolicySystem(LeafSystem):
    """A gamp_drake policy as a Drake system.

    .. pydrake_system::

        name: PolicySystem
        input_ports:
        - state
        - noise
        - latent (policies with a trajectory latent)
        - context (policies that take one)
        output_ports:
        - command

    Inputs: `state` (ξ), `noise` (standard normal, d_u; feed it from a RandomSource and seed runs
    with SetRandomContext, or a zero source for the mean motion), `latent` (standard normal,
    n_latent, held for the whole movement: one draw per run) for policies with a trajectory
    latent, and `context` (e.g. an object pose) for policies that take one. Output: `command` (u). With `hold=True` (for continuous
    plants) the command is a discrete state refreshed every `period` (zero-order hold); with
    `hold=False` (for discrete-time plants that hold the command themselves) it is computed
    directly from the inputs. The movement's phase is counted from `start_time`: a policy
    started in a context at t0 = start_time plays its first step then.
    The policy runs as its own numpy snapshot (`policy.snapshot(period, duration)`), taken at
    construction; a non-finite state or command raises an error naming the time.
    """

    def __init__(self, policy, period: float = 1e-3, duration: float | None = None,
                 hold: bool = True, start_time: float = 0.0):
        super().__init__()
        if not (np.isfinite(period) and period > 0):
            raise ValueError(f"period: expected > 0 seconds, got {period}")
        if not np.isfinite(start_time):
            raise ValueError(f"start_time: expected a finite time, got {start_time}")
        self.period, self.hold, self.duration = float(period), bool(hold), duration
        self.start_time = float(start_time)
        self.snapshot = self._snapshot(policy)
        n, du = self.snapshot.state_dim, self.snapshot.control_dim
        self.state_port = self.DeclareVectorInputPort("state", n)
        self.noise_port = self.DeclareVectorInputPort("noise", du)
        latent_dim = latent_size(self.snapshot)
        self.latent_port = self.DeclareVectorInputPort("latent", latent_dim) if latent_dim else None
        context_dim = getattr(self.snapshot, "context_dim", 0)
        self.context_port = (self.DeclareVectorInputPort("context", context_dim) if context_dim
                             else None)
        if hold:
            self._command = self.DeclareDiscreteState(du)
            # Offset by start_time: the first refresh falls on the movement's first step.
            self.DeclarePeriodicDiscreteUpdateEvent(self.period, self.start_time % self.period, self._update)
            self.DeclareStateOutputPort("command", self._command)
        else:
            self.DeclareVectorOutputPort("command", du, self._calc_command)
        if latent_dim:
            # Latched once, when the simulator initializes: a RandomSource redraws at t = 0 (its
            # first periodic event), which would give the first step another latent than the rest.
            # NaN until then (and after SetRandomContext): the port's own value stands in, so that
            # a context evaluated outside a simulator, or rerun without Initialize(), gets a draw.
            self._latent = self.DeclareDiscreteState(np.full(latent_dim, np.nan))
            self.DeclareInitializationDiscreteUpdateEvent(self._latch_latent)

    def _snapshot(self, policy):
        snapshot = getattr(policy, "snapshot", None)
        if snapshot is None:
            raise TypeError(f"policy: {type(policy).__name__} has no snapshot(period, duration)")
        return snapshot(self.period, self.duration)

    def set_policy(self, policy) -> None:
        """Swap the policy between runs of a built diagram (e.g. one sampled trajectory tracker
        per execution); it must have the same state, command and context sizes."""
        snapshot = self._snapshot(policy)
        old = self.snapshot
        sizes = lambda s: (s.state_dim, s.control_dim, getattr(s, "context_dim", 0), latent_size(s))
        if sizes(snapshot) != sizes(old):
            raise ValueError("policy: expected the same state, command, context and latent sizes as the diagram's")
        self.snapshot = snapshot

    def _evaluate(self, context) -> np.ndarray:
        extra = () if self.context_port is None else (self.context_port.Eval(context),)
        state = self.state_port.Eval(context)
        noise = self.noise_port.Eval(context)
        if self.latent_port is not None:
            latent = context.get_discrete_state(self._latent).get_value()
            if not np.all(np.isfinite(latent)):  # not latched: a context outside a simulator
                latent = self.latent_port.Eval(context)
            noise = np.concatenate([noise, latent])
        command = self.snapshot(context.get_time() - self.start_time, state, noise, *extra)
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(command))):
            raise RuntimeError(f"PolicySystem: non-finite state or command at t = {context.get_time():.4g} s "
                               f"(the closed loop diverged)")
        return command

    def _update(self, context, discrete_state):
        discrete_state.get_mutable_vector(self._command).SetFromVector(self._evaluate(context))

    def _latch_latent(self, context, discrete_state):
        latent = self.latent_port.Eval(context)
        if not np.all(np.isfinite(latent)):
            raise RuntimeError("PolicySystem: non-finite trajectory latent at initialization")
        discrete_state.get_mutable_vector(self._latent).SetFromVector(latent)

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
