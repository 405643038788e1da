"""Controllers that turn a policy's command into Panda joint torques (the paper's appendix table
of equivalences: force control and acceleration control), and the task-space state of a frame."""

from __future__ import annotations

import numpy as np
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import BasicVector, LeafSystem

from .panda import Q_REFERENCE, TORQUE_LIMIT


class _PlantKinematics:
    """A private context of the controller's plant: a model of the robot alone (no scene), so
    its state, Jacobian columns and gravity vector are the robot's."""

    def __init__(self, plant, model, frame):
        self.plant, self.model, self.frame = plant, model, frame
        self.context = plant.CreateDefaultContext()
        self.nq = plant.num_positions(model)
        if plant.num_positions() != self.nq:
            raise ValueError("plant: give the controller a plant holding the robot alone")

    def set(self, robot_state):
        self.plant.SetPositionsAndVelocities(self.context, self.model, robot_state)

    def pose(self):
        return self.plant.CalcRelativeTransform(self.context, self.plant.world_frame(), self.frame)

    def jacobian(self):
        """(6, nq) [ω; v] of the frame origin in the world, columns of this model's joints."""
        return self.plant.CalcJacobianSpatialVelocity(self.context, JacobianWrtVariable.kV,
                                                      self.frame, np.zeros(3),
                                                      self.plant.world_frame(),
                                                      self.plant.world_frame())


class TaskSpaceState(LeafSystem):
    """ξ = [p, ṗ] of a frame (e.g. the pen tip) from the robot state [q, v]."""

    def __init__(self, plant, model, frame):
        super().__init__()
        self.kin = _PlantKinematics(plant, model, frame)
        n = 2 * self.kin.nq
        self.robot_state_port = self.DeclareVectorInputPort("robot_state", n)
        self.DeclareVectorOutputPort("state", 6, self._calc)

    def _calc(self, context, output: BasicVector):
        x = self.robot_state_port.Eval(context)
        self.kin.set(x)
        p = self.kin.pose().translation()
        v = self.kin.jacobian()[3:] @ x[self.kin.nq:]
        output.SetFromVector(np.concatenate([p, v]))


def force_scale(tau_rest, tau_force, limit) -> float:
    """The largest α ∈ [0, 1] with |tau_rest + α tau_force| ≤ limit on every joint (0 where
    tau_rest alone is already at a limit in the force's direction)."""
    room = np.where(tau_force > 0, limit - tau_rest, -limit - tau_rest)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = np.where(tau_force != 0, room / tau_force, np.inf)
    return float(np.clip(ratios.min(initial=1.0), 0.0, 1.0))


class CartesianForceController(LeafSystem):
    """τ = α J_vᵀ f + g(q) + J_ωᵀ (K_o e_R − D_o ω) + N (K_n (q_ref − q) − D_n q̇) within the
    torque limits (g: the torque that cancels gravity).

    A Cartesian force f at the frame leaves orientation and the arm's null space free, so the
    controller holds the orientation (gains K_o, D_o towards R_desired) and damps the posture
    towards q_ref in the null space N = I − J⁺ J of the full Jacobian.
    Saturation keeps these first: the force's torque is scaled by the largest α ∈ [0, 1] that
    keeps every joint within its limit (the direction of f is kept). Clipping the sum instead
    lets a large force take the wrist's small torque budget (12 N m) from the orientation hold,
    and the wrist then swings away.
    decouple_orientation: apply f together with the moment m = −Λ⁻¹_ωω Λ⁻¹_ωv f that makes its
    angular acceleration zero (Λ⁻¹ = J M⁻¹ Jᵀ, blocks over [ω; v]): a force at a pen tip far from
    the light wrist would otherwise mostly spin the wrist, which the orientation gains catch only
    after it has turned. The tip then responds to f like a point mass of the arm's translational
    inertia with the orientation held (f is still applied in full: J_vᵀ f + J_ωᵀ m).
    """

    def __init__(self, plant, model, frame, R_desired=None, orientation_gains=(30.0, 3.0),
                 posture_gains=(5.0, 1.0), q_ref=None, torque_limit=TORQUE_LIMIT,
                 decouple_orientation: bool = True):
        super().__init__()
        self.decouple_orientation = bool(decouple_orientation)
        self.kin = _PlantKinematics(plant, model, frame)
        nq = self.kin.nq
        self.R_desired = (RotationMatrix(RollPitchYaw(np.pi, 0.0, 0.0)) if R_desired is None
                          else R_desired)
        self.k_o, self.d_o = orientation_gains
        self.k_n, self.d_n = posture_gains
        self.set_posture_reference(Q_REFERENCE if q_ref is None else q_ref)
        self.torque_limit = np.asarray(torque_limit, float)
        self.robot_state_port = self.DeclareVectorInputPort("robot_state", 2 * nq)
        self.force_port = self.DeclareVectorInputPort("force", 3)
        self.DeclareVectorOutputPort("torque", nq, self._calc)

    def set_posture_reference(self, q_ref) -> None:
        """The null-space posture target (between runs of a built diagram)."""
        q_ref = np.asarray(q_ref, float)
        if q_ref.shape != (self.kin.nq,) or not np.all(np.isfinite(q_ref)):
            raise ValueError(f"q_ref: expected {self.kin.nq} finite joint positions, got shape {q_ref.shape}")
        self.q_ref = q_ref.copy()

    def _calc(self, context, output: BasicVector):
        x = self.robot_state_port.Eval(context)
        nq = self.kin.nq
        q, v = x[:nq], x[nq:]
        self.kin.set(x)
        J = self.kin.jacobian()
        R = self.kin.pose().rotation()
        # Orientation error as a rotation vector (log map) of R_desired Rᵀ, in the world frame.
        aa = (self.R_desired @ R.inverse()).ToAngleAxis()
        e_R = aa.axis() * aa.angle()
        omega = J[:3] @ v
        f = self.force_port.Eval(context)
        tau_force = J[3:].T @ f
        if self.decouple_orientation:
            inv_lambda = J @ np.linalg.solve(self.kin.plant.CalcMassMatrix(self.kin.context), J.T)
            tau_force -= J[:3].T @ np.linalg.solve(inv_lambda[:3, :3], inv_lambda[:3, 3:] @ f)
        tau = J[:3].T @ (self.k_o * e_R - self.d_o * omega)
        tau -= self.kin.plant.CalcGravityGeneralizedForces(self.kin.context)
        # N = I − J⁺J with J⁺ = Jᵀ(J Jᵀ)⁻¹ (J has full row rank away from singularities; the
        # tiny damping keeps the solve defined there). A 6 × 6 solve instead of an SVD.
        posture = self.k_n * (self.q_ref - q) - self.d_n * v
        tau += posture - J.T @ np.linalg.solve(J @ J.T + 1e-9 * np.eye(6), J @ posture)
        tau += force_scale(tau, tau_force, self.torque_limit) * tau_force
        output.SetFromVector(np.clip(tau, -self.torque_limit, self.torque_limit))


class JointAccelerationController(LeafSystem):
    """τ = M(q) q̈_cmd + C(q, q̇) q̇ − g(q) (inverse dynamics), clipped to the torque limits: the
    acceleration-control mode, for policies commanding q̈ with a double-integrator model."""

    def __init__(self, plant, model, torque_limit=TORQUE_LIMIT):
        super().__init__()
        self.plant, self.model = plant, model
        self.context = plant.CreateDefaultContext()
        nq = plant.num_positions(model)
        self.nq, self.torque_limit = nq, np.asarray(torque_limit, float)
        self.robot_state_port = self.DeclareVectorInputPort("robot_state", 2 * nq)
        self.acceleration_port = self.DeclareVectorInputPort("acceleration", nq)
        self.DeclareVectorOutputPort("torque", nq, self._calc)

    def _calc(self, context, output: BasicVector):
        x = self.robot_state_port.Eval(context)
        self.plant.SetPositionsAndVelocities(self.context, self.model, x)
        from pydrake.multibody.tree import MultibodyForces
        forces = MultibodyForces(self.plant)
        self.plant.CalcForceElementsContribution(self.context, forces)  # gravity
        tau = self.plant.CalcInverseDynamics(self.context, self.acceleration_port.Eval(context), forces)
        output.SetFromVector(np.clip(tau, -self.torque_limit, self.torque_limit))
