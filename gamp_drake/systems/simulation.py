"""A trained model run in Drake: on a point mass (a discrete LinearSystem under a zero-order
hold at the model's dt) or on the hardware-equivalent Panda, with Meshcat recordings."""

from __future__ import annotations

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.geometry import Meshcat, MeshcatAnimation, Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LinearSystem, VectorLogSink

from ..data import ExecutionRecord
from ..dynamics import DoubleIntegrator
from .diagrams import add_policy
from .visualization import draw_trace, frame_camera


def add_point_mass(builder: DiagramBuilder, dim: int, dt: float, mass: float = 1.0, name: str = "point_mass"):
    """A point mass in `dim` dimensions (state [x, ẋ], input: force) as a discrete LinearSystem,
    exactly discretized under a zero-order hold over dt (the model's double integrator)."""
    nominal = DoubleIntegrator(dim, dt, mass)
    return builder.AddNamedSystem(name, LinearSystem(nominal.A, nominal.B, np.eye(2 * dim),
                                                     np.zeros((2 * dim, dim)), time_period=dt))


class PointMassRunner:
    """A built diagram: the model's policy (add_policy) driving a point mass of `mass` kg, with
    the state and command logged at the model's dt. run(seed, initial_state) → one execution.
    context: the object pose of a policy that takes one (a constant source)."""

    def __init__(self, model, mass: float | None = None, deterministic: bool = False, context=None):
        self.model = model
        dim = model.control_dim
        mass = float(model.dynamics.mass if mass is None else mass)
        builder = DiagramBuilder()
        self.plant = add_point_mass(builder, dim, model.dt, mass)
        if model.context_dim and context is None:
            raise ValueError(f"context: this model's policy takes an object pose (width {model.context_dim})")
        self.policy = add_policy(builder, model, deterministic=deterministic, context=context)
        builder.Connect(self.plant.get_output_port(), self.policy.GetInputPort("state"))
        builder.Connect(self.policy.GetOutputPort("command"), self.plant.get_input_port())
        self.state_log = builder.AddNamedSystem("state_log", VectorLogSink(2 * dim, model.dt))
        self.command_log = builder.AddNamedSystem("command_log", VectorLogSink(dim, model.dt))
        builder.Connect(self.plant.get_output_port(), self.state_log.get_input_port())
        builder.Connect(self.policy.GetOutputPort("command"), self.command_log.get_input_port())
        self.diagram = builder.Build()
        self.diagram.set_name("point_mass_policy")

    def run(self, seed: int, initial_state) -> ExecutionRecord:
        simulator = Simulator(self.diagram)
        context = simulator.get_mutable_context()
        self.diagram.SetRandomContext(context, RandomGenerator(int(seed)))
        self.plant.GetMyMutableContextFromRoot(context).SetDiscreteState(np.asarray(initial_state, float))
        simulator.Initialize()
        T, dt = self.model.n_steps, self.model.dt
        stopped = None
        try:
            simulator.AdvanceTo((T - 1) * dt + 0.5 * dt)
        except RuntimeError as exc:  # a diverging closed loop (PolicySystem's non-finite check)
            stopped = f"simulation failed at t = {context.get_time():.3f} s: {exc}"
        states = self.state_log.FindLog(context).data().T[:T]
        commands = self.command_log.FindLog(context).data().T[:T]
        n = min(len(states), len(commands))
        return ExecutionRecord(states[:n], commands[:n], dt, float("nan"), stopped)


def point_mass_executor(mass: float | None = None):
    """`execute(model, n, seed)` for gamp_drake.refine: n executions of the model's policy on a
    Drake point mass of `mass` kg (default: the model's) from starts drawn from the model's
    p(ξ1) with `seed`."""
    def execute_on_point_mass(model, n, seed):
        runner = PointMassRunner(model, mass)
        starts = model.sample(n, seed, deterministic=False)[0][:, 0]
        return [runner.run(int(seed) + i, x0) for i, x0 in enumerate(starts)]
    return execute_on_point_mass


def record_point_mass(meshcat: Meshcat, demos, executions, dt: float, radius: float = 0.01) -> None:
    """Meshcat scene of point-mass executions: the demonstrations (grey), the executions'
    paths (blue) and a sphere per execution moving along it (an animation), camera framed on
    them. Coordinates beyond the third are not shown; 1- and 2-D tasks lie in the z = 0 plane."""
    lift = lambda p: np.pad(p[..., :3], [(0, 0)] * (p.ndim - 1) + [(0, max(0, 3 - p.shape[-1]))])
    demo_pos = lift(demos.positions)
    for i, path in enumerate(demo_pos):
        draw_trace(meshcat, f"demos/{i}", path, rgba=(0.55, 0.55, 0.55, 1.0), width=2.0)
    animation = MeshcatAnimation(1.0 / dt)
    points = [demo_pos.reshape(-1, 3)]
    for i, record in enumerate(executions):
        path = lift(record.state[:, :record.state.shape[1] // 2])
        points.append(path)
        draw_trace(meshcat, f"executions/{i}", path, rgba=(0.1, 0.3, 0.9, 1.0))
        meshcat.SetObject(f"/masses/{i}", Sphere(radius), Rgba(0.9, 0.3, 0.1, 1.0))
        for k, p in enumerate(path):
            animation.SetTransform(k, f"/masses/{i}", RigidTransform(p))
    meshcat.SetAnimation(animation)
    frame_camera(meshcat, np.concatenate(points))
