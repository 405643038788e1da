"""End-effector pose task maps on the Panda: rotation log, Jacobians and J̇q̇."""

import numpy as np
import pytest
import torch
from pydrake.multibody.plant import MultibodyPlant
from scipy.spatial.transform import Rotation

from gamp_drake.systems import Q_REFERENCE, add_panda
from gamp_drake.taskspaces import KinematicChain
from gamp_drake.taskspaces.pose import PoseMap, rotation_log


@pytest.fixture(scope="module")
def chain():
    plant = MultibodyPlant(0.0)
    panda = add_panda(plant)
    plant.Finalize()
    return KinematicChain(plant, panda.frames["pen_tip"])


def test_rotation_log_matches_scipy_and_is_smooth_at_the_identity():
    rots = Rotation.random(20, random_state=0)
    rotvec = rots.as_rotvec()
    keep = np.linalg.norm(rotvec, axis=1) < 3.0  # away from angle π
    out = rotation_log(torch.tensor(rots.as_matrix()))
    np.testing.assert_allclose(out.numpy()[keep], rotvec[keep], atol=1e-10)
    small = Rotation.from_rotvec([1e-9, -2e-9, 5e-10]).as_matrix()
    np.testing.assert_allclose(rotation_log(torch.tensor(small)).numpy(), [1e-9, -2e-9, 5e-10], atol=1e-15)
    R = torch.eye(3, dtype=torch.float64, requires_grad=True)
    rotation_log(R).sum().backward()
    assert torch.isfinite(R.grad).all()


@pytest.mark.parametrize("in_object_frame", [False, True])
def test_pose_map_jacobian_and_bias_against_finite_differences(chain, in_object_frame):
    R_ref = Rotation.from_euler("x", np.pi).as_matrix()  # the pen pointing down
    ctx = None
    if in_object_frame:
        R_o = Rotation.from_euler("zyx", [0.3, -0.2, 0.1]).as_matrix()
        ctx = torch.tensor(np.r_[[0.5, -0.1, 0.2], R_o.ravel()])
    pose = PoseMap(chain, R_ref, in_object_frame=in_object_frame, velocity="rotation_vector")
    rng = np.random.default_rng(1)
    q = torch.tensor(Q_REFERENCE + 0.2 * rng.standard_normal(7))
    qdot = torch.tensor(rng.standard_normal(7))
    y = pose(q, ctx)
    R_W, p_W = chain.pose(q)
    if in_object_frame:
        np.testing.assert_allclose(y[:3].numpy(), (R_o.T @ (p_W.numpy() - [0.5, -0.1, 0.2])), atol=1e-12)
    else:
        np.testing.assert_allclose(y[:3].numpy(), p_W.numpy(), atol=1e-12)
    J = pose.jacobian(q, ctx)
    h = 1e-6
    fd = torch.stack([(pose(q + h * e, ctx) - pose(q - h * e, ctx)) / (2 * h) for e in torch.eye(7, dtype=torch.float64)], -1)
    np.testing.assert_allclose(J.numpy(), fd.numpy(), atol=1e-6)
    bias = pose.jacobian_dot_velocity(q, qdot, ctx)
    h = 1e-5
    fd_bias = (pose.jacobian(q + h * qdot, ctx) @ qdot - pose.jacobian(q - h * qdot, ctx) @ qdot) / (2 * h)
    np.testing.assert_allclose(bias.numpy(), fd_bias.numpy(), atol=1e-5)
    # Batched: a batch of configurations gives the per-configuration results.
    qs = torch.stack([q, q + 0.1])
    np.testing.assert_allclose(pose.jacobian(qs, ctx)[0].numpy(), J.numpy(), atol=1e-12)
    if in_object_frame:
        with pytest.raises(ValueError, match="context"):
            pose(q)


@pytest.mark.parametrize("in_object_frame", [False, True])
def test_angular_pose_map_rates_and_bias(chain, in_object_frame):
    """velocity="angular": y as the exact map, J q̇ = [ṗ, ω in the reference axes] (from finite
    differences of the pose), J̇q̇ = d/dt (J q̇) at fixed q̇, and the whole agrees with the
    autodiff map's positions."""
    R_ref = Rotation.from_euler("x", np.pi).as_matrix()
    ctx, R_o = None, np.eye(3)
    if in_object_frame:
        R_o = Rotation.from_euler("zyx", [0.3, -0.2, 0.1]).as_matrix()
        ctx = torch.tensor(np.r_[[0.5, -0.1, 0.2], R_o.ravel()])
    pose = PoseMap(chain, R_ref, in_object_frame=in_object_frame)
    exact = PoseMap(chain, R_ref, in_object_frame=in_object_frame, velocity="rotation_vector")
    rng = np.random.default_rng(2)
    q = torch.tensor(Q_REFERENCE + 0.2 * rng.standard_normal(7))
    qdot = torch.tensor(rng.standard_normal(7))
    y, J, bias = pose.terms(q, qdot, ctx)
    np.testing.assert_allclose(y.numpy(), exact(q, ctx).numpy(), atol=1e-12)
    h = 1e-6
    (R1, p1), (R0, p0) = chain.pose(q + h * qdot), chain.pose(q - h * qdot)
    v_W = (p1 - p0).numpy() / (2 * h)
    Rdot = (R1 - R0).numpy() / (2 * h)
    W = Rdot @ chain.pose(q)[0].numpy().T  # [ω_W]×
    omega_W = np.array([W[2, 1], W[0, 2], W[1, 0]])
    ydot = (J @ qdot).numpy()
    np.testing.assert_allclose(ydot[:3], R_o.T @ v_W, atol=1e-6)
    np.testing.assert_allclose(ydot[3:], R_ref.T @ R_o.T @ omega_W, atol=1e-6)
    h = 1e-5
    fd_bias = (pose.jacobian(q + h * qdot, ctx) @ qdot - pose.jacobian(q - h * qdot, ctx) @ qdot) / (2 * h)
    np.testing.assert_allclose(bias.numpy(), fd_bias.numpy(), atol=1e-5)
    qs = torch.stack([q, q + 0.1])
    np.testing.assert_allclose(pose.terms(qs, torch.stack([qdot, qdot]), ctx)[2][0].numpy(), bias.numpy(), atol=1e-12)
    with pytest.raises(ValueError, match="velocity"):
        PoseMap(chain, velocity="euler")


def test_chain_bias_acceleration_matches_drake():
    """KinematicChain.velocity_terms: J and J̇q̇ against Drake's CalcJacobianSpatialVelocity and
    CalcBiasSpatialAcceleration (an independent implementation)."""
    from pydrake.multibody.tree import JacobianWrtVariable
    plant = MultibodyPlant(0.0)
    panda = add_panda(plant)
    plant.Finalize()
    chain = KinematicChain(plant, panda.frames["pen_tip"])
    context = plant.CreateDefaultContext()
    rng = np.random.default_rng(3)
    for _ in range(3):
        q, v = Q_REFERENCE + 0.4 * rng.standard_normal(7), rng.standard_normal(7)
        plant.SetPositions(context, q)
        plant.SetVelocities(context, v)
        args = (context, JacobianWrtVariable.kV, panda.frames["pen_tip"], np.zeros(3),
                plant.world_frame(), plant.world_frame())
        bias = plant.CalcBiasSpatialAcceleration(*args)
        _, _, J, b = chain.velocity_terms(torch.tensor(q), torch.tensor(v))
        np.testing.assert_allclose(J.numpy(), plant.CalcJacobianSpatialVelocity(*args), atol=1e-12)
        np.testing.assert_allclose(b.numpy(), np.r_[bias.rotational(), bias.translational()], atol=1e-10)
