"""The painting demonstrations generator (scripted IK expert in the Drake scene)."""

import numpy as np
import pytest
import torch
from pydrake.multibody.plant import MultibodyPlant

from gamp_drake.data import build_painting_dataset
from gamp_drake.data.painting import BOX_TOP, CONTAINER_HEIGHT, CONTAINER_XY, DT
from gamp_drake.systems import Q_LOWER, Q_UPPER, VELOCITY_LIMIT, add_panda
from gamp_drake.systems.panda import ACCELERATION_LIMIT
from gamp_drake.taskspaces import KinematicChain


@pytest.fixture(scope="module")
def demos():
    return build_painting_dataset(7, seed=0)


def test_shapes_determinism_and_limits(demos):
    assert demos.state.shape == (7, 225, 14) and demos.control.shape == (7, 225, 7)
    assert demos.context.shape == (7, 12) and demos.dt == DT
    again = build_painting_dataset(2, seed=0)
    np.testing.assert_array_equal(again.state, demos.state[:2])
    assert not np.allclose(build_painting_dataset(2, seed=1).state[0], demos.state[0])
    q, qd = demos.state[..., :7], demos.state[..., 7:]
    assert (q >= Q_LOWER).all() and (q <= Q_UPPER).all()
    # Derivatives are consistent: central differences of q and q̇ give q̇ and q̈.
    np.testing.assert_allclose(np.gradient(q, DT, axis=1)[:, 1:-1], qd[:, 1:-1], atol=0.02)
    np.testing.assert_allclose(np.gradient(qd, DT, axis=1)[:, 2:-2], demos.control[:, 2:-2], atol=0.6)
    # Within the datasheet's velocity and acceleration limits (a human-paced motion).
    assert (np.abs(qd) < VELOCITY_LIMIT).all() and (np.abs(demos.control) < ACCELERATION_LIMIT).all()
    np.testing.assert_allclose(qd[:, [0, -1]], 0.0, atol=1e-9)  # at rest at both ends
    R = demos.context[:, 3:].reshape(-1, 3, 3)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_the_tool_dips_in_the_container_and_wipes_the_box_face(demos):
    plant = MultibodyPlant(0.0)
    panda = add_panda(plant)
    plant.Finalize()
    chain = KinematicChain(plant, panda.frames["pen_tip"])
    for i in range(demos.n_demos):
        times = demos.metadata["waypoint_times"][i]
        _, p = chain.pose(torch.tensor(demos.state[i, :, :7]))
        p = p.numpy()
        k = lambda j: int(round(times[j] / DT))
        dip = p[k(2)]
        np.testing.assert_allclose(p[k(3)], dip, atol=0.01)  # the dip is held
        assert np.linalg.norm(dip[:2] - CONTAINER_XY) < 0.02 and abs(dip[2] - CONTAINER_HEIGHT - 0.01) < 0.02
        p_box, R_box = demos.context[i, :3], demos.context[i, 3:].reshape(3, 3)
        for j, x in ((6, -0.06), (7, 0.06)):  # the wiping stroke, in the box frame
            local = R_box.T @ (p[min(k(j), 224)] - p_box)
            assert abs(local[0] - x) < 0.02 and abs(local[1]) < 0.02 and abs(local[2] - BOX_TOP - 0.005) < 0.02
