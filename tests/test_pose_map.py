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
    pose = PoseMap(chain, R_ref, in_object_frame=in_object_frame)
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
