"""Executions on the hardware-equivalent diagram for Algorithm 2: random arm configurations for a
given tip position (the hidden variable), external pushes, and many executions on an executor."""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.solvers import Solve
from pydrake.systems.framework import LeafSystem

from ..data import ExecutionRecord
from ..parallel import TaskFailure, as_executor
from .hardware import build_hardware_diagram, remember, run_hardware
from ..policies.time_feedback import latent_size
from .policy_system import FrozenPolicy
from .panda import Q_LOWER, Q_REFERENCE, Q_UPPER, VELOCITY_LIMIT, add_panda

PEN_DOWN = RotationMatrix(RollPitchYaw(np.pi, 0.0, 0.0))


def arm_configuration_for_tip(position, rng: np.random.Generator, spread: float = 0.3,
                              plant_and_panda=None) -> np.ndarray:
    """A joint configuration with the pen tip at `position`, pointing down, drawn at random
    among the solutions: IK (SNOPT) closest to Q_REFERENCE + N(0, spread²) (within the joint
    limits). The configuration sets the task-space inertia the policy does not observe."""
    if plant_and_panda is None:
        plant = MultibodyPlant(0.0)
        panda = add_panda(plant)
        plant.Finalize()
    else:
        plant, panda = plant_and_panda
    target = np.asarray(position, float)
    for attempt in range(5):
        ik = InverseKinematics(plant, with_joint_limits=True)
        ik.AddPositionConstraint(panda.frames["pen_tip"], np.zeros(3), plant.world_frame(),
                                 target - 1e-5, target + 1e-5)
        ik.AddOrientationConstraint(panda.frames["pen_tip"], RotationMatrix(), plant.world_frame(),
                                    PEN_DOWN, 0.01)
        seed_q = np.clip(Q_REFERENCE + spread * rng.standard_normal(7), Q_LOWER + 0.05, Q_UPPER - 0.05)
        prog, q = ik.get_mutable_prog(), ik.q()
        prog.AddQuadraticErrorCost(np.eye(7), seed_q, q)
        prog.SetInitialGuess(q, seed_q)
        result = Solve(prog)
        if result.is_success():
            return result.GetSolution(q)
    raise RuntimeError(f"position: no arm configuration reaches the tip position {target}")


class PushDisturbance(LeafSystem):
    """Short external pushes on a body: `n_pushes` forces of `magnitude` N lasting `duration` s,
    at times uniform in [0.1, horizon − duration] s and in uniformly random horizontal-ish
    directions, drawn from `seed` at construction or by reseed (the output is a function of
    time)."""

    def __init__(self, body_index, horizon: float, seed: int, n_pushes: int = 2,
                 magnitude: float = 10.0, duration: float = 0.2):
        super().__init__()
        self.body_index, self.duration = body_index, float(duration)
        self.horizon, self.n_pushes, self.magnitude = float(horizon), int(n_pushes), float(magnitude)
        self.reseed(seed)
        self.DeclareAbstractOutputPort("spatial_forces",
                                       lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]),
                                       self._calc)

    def reseed(self, seed: int) -> None:
        """Draw the pushes of `seed` (between runs of a built diagram)."""
        rng = np.random.default_rng(seed)
        self.starts = np.sort(rng.uniform(0.1, max(self.horizon - self.duration, 0.11), self.n_pushes))
        d = rng.standard_normal((self.n_pushes, 3)) * np.array([1.0, 1.0, 0.3])
        self.forces = self.magnitude * d / np.linalg.norm(d, axis=1, keepdims=True)

    @staticmethod
    def factory(horizon: float, seed: int, body: str = "panda_hand", **kwargs):
        return lambda plant, panda: PushDisturbance(plant.GetBodyByName(body, panda.model).index(),
                                                    horizon, seed, **kwargs)

    def force_at(self, t: float) -> np.ndarray:
        active = (t >= self.starts) & (t < self.starts + self.duration)
        return self.forces[active].sum(0) if active.any() else np.zeros(3)

    def _calc(self, context, output):
        f = ExternallyAppliedSpatialForce()
        f.body_index = self.body_index
        f.F_Bq_W = SpatialForce(np.zeros(3), self.force_at(context.get_time()))
        output.set_value([f])


@dataclass
class ExecutionSetup:
    """What every execution of one environment shares."""

    environment: str = "free"         # free | push | obstacle | paper (same scene; the letter on it)
    duration: float = 2.0
    contact: str = "point"
    box_pose: tuple | None = None     # (x, y, z, yaw) of the free box (obstacle)
    push: dict = field(default_factory=lambda: {"n_pushes": 2, "magnitude": 10.0, "duration": 0.2})
    configuration_spread: float = 0.3
    max_joint_speed: float = float(2.0 * np.max(VELOCITY_LIMIT))

    def __post_init__(self):
        if self.environment not in ("free", "push", "obstacle", "paper"):
            raise ValueError(f"environment: expected free, push, obstacle or paper, got {self.environment!r}")
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration: expected a finite number of seconds > 0, got {self.duration!r}")
        if not (np.isfinite(self.configuration_spread) and self.configuration_spread >= 0):
            raise ValueError(f"configuration_spread: expected a finite number ≥ 0, got {self.configuration_spread!r}")


POLICY_PERIOD = 1e-3  # the policy's feedback period on the hardware diagram (s)
PUSH_SEED_OFFSET = 7919  # the pushes' seed: the execution's seed + this (apart from the noise's)

#: This process's hardware diagrams, one per execution setting: executions in a worker (or in a
#: loop) rebuild nothing but the simulator; the policy, posture, pushes and monitor are set per run.
_DIAGRAMS: dict = {}


def _diagram_key(policy, setup: ExecutionSetup, discriminator) -> str:
    """What a built diagram fixes: the setup, the policy's sizes, the monitor's horizon and width."""
    sizes = (getattr(policy, "state_dim", None), getattr(policy, "control_dim", None),
             getattr(policy, "context_dim", 0), latent_size(policy))
    horizon = None if discriminator is None else (discriminator[0].n_steps, discriminator[0].dim)
    return repr((sorted(asdict(setup).items()), sizes, horizon))


def _hardware(policy, setup: ExecutionSetup, q0, seed: int, discriminator):
    key = _diagram_key(policy, setup, discriminator)
    hw = _DIAGRAMS.get(key)
    if hw is None:
        return remember(_DIAGRAMS, key, _build_execution_diagram(policy, setup, q0, seed, discriminator, meshcat=None))
    hw.policy.set_policy(policy)
    hw.controller.set_posture_reference(q0)
    if hw.disturbance is not None:
        hw.disturbance.reseed(seed + PUSH_SEED_OFFSET)
    if discriminator is not None:
        hw.discriminator.set_models(*discriminator)
    return hw


def _build_execution_diagram(policy, setup: ExecutionSetup, q0, seed: int, discriminator, meshcat):
    box = None
    if setup.box_pose is not None:
        x, y, z, yaw = setup.box_pose
        box = RigidTransform(RollPitchYaw(0.0, 0.0, yaw), [x, y, z])
    disturbance = (PushDisturbance.factory(setup.duration, seed + PUSH_SEED_OFFSET, **setup.push)
                   if setup.environment == "push" else None)
    return build_hardware_diagram(policy, setup.duration, contact=setup.contact, box_pose=box, meshcat=meshcat,
                                  force_controller={"q_ref": q0}, disturbance=disturbance,
                                  discriminator=discriminator, policy_period=POLICY_PERIOD)


def execute(policy, initial_position, seed: int, setup: ExecutionSetup, meshcat=None,
            discriminator=None):
    """One execution from the tip at `initial_position` (at rest), in a random arm
    configuration; returns (ExecutionRecord, joint configuration). discriminator: (q_data,
    q_samples) to monitor the run (ExecutionRecord.log_dq). Without meshcat, the diagram built
    for the same setup in this process is reused (the results are those of a fresh build)."""
    rng = np.random.default_rng(seed)
    q0 = arm_configuration_for_tip(initial_position, rng, setup.configuration_spread, _ik_plant())
    if meshcat is None:
        hw = _hardware(policy, setup, q0, seed, discriminator)
    else:
        hw = _build_execution_diagram(policy, setup, q0, seed, discriminator, meshcat)
    record = run_hardware(hw, setup.duration, seed=seed, record=meshcat is not None, initial_positions=q0,
                          max_joint_speed=setup.max_joint_speed)
    return record, q0


@functools.lru_cache(maxsize=1)
def _ik_plant():
    plant = MultibodyPlant(0.0)
    panda = add_panda(plant)
    plant.Finalize()
    return plant, panda


@dataclass(frozen=True)
class ExecutionJob:
    """What every execution of one call shares, shipped once to each worker: the policy as its
    numpy table (a FrozenPolicy, not a torch module), the setup and the monitor's models. Called
    with (initial tip position, seed)."""

    policy: FrozenPolicy
    setup: ExecutionSetup
    discriminator: tuple | None = None

    def __call__(self, item):
        position, seed = item
        record, _ = execute(self.policy, position, int(seed), self.setup, discriminator=self.discriminator)
        return record


def execute_many(policy, initial_positions, seeds, setup: ExecutionSetup, executor=None,
                 discriminator=None, time_limit: float | None = 300.0):
    """Executions from each initial tip position on an executor (gamp_drake.parallel; an int: a
    local pool of that many processes; default 2, one per core). The policy travels as its numpy
    table. An execution that fails or exceeds `time_limit` wall-clock seconds (a 2 s execution
    takes about 1 s here) comes back stopped, with the reason."""
    job = ExecutionJob(FrozenPolicy(policy, POLICY_PERIOD, setup.duration), setup, discriminator)
    items = [(np.asarray(p, float), int(s)) for p, s in zip(initial_positions, seeds)]
    results = as_executor(executor).map(job, items, time_limit=time_limit, desc="executions")
    return [ExecutionRecord.failed(r.message) if isinstance(r, TaskFailure) else r for r in results]


def panda_executor(setup: ExecutionSetup | None = None, executor=None):
    """`execute(model, n, seed, starts=None, discriminator=None)` for gamp_drake.refine on the
    hardware-equivalent Panda: n executions of the model's policy (a 3-D pen-tip force policy)
    from `starts` (tip positions; default: the starts of demonstrations picked with `seed`),
    each in a random arm configuration, on `executor` (see execute_many), seeded seed, seed + 1, …; a
    discriminator (q_data, q_samples) monitors the runs (ExecutionRecord.log_dq). Stopped
    executions come back with `stopped` set."""
    setup = setup or ExecutionSetup()

    def execute_on_panda(model, n, seed, starts=None, discriminator=None):
        if model.control_dim != 3:
            raise ValueError(f"model: the Panda executes 3-D pen-tip force policies, got {model.control_dim}-D "
                             "(place 2-D demos in the drawing plane: gamp-drake import --plane panda)")
        if starts is None:
            picks = np.random.default_rng(seed).integers(0, model.demos.n_demos, n)
            starts = model.demos.state[picks, 0, :3]
        # Each execution lasts the movement (the model's n_steps at its dt).
        timed = replace(setup, duration=max(setup.duration, model.n_steps * model.dt))
        return execute_many(model.policy, starts, int(seed) + np.arange(n), timed, executor=executor,
                            discriminator=discriminator)
    return execute_on_panda
