"""Our Panda model: kinematics against an independent DH chain, inertial figures, limits, and the
torch kinematics against Drake."""

import numpy as np
import pytest
import torch
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.math import RigidTransform

from gamp_drake.systems import (Q_LOWER, Q_REFERENCE, Q_UPPER, TORQUE_LIMIT, VELOCITY_LIMIT,
                                add_panda, add_scene_model)
from gamp_drake.taskspaces import KinematicChain

# The Panda datasheet's modified-DH table (Craig): per joint i, (a_{i−1}, d_i, α_{i−1}); flange d = 0.107.
MDH = [(0, 0.333, 0), (0, 0, -np.pi / 2), (0, 0.316, np.pi / 2), (0.0825, 0, np.pi / 2),
       (-0.0825, 0.384, -np.pi / 2), (0, 0, np.pi / 2), (0.088, 0, np.pi / 2)]
# Published masses and centres of mass (franka_description / Gaz et al.), links 1–7.
MASS = [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522]
COM = [(0.003875, 0.002081, -0.04762), (-0.003141, -0.02872, 0.003495),
       (0.027518, 0.039252, -0.066502), (-0.05317, 0.104419, 0.027454),
       (-0.011953, 0.041065, -0.038437), (0.060149, -0.014117, -0.010517),
       (0.010517, -0.004252, 0.061597)]


def mdh_frames(q):
    """World poses (4×4) of link frames 1…7 and the flange by the textbook MDH product."""
    T, frames = np.eye(4), []
    for (a, d, alpha), qi in zip(MDH, q):
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(qi), np.sin(qi)
        T = T @ np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -d * sa],
                          [st * sa, ct * sa, ca, d * ca], [0, 0, 0, 1]])
        frames.append(T)
    flange = T @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.107], [0, 0, 0, 1]])
    return frames, flange


@pytest.fixture(scope="module")
def panda():
    plant = MultibodyPlant(0.0)
    model = add_panda(plant)
    plant.Finalize()
    return model, plant.CreateDefaultContext()


def configurations(n=6, seed=0):
    return np.random.default_rng(seed).uniform(Q_LOWER, Q_UPPER, size=(n, 7))


def test_forward_kinematics_matches_dh_chain(panda):
    model, context = panda
    plant = model.plant
    for q in np.vstack([Q_REFERENCE, np.zeros(7), configurations()]):
        plant.SetPositions(context, model.model, q)
        frames, flange = mdh_frames(q)
        for i, T in enumerate(frames, start=1):
            X = plant.CalcRelativeTransform(context, plant.world_frame(),
                                            plant.GetFrameByName(f"panda_link{i}", model.model))
            np.testing.assert_allclose(X.GetAsMatrix4(), T, atol=1e-12)
        X = plant.CalcRelativeTransform(context, plant.world_frame(), model.frames["flange"])
        np.testing.assert_allclose(X.GetAsMatrix4(), flange, atol=1e-12)


def test_masses_and_gravity_torques(panda):
    model, context = panda
    plant = model.plant
    arm_and_hand = sum(plant.GetBodyByName(n, model.model).default_mass()
                       for n in [f"panda_link{i}" for i in range(8)] + ["panda_hand"])
    assert arm_and_hand == pytest.approx(17.421901, abs=1e-6)  # about 17.5 kg, as published
    assert plant.GetBodyByName("pen", model.model).default_mass() == pytest.approx(0.02)
    # Gravity torques at the reference pose, against −∂V/∂q of the DH chain with the published
    # masses and centres of mass (hand and pen included through their fixed offsets).
    hand_rot = np.array([[np.cos(-np.pi / 4), -np.sin(-np.pi / 4), 0], [np.sin(-np.pi / 4), np.cos(-np.pi / 4), 0], [0, 0, 1]])

    def potential(q):
        frames, flange = mdh_frames(q)
        V = sum(m * 9.81 * (T[:3, :3] @ np.array(c) + T[:3, 3])[2] for m, c, T in zip(MASS, COM, frames))
        hand_com = flange[:3, :3] @ (hand_rot @ np.array([-0.01, 0, 0.03])) + flange[:3, 3]
        pen_com = flange[:3, :3] @ np.array([0, 0, 0.11]) + flange[:3, 3]
        return V + 0.73 * 9.81 * hand_com[2] + 0.02 * 9.81 * pen_com[2]

    eps = 1e-6
    expected = np.array([-(potential(Q_REFERENCE + eps * e) - potential(Q_REFERENCE - eps * e)) / (2 * eps)
                         for e in np.eye(7)])
    plant.SetPositions(context, model.model, Q_REFERENCE)
    tau_g = plant.CalcGravityGeneralizedForces(context)
    np.testing.assert_allclose(tau_g, expected, atol=1e-6)
    # The stated figures (N·m): shoulder and elbow carry the arm.
    np.testing.assert_allclose(tau_g, [0.0, 20.00, 0.27, -22.71, -0.60, -2.27, 0.0], atol=0.01)


def test_limits_and_actuators(panda):
    model, _ = panda
    plant = model.plant
    np.testing.assert_array_equal(plant.GetPositionLowerLimits(), Q_LOWER)
    np.testing.assert_array_equal(plant.GetPositionUpperLimits(), Q_UPPER)
    np.testing.assert_array_equal(plant.GetVelocityUpperLimits(), VELOCITY_LIMIT)
    efforts = [plant.get_joint_actuator(i).effort_limit() for i in plant.GetJointActuatorIndices(model.model)]
    np.testing.assert_array_equal(efforts, TORQUE_LIMIT)
    assert plant.num_actuated_dofs() == 7


@pytest.mark.parametrize("frame", ["pen_tip", "flange", "hand"])
def test_torch_kinematics_matches_drake(panda, frame):
    model, context = panda
    plant = model.plant
    chain = KinematicChain(plant, model.frames[frame])
    q = configurations(8, seed=1)
    R, p = chain.pose(q)
    J = chain.jacobian(q)
    for i in range(len(q)):
        plant.SetPositions(context, model.model, q[i])
        X = plant.CalcRelativeTransform(context, plant.world_frame(), model.frames[frame])
        J_drake = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, model.frames[frame],
                                                    [0, 0, 0], plant.world_frame(), plant.world_frame())
        np.testing.assert_allclose(R[i].numpy(), X.rotation().matrix(), atol=1e-9)
        np.testing.assert_allclose(p[i].numpy(), X.translation(), atol=1e-9)
        np.testing.assert_allclose(J[i].numpy(), J_drake, atol=1e-9)


def test_torch_jacobian_is_the_derivative_of_the_pose(panda):
    model, _ = panda
    chain = KinematicChain(model.plant, model.frames["pen_tip"])
    q = torch.tensor(Q_REFERENCE, requires_grad=True)
    J_auto = torch.autograd.functional.jacobian(lambda x: chain.pose(x)[1], q)
    np.testing.assert_allclose(chain.jacobian(q)[3:].detach().numpy(), J_auto.numpy(), atol=1e-12)
    with pytest.raises(ValueError, match=r"q: expected \(\.\.\., 7\)"):
        chain.pose(torch.zeros(6))


def test_scene_models_load():
    plant = MultibodyPlant(0.001)
    add_panda(plant)
    for name in ("table", "paper", "paint_container"):
        add_scene_model(plant, name, RigidTransform([0.5, 0.0, 0.0]))
    box = add_scene_model(plant, "box", RigidTransform([0.5, 0.0, 0.01]), weld=False)
    plant.Finalize()
    assert plant.num_positions() == 7 + 7  # the arm and the free box
    assert plant.GetBodyByName("box", box).default_mass() == pytest.approx(1.0)
    with pytest.raises(FileNotFoundError, match="scene model 'chair'"):
        add_scene_model(MultibodyPlant(0.0), "chair")
