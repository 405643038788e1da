"""The painting scene (paper, section 4.1) as a hardware-equivalent diagram: the Panda with a brush,
a fixed paint container and a box held still at a context pose, on a table; a policy commanding
joint accelerations (ZOH at its period) through the inverse-dynamics controller."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
from pydrake.geometry import MeshcatVisualizer
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink

from ..data.painting import CONTAINER_XY, DT, TABLE_HEIGHT
from ..gaussian import bhattacharyya
from ..parallel import TaskFailure, as_executor
from ..taskspaces import IdentityMap, KinematicChain, PoseMap
from .controllers import JointAccelerationController
from .diagrams import add_policy
from .hardware import HardwareDiagram, run_hardware
from .policy_system import FrozenPolicy
from .panda import Q_LOWER, Q_REFERENCE, Q_UPPER, VELOCITY_LIMIT, add_panda, add_scene_model, filter_self_collisions

TABLE_CENTRE = (0.5, 0.0)  # the 0.6 × 0.8 m table under the container and the box
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # the tool's z axis pointing down: the rotation-vector origin


def add_brush(plant: MultibodyPlant, panda) -> None:
    """Weld models/brush.sdf to the tool at the pen tip (its bristles end there)."""
    add_scene_model(plant, "brush", parent=panda.frames["pen_tip"])


def painting_task_maps():
    """Joint space, the tool pose in the world, the tool pose in the box frame."""
    plant = MultibodyPlant(0.0)
    panda = add_panda(plant)
    add_brush(plant, panda)
    plant.Finalize()
    chain = KinematicChain(plant, panda.frames["pen_tip"])
    return [IdentityMap(7), PoseMap(chain, TOOL_DOWN), PoseMap(chain, TOOL_DOWN, in_object_frame=True)]


@functools.lru_cache(maxsize=1)
def _box_pose_map():
    # Built once per process: the metric runs for every context of every method.
    return painting_task_maps()[2]


def final_box_poses(states, contexts) -> np.ndarray:
    """Final tool pose in the box frame [p, rotation vector] (n, 6) of [q, q̇] trajectories
    (n, T, 14) with their contexts (n, 12)."""
    q = torch.as_tensor(np.asarray(states)[:, -1, :7].copy())
    with torch.no_grad():
        return _box_pose_map()(q, torch.as_tensor(np.asarray(contexts, float))).numpy()


def final_pose_bd(reference, samples, reg) -> float:
    """Bhattacharyya distance between Gaussians (biased covariance + diag(reg)) of final poses."""
    reg = np.repeat(np.asarray(reg, float), 3)
    fit = lambda x: (x.mean(0), np.cov(x, rowvar=False, bias=True) + np.diag(reg))
    return float(bhattacharyya(*fit(np.asarray(reference)), *fit(np.asarray(samples))))


def box_transform(context) -> RigidTransform:
    """The box pose of a 12-D context [p, row-major R]."""
    c = np.asarray(context, float)
    return RigidTransform(RotationMatrix(c[3:].reshape(3, 3)), c[:3])


def build_painting_diagram(policy, context, duration: float, policy_period: float = DT,
                           time_step: float = 2e-3, record_period: float = DT,
                           meshcat=None, policy_noise=None) -> HardwareDiagram:
    """Policy (q̈ command, ZOH at policy_period) → JointAccelerationController (inverse dynamics
    of the robot-and-brush model) → Panda plant in the painting scene with the box at `context`
    (a discrete plant at time_step: 2 ms halves the cost of 1 ms; in a 4.5 s execution with the
    same noise the final tool position moved by 0.02 mm between 2, 1 and 0.5 ms).

    policy: a TimeProductOfPolicies (its context input fed the box pose), or a joint-space
    LinearGaussianController / TimeFeedbackPolicy (e.g. a ProMP tracker). Logs [q, q̇] (14) and
    q̈ commands (7) every record_period, the Demonstrations layout of the painting demos.
    policy_noise: a given (n_updates, 7) standard-normal sequence instead of the RandomSource
    (to replay a torch rollout's noise).
    """
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step)
    panda = add_panda(plant)
    add_brush(plant, panda)
    add_scene_model(plant, "table", RigidTransform([*TABLE_CENTRE, TABLE_HEIGHT]))
    add_scene_model(plant, "paint_container", RigidTransform([*CONTAINER_XY, TABLE_HEIGHT]))
    add_scene_model(plant, "box", box_transform(context))  # held still, as by another robot
    plant.Finalize()
    filter_self_collisions(plant, panda.model, scene_graph)
    for joint, q in zip(panda.joints, Q_REFERENCE):
        joint.set_default_angle(q)

    model_plant = MultibodyPlant(0.0)  # the controller's model: robot and brush, no scene
    model_panda = add_panda(model_plant)
    add_brush(model_plant, model_panda)
    model_plant.Finalize()
    controller = builder.AddNamedSystem("inverse_dynamics", JointAccelerationController(model_plant, model_panda.model))
    pol = add_policy(builder, policy, period=policy_period, duration=duration, noise_period=policy_period,
                     noise=policy_noise)
    robot_state = plant.get_state_output_port(panda.model)
    builder.Connect(robot_state, controller.GetInputPort("robot_state"))
    builder.Connect(robot_state, pol.GetInputPort("state"))
    if pol.context_port is not None:
        source = builder.AddNamedSystem("box_pose", ConstantVectorSource(np.asarray(context, float)))
        builder.Connect(source.get_output_port(), pol.context_port)
    builder.Connect(pol.GetOutputPort("command"), controller.GetInputPort("acceleration"))
    builder.Connect(controller.GetOutputPort("torque"), plant.get_actuation_input_port(panda.model))
    state_log = builder.AddNamedSystem("state_log", VectorLogSink(14, record_period))
    command_log = builder.AddNamedSystem("command_log", VectorLogSink(7, record_period))
    builder.Connect(robot_state, state_log.get_input_port())
    builder.Connect(pol.GetOutputPort("command"), command_log.get_input_port())
    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    diagram = builder.Build()
    diagram.set_name("painting_hardware_equivalent")
    return HardwareDiagram(diagram, plant, panda, pol, state_log, command_log, visualizer, meshcat,
                           record_period, TABLE_HEIGHT)


@dataclass
class PaintingExecution:
    """One execution: [q, q̇] (T, 14), q̈ commands (T, 7); `failure` names why it does not count
    as a complete execution within the robot's limits (None when it does)."""

    state: np.ndarray
    control: np.ndarray
    failure: str | None


def joint_limit_violation(state, margin: float = 1e-3) -> str | None:
    """The first joint that leaves its position limits in a logged [q, q̇] (T, 14), or None."""
    q = np.asarray(state)[:, :7]
    below, above = q < Q_LOWER - margin, q > Q_UPPER + margin
    for name, hit in (("lower", below), ("upper", above)):
        if hit.any():
            t, j = np.argwhere(hit)[0]
            return f"joint {j + 1} left its {name} limit at step {t}"
    return None


def execute_painting(policy, context, seeds, duration: float, initial_positions=None,
                     meshcat=None, policy_noise=None) -> list[PaintingExecution]:
    """Executions at the box pose `context`, one per seed (the policy's noise), from
    initial_positions (default Q_REFERENCE) at rest, in one diagram. `policy` may be a list, one
    per execution (e.g. trackers of sampled trajectories), swapped into the diagram in turn.
    Runs faster than twice the velocity limit are stopped (unstable); that, a simulator failure
    and leaving the joint limits are reported in `failure`. With meshcat, the first execution
    is recorded. policy_noise: see build_painting_diagram."""
    policies = list(policy) if isinstance(policy, (list, tuple)) else None
    if policies is not None and len(policies) != len(seeds):
        raise ValueError(f"policy: expected one policy per seed ({len(seeds)}), got {len(policies)}")
    hw = build_painting_diagram(policies[0] if policies else policy, context, duration, meshcat=meshcat,
                                policy_noise=policy_noise)
    n_expected = int(round(duration / hw.record_period))
    out = []
    for i, seed in enumerate(seeds):
        if policies is not None and i > 0:
            hw.policy.set_policy(policies[i])
        record = run_hardware(hw, duration, seed=int(seed), record=meshcat is not None and i == 0,
                              initial_positions=Q_REFERENCE if initial_positions is None else initial_positions,
                              max_joint_speed=float(2.0 * VELOCITY_LIMIT.max()))
        failure = record.stopped or joint_limit_violation(record.state)
        if failure is None and len(record.state) < n_expected:
            failure = f"the log ended after {len(record.state)} of {n_expected} steps"
        out.append(PaintingExecution(record.state, record.control, failure))
    return out


@dataclass(frozen=True)
class PaintingJob:
    """What the painting executions of one call share, shipped once to each worker: the
    distinct policies as numpy tables (FrozenPolicy), the duration and the start. Called with
    (policy index or one index per seed, context, seeds)."""

    policies: tuple
    duration: float
    initial_positions: np.ndarray | None = None

    def __call__(self, item):
        which, context, seeds = item
        policy = [self.policies[i] for i in which] if isinstance(which, list) else self.policies[which]
        return execute_painting(policy, context, seeds, self.duration, self.initial_positions)


def execute_painting_many(policies, contexts, seeds, duration: float, initial_positions=None,
                          executor=None, time_limit: float | None = 900.0) -> list[list[PaintingExecution]]:
    """execute_painting at each context, with its policy (or list of policies, one per seed) and
    its seeds, the contexts spread over an executor (gamp_drake.parallel; an int: a local pool
    of that many processes; default 2, one per core); each distinct policy travels once, as its
    numpy table. A context whose executions fail or exceed `time_limit` wall-clock seconds (ten
    executions take about 20 s here) comes back as failed executions, with the reason."""
    tables, index_of = [], {}

    def index(policy):
        if id(policy) not in index_of:
            index_of[id(policy)] = len(tables)
            tables.append(FrozenPolicy(policy, DT, duration))
        return index_of[id(policy)]
    items = [([index(q) for q in p] if isinstance(p, (list, tuple)) else index(p), np.asarray(c, float), list(s))
             for p, c, s in zip(policies, contexts, seeds)]
    job = PaintingJob(tuple(tables), float(duration),
                      None if initial_positions is None else np.asarray(initial_positions, float))
    results = as_executor(executor).map(job, items, time_limit=time_limit, desc="painting")
    return [r if not isinstance(r, TaskFailure) else
            [PaintingExecution(np.zeros((0, 14)), np.zeros((0, 7)), f"execution failed: {r.message}") for _ in item[2]]
            for r, item in zip(results, items)]
