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
    `diagram.SetRandomContext`), or from given sequences (T, d_u) to replay a torch rollout.
    context: the policy's context vector (e.g. an object pose), fed by a constant source."""
    builder = DiagramBuilder()
    du = dynamics.control_dim
    pol = builder.AddNamedSystem("policy", PolicySystem(policy, period=dynamics.dt, hold=False))
    dyn = builder.AddNamedSystem("dynamics", LearnedDynamicsSystem(dynamics, initial_state, force_noise_std))

    def source(name, sequence):
        if sequence is None:
            return builder.AddNamedSystem(name, RandomSource(RandomDistribution.kGaussian, du, dynamics.dt))
        return builder.AddNamedSystem(name, NoiseReplay(sequence, dynamics.dt))
    builder.Connect(source("policy_noise", policy_noise).get_output_port(), pol.GetInputPort("noise"))
    builder.Connect(source("force_noise", force_noise).get_output_port(), dyn.GetInputPort("force_noise"))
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
