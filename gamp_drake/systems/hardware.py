"""The hardware-equivalent diagram: a policy commanding Cartesian forces at the pen tip of the
Panda MultibodyPlant (table, paper, optional box, point or hydroelastic contact), logged in the
Demonstrations layout, optionally shown and recorded in Meshcat."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.geometry import Meshcat, MeshcatVisualizer
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, ContactModel, MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import VectorLogSink

from ..data import Demonstrations, ExecutionRecord, executions_to_demonstrations  # noqa: F401 (re-exported)
from ..policies import LinearGaussianController
from .controllers import CartesianForceController, TaskSpaceState
from .panda import Q_REFERENCE, add_panda, add_scene_model, filter_self_collisions
from .diagrams import add_policy
from ..policies.time_feedback import latent_size
from .policy_system import FrozenPolicy, PolicySystem

PEN_TIP_RADIUS = 0.005
TABLE_OFFSET = 0.1  # table centre in front of the reference tip (m)
CONTACT_MODELS = {"point": ContactModel.kPoint, "hydroelastic": ContactModel.kHydroelasticWithFallback}


@dataclass
class HardwareDiagram:
    diagram: object
    plant: MultibodyPlant
    panda: object
    policy: PolicySystem
    state_log: VectorLogSink
    command_log: VectorLogSink
    visualizer: MeshcatVisualizer | None
    meshcat: Meshcat | None
    record_period: float
    table_height: float
    discriminator: object | None = None
    controller: object | None = None     # the CartesianForceController (its posture reference)
    disturbance: object | None = None    # the disturbance system, if any


def reference_tip_position() -> np.ndarray:
    """Pen-tip position at Q_REFERENCE (pointing down, about 0.46 m in front of the base)."""
    return np.array(_reference_tip_position())


@functools.lru_cache(maxsize=1)
def _reference_tip_position() -> tuple:
    # A constant of the model: built once per process, not at every diagram build.
    plant = MultibodyPlant(0.0)
    panda = add_panda(plant)
    plant.Finalize()
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, panda.model, Q_REFERENCE)
    return tuple(plant.CalcRelativeTransform(context, plant.world_frame(),
                                             panda.frames["pen_tip"]).translation())


def build_hardware_diagram(policy, duration: float, table_height: float | None = None,
                           contact: str = "point", box_pose: RigidTransform | None = None,
                           time_step: float = 1e-3, policy_period: float = 1e-3,
                           record_period: float = 0.01, meshcat: Meshcat | None = None,
                           force_controller: dict | None = None,
                           disturbance=None, discriminator=None,
                           noise_period: float | None = None) -> HardwareDiagram:
    """Policy (3-D tip force, ZOH at policy_period) → Cartesian force controller → Panda plant.

    The policy's exploration noise ε is drawn every `noise_period` (default: record_period, the
    time step of the demonstrations and of the torch models) and held in between, while the
    feedback runs every policy_period: the executions then sample the stochastic policy the models
    roll out. Noise redrawn every 1 ms would average out over a model step (√10 less spread at
    10 ms), and a model fitted to such executions would not describe the trained policy's noise.

    The table's surface is at `table_height` (default: where the pen tip touches it at
    Q_REFERENCE); a free 1 kg box is added at `box_pose` if given. disturbance: a system
    factory `f(plant, panda) → LeafSystem` whose output (a list of
    ExternallyAppliedSpatialForce) pushes the robot (e.g. PushDisturbance.factory(...)).
    discriminator: (q_data, q_samples) TimeGaussians over the tip state (one step per
    record_period): a DiscriminatorSystem monitors the run; run_hardware reports its log D_q.
    """
    if contact not in CONTACT_MODELS:
        raise ValueError(f"contact: expected one of {tuple(CONTACT_MODELS)}, got {contact!r}")
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step)
    panda = add_panda(plant)
    tip = reference_tip_position()
    if table_height is None:
        table_height = tip[2] - PEN_TIP_RADIUS
    # The table (0.6 m deep) starts 0.2 m in front of the reference tip: clear of the robot's
    # base links, which a table reaching under the robot would penetrate.
    add_scene_model(plant, "table", RigidTransform([tip[0] + TABLE_OFFSET, 0.0, table_height]))
    add_scene_model(plant, "paper", RigidTransform([tip[0], 0.0, table_height]))
    if box_pose is not None:
        add_scene_model(plant, "box", box_pose, weld=False)
    plant.set_contact_model(CONTACT_MODELS[contact])
    plant.Finalize()
    filter_self_collisions(plant, panda.model, scene_graph)
    for joint, q in zip(panda.joints, Q_REFERENCE):
        joint.set_default_angle(q)

    # The controllers' own model of the robot (no scene).
    model_plant = MultibodyPlant(0.0)
    model_panda = add_panda(model_plant)
    model_plant.Finalize()
    task_state = builder.AddNamedSystem(
        "task_state", TaskSpaceState(model_plant, model_panda.model, model_panda.frames["pen_tip"]))
    controller = builder.AddNamedSystem(
        "force_controller", CartesianForceController(model_plant, model_panda.model,
                                                     model_panda.frames["pen_tip"],
                                                     **(force_controller or {})))
    noise_period = record_period if noise_period is None else float(noise_period)
    if not noise_period >= policy_period:
        raise ValueError(f"noise_period: expected ≥ policy_period ({policy_period}), got {noise_period}")
    pol = add_policy(builder, policy, period=policy_period, duration=duration, noise_period=noise_period)
    robot_state = plant.get_state_output_port(panda.model)
    builder.Connect(robot_state, task_state.GetInputPort("robot_state"))
    builder.Connect(robot_state, controller.GetInputPort("robot_state"))
    builder.Connect(task_state.GetOutputPort("state"), pol.GetInputPort("state"))
    builder.Connect(pol.GetOutputPort("command"), controller.GetInputPort("force"))
    builder.Connect(controller.GetOutputPort("torque"), plant.get_actuation_input_port(panda.model))
    state_log = builder.AddNamedSystem("state_log", VectorLogSink(6, record_period))
    command_log = builder.AddNamedSystem("command_log", VectorLogSink(3, record_period))
    builder.Connect(task_state.GetOutputPort("state"), state_log.get_input_port())
    builder.Connect(pol.GetOutputPort("command"), command_log.get_input_port())
    monitor = None
    if discriminator is not None:
        from .discriminator_system import DiscriminatorSystem
        # The models say what they score: states [p, ṗ] (6), or states and force commands (9, eq. 5).
        features = {6: "state", 9: "state_control"}.get(discriminator[0].dim)
        if features is None:
            raise ValueError(f"discriminator: expected models of [p, ṗ] (6) or [p, ṗ, f] (9), got {discriminator[0].dim}")
        monitor = builder.AddNamedSystem("discriminator", DiscriminatorSystem(
            *discriminator, state_dim=6, control_dim=3, period=record_period, features=features))
        builder.Connect(task_state.GetOutputPort("state"), monitor.GetInputPort("state"))
        builder.Connect(pol.GetOutputPort("command"), monitor.GetInputPort("command"))
    push = None
    if disturbance is not None:
        push = builder.AddNamedSystem("disturbance", disturbance(plant, panda))
        builder.Connect(push.get_output_port(), plant.get_applied_spatial_force_input_port())
    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    diagram = builder.Build()
    diagram.set_name("hardware_equivalent")
    return HardwareDiagram(diagram, plant, panda, pol, state_log, command_log, visualizer, meshcat,
                           record_period, table_height, monitor, controller, push)


def run_hardware(hw: HardwareDiagram, duration: float, seed: int = 0,
                 record: bool = False, initial_positions=None,
                 max_joint_speed: float | None = None) -> ExecutionRecord:
    """Simulate `duration` seconds from Q_REFERENCE (or `initial_positions`) at rest; returns
    the logged execution. With a Meshcat visualizer and record=True, the run is recorded for
    playback/export. max_joint_speed (rad/s): stop the run when any joint exceeds it (an
    unstable execution); the record then ends early and has `stopped` set. A simulator failure
    stops it the same way, with the reason in `stopped`."""
    import time
    from pydrake.systems.framework import EventStatus
    simulator = Simulator(hw.diagram)
    context = simulator.get_mutable_context()
    hw.diagram.SetRandomContext(context, RandomGenerator(int(seed)))
    plant_context = hw.plant.GetMyMutableContextFromRoot(context)
    if initial_positions is not None:
        hw.plant.SetPositions(plant_context, hw.panda.model, np.asarray(initial_positions, float))
    if max_joint_speed is not None:
        def monitor(root_context):
            v = hw.plant.GetVelocities(hw.plant.GetMyContextFromRoot(root_context), hw.panda.model)
            if not np.all(np.isfinite(v)) or np.abs(v).max() > max_joint_speed:
                j = int(np.argmax(np.where(np.isfinite(v), np.abs(v), np.inf)))
                return EventStatus.ReachedTermination(
                    hw.diagram, f"joint speed limit exceeded (joint {j + 1} at {v[j]:.2f} rad/s)")
            return EventStatus.Succeeded()
        simulator.set_monitor(monitor)
    if hw.visualizer is not None and record:
        hw.visualizer.StartRecording()
    simulator.Initialize()
    start = time.perf_counter()
    stopped = None
    try:
        status = simulator.AdvanceTo(duration)
        if status.reason() == status.ReturnReason.kReachedTerminationCondition:
            stopped = f"{status.message()} at t = {context.get_time():.3f} s"
    except RuntimeError as exc:  # e.g. a failed discrete update: report, do not crash the loop
        stopped = f"simulator failure at t = {context.get_time():.3f} s: {exc}"
    wall = time.perf_counter() - start
    if hw.visualizer is not None and record:
        hw.visualizer.StopRecording()
        hw.visualizer.PublishRecording()
    states = hw.state_log.FindLog(context).data().T
    commands = hw.command_log.FindLog(context).data().T
    n = min(len(states), len(commands), int(round(duration / hw.record_period)))
    log_dq = None
    if hw.discriminator is not None:
        log_dq = float(hw.discriminator.GetOutputPort("log_densities").Eval(
            hw.discriminator.GetMyContextFromRoot(context))[2])
    return ExecutionRecord(states[:n], commands[:n], hw.record_period,
                           context.get_time() / max(wall, 1e-9), stopped, log_dq)


_RUN_DIAGRAMS: dict = {}  # this process's diagrams of HardwareRuns, reused across seeds
DIAGRAMS_KEPT = 4  # diagrams a process keeps per cache (the oldest goes first)


def remember(cache: dict, key, diagram):
    """Keep a built diagram in a process's cache of at most DIAGRAMS_KEPT; returns it."""
    while len(cache) >= DIAGRAMS_KEPT:
        cache.pop(next(iter(cache)))
    cache[key] = diagram
    return diagram


@dataclass(frozen=True)
class HardwareRuns:
    """Runs of one policy on the hardware-equivalent diagram from Q_REFERENCE, one per seed (the
    policy's noise): what workers receive (the policy as its numpy table), each building the
    diagram once. Called with a seed."""

    policy: FrozenPolicy
    duration: float
    contact: str = "point"

    def __call__(self, seed):
        key = (self.policy.duration, self.contact, self.policy.state_dim, self.policy.control_dim,
               latent_size(self.policy))
        hw = _RUN_DIAGRAMS.get(key)
        if hw is None:
            hw = remember(_RUN_DIAGRAMS, key, build_hardware_diagram(self.policy, self.policy.duration,
                                                                     contact=self.contact))
        else:
            hw.policy.set_policy(self.policy)
        return run_hardware(hw, self.duration, seed=int(seed))


def run_hardware_many(policy, seeds, duration: float, policy_duration: float | None = None,
                      contact: str = "point", executor=None, time_limit: float | None = 300.0) -> list:
    """run_hardware of `policy` (tabulated over policy_duration, default `duration`) once per
    seed, on an executor (gamp_drake.parallel; an int: a local pool of that many processes;
    default 2); a run that fails or exceeds time_limit comes back stopped, with the reason."""
    from ..parallel import TaskFailure, as_executor
    if contact not in CONTACT_MODELS:
        raise ValueError(f"contact: expected one of {tuple(CONTACT_MODELS)}, got {contact!r}")
    table = FrozenPolicy(policy, 1e-3, duration if policy_duration is None else float(policy_duration))
    results = as_executor(executor).map(HardwareRuns(table, float(duration), contact), [int(s) for s in seeds],
                                        time_limit=time_limit, desc="runs")
    return [ExecutionRecord.failed(r.message) if isinstance(r, TaskFailure) else r for r in results]


def scripted_letter_policy(positions, dt: float, center, height: float, kp: float = 2000.0,
                           kv: float = 90.0, press: float = 2.0, mass: float = 2.0):
    """A deterministic task-space PD tracker drawing a 2-D path (n, 2) on the table plane:
    u = K_p (p* − p) + K_v (ṗ* − ṗ) + m p̈* − press ẑ, as a LinearGaussianController (S = 0)."""
    positions = np.asarray(positions, float)
    T = len(positions)
    target = np.column_stack([positions + np.asarray(center, float)[:2], np.full(T, height)])
    vel = np.gradient(target, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    K = np.tile(np.hstack([kp * np.eye(3), kv * np.eye(3)]), (T, 1, 1))
    k = kp * target + kv * vel + mass * acc - np.array([0.0, 0.0, press])
    return LinearGaussianController(K, k, np.zeros((T, 3, 3)), name="scripted_letter"), target
