"""Diagram builders: the model diagram (policy + learned dynamics) and its runner."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common import RandomDistribution, RandomGenerator
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, RandomSource

from .policy_system import LearnedDynamicsSystem, PolicySystem


class NoiseReplay(LeafSystem):
    """Outputs a given noise sequence, sample k on [k·period, (k+1)·period): feeds a diagram
    the exact noise of a torch rollout (a pure function of time, no hidden state)."""

    def __init__(self, samples, period: float):
        super().__init__()
        self.samples = np.asarray(samples, float)
        self.period = float(period)
        self.DeclareVectorOutputPort("noise", self.samples.shape[1], self._calc)

    def _calc(self, context, output: BasicVector):
        k = min(int(context.get_time() / self.period + 1e-9), len(self.samples) - 1)
        output.SetFromVector(self.samples[k])


#: How often a trajectory latent's RandomSource redraws: never within a run (the policy reads
#: only the draw it latched at initialization).
LATENT_REDRAW_PERIOD = 1e9

#: The shortest command and noise periods add_policy accepts, and the longest policy table.
MIN_PERIOD = 1e-6
MAX_TABLE_STEPS = 1e7


def add_policy(builder: DiagramBuilder, model, *, deterministic: bool = False, start_time: float = 0.0,
               period: float | None = None, noise_period: float | None = None, context=None,
               duration: float | None = None, noise=None, name: str = "policy") -> PolicySystem:
    """Add a trained model's policy to the user's `builder`, with its exploration noise source;
    returns the PolicySystem (input port `state`, output port `command`; connect them to the
    plant). In the style of the manipulation course's Add… helpers.

    deterministic: feed zero noise (the mean motion) instead of a RandomSource.
    start_time: the context time at which the movement starts (its phase is counted from it).
    period: None — the command is computed from the current state whenever the plant reads it
    (for discrete plants at the model's dt, which hold it over their step, or continuous plants);
    a number — the command is refreshed every `period` seconds and held (zero-order hold).
    noise_period: how long each exploration-noise draw is held (default: the model's dt, the
    step at which the policy's noise was trained; redrawn faster it would average out).
    context: a constant context (e.g. an object pose) for policies that take one; leave None
    to connect the `context` input port yourself.
    model: a GampModel, or a bare policy (give `duration`, the movement's length, where the
    policy has none; its noise is then held 10 ms by default).
    noise: a given standard-normal sequence (n, d_u), sample k held on [k, k + 1) · noise_period,
    instead of the RandomSource (to replay a torch rollout's noise); for a policy with a
    trajectory latent, (n, d_u + n_latent) as in RolloutNoise.policy, the latent w in the last
    columns (read from the first row).
    A policy with a trajectory latent gets a second source, `{name}_latent` (a RandomSource, zero
    when deterministic), which the policy latches when the simulator initializes: one w per run.
    Seed a run with `diagram.SetRandomContext(context, RandomGenerator(seed))`, then
    `simulator.Initialize()`.
    """
    if not isinstance(builder, DiagramBuilder):
        raise TypeError(f"builder: expected a pydrake DiagramBuilder, got {type(builder).__name__}")
    if not isinstance(name, str) or not name:
        raise ValueError(f"name: expected a non-empty string, got {name!r}")
    taken = {system.get_name() for system in builder.GetSystems()}
    for system_name in (name, f"{name}_noise", f"{name}_latent", f"{name}_context"):
        if system_name in taken:
            raise ValueError(f"name: the builder already has a system named {system_name!r}; give add_policy "
                             "another name")
    policy, dt, model_duration = _policy_timing(model)
    duration = model_duration if duration is None else float(duration)
    noise_period = dt if noise_period is None else noise_period
    for label, value in (("period", period), ("noise_period", noise_period), ("start_time", start_time)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float, np.floating))
                                  or not np.isfinite(value)):
            raise ValueError(f"{label}: expected a finite number of seconds, got {value!r}")
    for label, value in (("period", period), ("noise_period", noise_period)):
        if value is not None and value < MIN_PERIOD:
            raise ValueError(f"{label}: expected ≥ {MIN_PERIOD:g} s, got {value!r}")
    if duration is not None and period is not None and duration / period > MAX_TABLE_STEPS:
        raise ValueError(f"period: {period} s tabulates {duration / period:.3g} steps of the policy; expected "
                         f"≤ {MAX_TABLE_STEPS:g} (a longer period)")
    hold = period is not None
    system = PolicySystem(policy, period=period if hold else dt, duration=duration, hold=hold, start_time=start_time)
    noise, latent = _split_latent(system, noise, "noise")  # checked before the builder changes
    builder.AddNamedSystem(name, system)
    du = system.noise_port.size()
    if deterministic:
        source = ConstantVectorSource(np.zeros(du))
    elif noise is not None:
        source = NoiseReplay(noise, noise_period)
    else:
        source = RandomSource(RandomDistribution.kGaussian, du, noise_period)
    noise_system = builder.AddNamedSystem(f"{name}_noise", source)
    builder.Connect(noise_system.get_output_port(), system.noise_port)
    _connect_latent(builder, system, f"{name}_latent", False if deterministic else latent)
    if context is not None:
        if system.context_port is None:
            raise ValueError("context: this policy takes no context")
        source = builder.AddNamedSystem(f"{name}_context", ConstantVectorSource(np.asarray(context, float)))
        builder.Connect(source.get_output_port(), system.context_port)
    return system


def _split_latent(system: PolicySystem, sequence, label: str):
    """A given noise sequence (n, d_u [+ n_latent]) → its per-step part and the latent (or None)."""
    if sequence is None:
        return None, None
    sequence = np.asarray(sequence, float)
    du = system.noise_port.size()
    dw = 0 if system.latent_port is None else system.latent_port.size()
    if sequence.ndim != 2 or sequence.shape[1] != du + dw or len(sequence) == 0:
        raise ValueError(f"{label}: expected a (n, {du + dw}) standard-normal sequence (the per-step noise"
                         f"{f' and the {dw} latent columns' if dw else ''}), got shape {sequence.shape}")
    if not np.all(np.isfinite(sequence)):
        raise ValueError(f"{label}: expected finite values")
    if dw and not np.array_equal(sequence[:, du:], np.broadcast_to(sequence[0, du:], (len(sequence), dw))):
        raise ValueError(f"{label}: the latent columns (the last {dw}) must hold one draw, the same in every row")
    return sequence[:, :du], (sequence[0, du:] if dw else None)


def _connect_latent(builder: DiagramBuilder, system: PolicySystem, name: str, latent) -> None:
    """Feed a policy's trajectory latent: the given w, else a RandomSource (drawn by
    SetRandomContext, latched by the policy at initialization); nothing for other policies.
    `latent` False: zero (the mean motion)."""
    if system.latent_port is None:
        return
    dw = system.latent_port.size()
    if latent is False:
        source = ConstantVectorSource(np.zeros(dw))
    elif latent is not None:
        source = ConstantVectorSource(np.asarray(latent, float))
    else:  # the policy latches its first draw; a long period spares the redraws nobody reads
        source = RandomSource(RandomDistribution.kGaussian, dw, LATENT_REDRAW_PERIOD)
    builder.Connect(builder.AddNamedSystem(name, source).get_output_port(), system.latent_port)


def _policy_timing(model):
    """(policy, dt, duration) of a GampModel, or of a bare policy (its own duration, dt 10 ms)."""
    if hasattr(model, "policy") and hasattr(model, "demos"):
        return model.policy, model.dt, model.time_span
    return model, 0.01, getattr(model, "duration", None)


@dataclass
class ModelDiagram:
    diagram: Diagram
    policy: PolicySystem
    dynamics: LearnedDynamicsSystem
    dt: float


def build_model_diagram(policy, dynamics, initial_state, force_noise_std=0.0,
                        policy_noise=None, force_noise=None, context=None) -> ModelDiagram:
    """PolicySystem (no hold: the discrete model holds the command over its step) driving a
    LearnedDynamicsSystem at the model's dt. Noise comes from RandomSources (seed the run with
    `diagram.SetRandomContext`), or from given sequences (T, d_u) to replay a torch rollout
    (policy_noise (T, d_u + n_latent) for a policy with a trajectory latent, as in
    RolloutNoise.policy).
    context: the policy's context vector (e.g. an object pose), fed by a constant source."""
    builder = DiagramBuilder()
    du = dynamics.control_dim
    pol = builder.AddNamedSystem("policy", PolicySystem(policy, period=dynamics.dt, hold=False))
    dyn = builder.AddNamedSystem("dynamics", LearnedDynamicsSystem(dynamics, initial_state, force_noise_std))

    def source(name, sequence):
        if sequence is None:
            return builder.AddNamedSystem(name, RandomSource(RandomDistribution.kGaussian, du, dynamics.dt))
        return builder.AddNamedSystem(name, NoiseReplay(sequence, dynamics.dt))
    policy_noise, latent = _split_latent(pol, policy_noise, "policy_noise")
    builder.Connect(source("policy_noise", policy_noise).get_output_port(), pol.GetInputPort("noise"))
    builder.Connect(source("force_noise", force_noise).get_output_port(), dyn.GetInputPort("force_noise"))
    # Added last: the other sources' draws for a seed do not depend on whether the policy has one.
    _connect_latent(builder, pol, "policy_latent", latent)
    builder.Connect(dyn.GetOutputPort("state"), pol.GetInputPort("state"))
    builder.Connect(pol.GetOutputPort("command"), dyn.GetInputPort("command"))
    if pol.context_port is not None:
        if context is None:
            raise ValueError("context: this policy takes a context (e.g. the object pose); give one")
        source = builder.AddNamedSystem("context", ConstantVectorSource(np.asarray(context, float)))
        builder.Connect(source.get_output_port(), pol.context_port)
    return ModelDiagram(builder.Build(), pol, dyn, dynamics.dt)


def run_model_diagram(model: ModelDiagram, n_steps: int, seed: int = 0, initial_state=None):
    """Simulate n_steps; returns states (n_steps, n) and commands (n_steps, d_u) at the steps,
    in the Demonstrations layout of one demo."""
    simulator = Simulator(model.diagram)
    context = simulator.get_mutable_context()
    model.diagram.SetRandomContext(context, RandomGenerator(int(seed)))
    dyn_context = model.dynamics.GetMyContextFromRoot(context)
    if initial_state is not None:
        model.dynamics.set_initial_state(dyn_context, initial_state)
    pol_context = model.policy.GetMyContextFromRoot(context)
    states, commands = [], []
    simulator.Initialize()
    for k in range(n_steps):
        # After AdvanceTo(t_k) the updates at t_k are pending: the state is ξ_k.
        if k > 0:
            simulator.AdvanceTo(k * model.dt)
        states.append(model.dynamics.GetOutputPort("state").Eval(dyn_context).copy())
        commands.append(model.policy.GetOutputPort("command").Eval(pol_context).copy())
    return np.array(states), np.array(commands)
