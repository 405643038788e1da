"""Demonstrations of the painting task (paper, section 4.1), generated in the Drake scene.

A user would record them by kinesthetic teaching; here a scripted expert stands in:
- Scene (world frame, metres): table surface at z = TABLE_HEIGHT; a fixed paint container
  (models/paint_container.sdf, radius 6 cm, 8 cm tall) at CONTAINER_XY; a box (models/box.sdf,
  16 × 8 × 6 cm, its frame at the centre of its base) at a context pose.
- Box poses: the nominal pose NOMINAL_BOX (position on the table, yaw) perturbed by
  N(0, diag(BOX_POSE_STD²)) in (x, y, z, roll, pitch, yaw), one draw per demonstration; the
  context is [p (3), row-major R (9)] (the layout of ObjectFrameMap(3) and PoseMap).
- Way-points of the tool tip (the Panda's pen_tip frame, the brush), pointing down: above the
  container, dip (1 cm above the paint), lift, above the wiping start, the wiping stroke along
  the box's top face in the box frame (x from −6 to +6 cm, tip 5 mm above the face), retreat;
  each way-point offset by N(0, (5 mm)²) per axis (human imprecision); the dip is held 0.2 s.
- Joint way-points by inverse kinematics (SNOPT; position within 1 mm, orientation within
  0.02 rad), each seeded with the previous solution so the arm moves continuously, starting from
  Q_REFERENCE.
- Timing: nominal way-point times WAYPOINT_TIMES, warped per demo (each segment's
  duration scaled by exp(N(0, 0.15²)), renormalized to end on the last sample, (T − 1)·dt =
  4.48 s), joint trajectory through the way-points by a
  cubic spline with zero velocity at both ends, plus a smooth joint-space deviation (three
  sinusoids per joint, each of amplitude ≤ 0.01 rad, vanishing at both ends).
- Sampled at dt = 0.02 s (T = 225): state [q, q̇] (14), control q̈ (7), analytic derivatives;
  metadata holds the box poses and each demo's way-point times (a segmentation for free).
Deterministic given the seed.
"""

from __future__ import annotations

import numpy as np

from .demonstrations import Demonstrations

TABLE_HEIGHT = 0.0
CONTAINER_XY = (0.35, -0.35)
CONTAINER_HEIGHT = 0.08
NOMINAL_BOX = (0.55, 0.25, 0.0, 0.0, 0.0, 0.3)          # x, y, z, roll, pitch, yaw
BOX_POSE_STD = (0.03, 0.03, 0.01, 0.05, 0.05, 0.15)
BOX_TOP = 0.06
WAYPOINT_TIMES = (0.0, 0.75, 1.15, 1.35, 1.75, 2.55, 2.95, 3.85, 4.5)
DT, N_STEPS = 0.02, 225


def box_context(pose) -> np.ndarray:
    """(x, y, z, roll, pitch, yaw) → [p, row-major R]."""
    from pydrake.math import RollPitchYaw
    x, y, z, r, p, yaw = pose
    return np.r_[[x, y, z], RollPitchYaw(r, p, yaw).ToRotationMatrix().matrix().ravel()]


def tool_waypoints(context, rng: np.random.Generator, offset_std: float = 0.005):
    """World positions (8, 3) and rotations (8, 3, 3) of the tool tip for one demonstration
    (the way-points after the start at Q_REFERENCE)."""
    p_box, R_box = context[:3], context[3:].reshape(3, 3)
    down = np.diag([1.0, -1.0, -1.0])  # the tool's z axis pointing down (roll π)
    cx, cy = CONTAINER_XY
    top = TABLE_HEIGHT + CONTAINER_HEIGHT
    in_box = lambda x, z: p_box + R_box @ np.array([x, 0.0, z])
    positions = np.array([
        [cx, cy, top + 0.15],                    # above the container (after leaving home)
        [cx, cy, top + 0.01],                    # dip ...
        [cx, cy, top + 0.01],                    # ... held 0.2 s (a reversal without a pause
                                                 # asks joint 2 for more than its 7.5 rad/s²)
        [cx, cy, top + 0.15],                    # lift
        in_box(-0.06, BOX_TOP + 0.10),           # above the wiping start
        in_box(-0.06, BOX_TOP + 0.005),          # wiping start, on the face
        in_box(0.06, BOX_TOP + 0.005),           # wiping end
        in_box(0.06, BOX_TOP + 0.12),            # retreat
    ]) + offset_std * rng.standard_normal((8, 3))
    positions[2] = positions[1]  # the hold stays where the dip went
    rotations = [down] * 4 + [R_box @ down] * 4
    return positions, np.array(rotations)


def _ik(plant, panda, position, rotation, seed_q):
    from pydrake.math import RotationMatrix
    from pydrake.multibody.inverse_kinematics import InverseKinematics
    from pydrake.solvers import Solve
    ik = InverseKinematics(plant, with_joint_limits=True)
    frame = panda.frames["pen_tip"]
    ik.AddPositionConstraint(frame, np.zeros(3), plant.world_frame(), position - 1e-3, position + 1e-3)
    ik.AddOrientationConstraint(frame, RotationMatrix(), plant.world_frame(), RotationMatrix(rotation), 0.02)
    prog, q = ik.get_mutable_prog(), ik.q()
    prog.AddQuadraticErrorCost(np.eye(7), seed_q, q)
    prog.SetInitialGuess(q, seed_q)
    result = Solve(prog)
    if not result.is_success():
        raise RuntimeError(f"inverse kinematics failed for the tool at {np.round(position, 3)}")
    return result.GetSolution(q)


def build_painting_dataset(n_demos: int = 7, seed: int = 0, box_pose_scale: float = 1.0,
                           poses=None) -> Demonstrations:
    """n_demos painting demonstrations (see the module's text); `poses` (n, 6) overrides the
    drawn box poses, box_pose_scale scales their standard deviation."""
    from scipy.interpolate import CubicSpline
    from pydrake.multibody.plant import MultibodyPlant
    from ..systems.panda import Q_LOWER, Q_REFERENCE, Q_UPPER, add_panda
    # Separate streams for the poses and for each demo: the first k demos of n are the k demos.
    pose_rng = np.random.default_rng([seed, 0])
    plant = MultibodyPlant(0.0)
    panda = add_panda(plant)
    plant.Finalize()
    if poses is None:
        poses = np.array(NOMINAL_BOX) + box_pose_scale * np.array(BOX_POSE_STD) * np.array(
            [pose_rng.standard_normal(6) for _ in range(n_demos)])
    poses = np.asarray(poses, float)
    t = np.arange(N_STEPS) * DT
    T_end = t[-1]  # the last sample: the movement ends (at rest) on it
    states, controls, contexts, all_times = [], [], [], []
    for i, pose in enumerate(poses):
        rng = np.random.default_rng([seed, 1, i])
        context = box_context(pose)
        positions, rotations = tool_waypoints(context, rng)
        joints = [Q_REFERENCE]
        for p, R in zip(positions, rotations):
            joints.append(_ik(plant, panda, p, R, joints[-1]))
        times = np.array(WAYPOINT_TIMES)
        # Timing warp: every segment's duration scaled by exp(N(0, 0.15²)), renormalized to 4.5 s
        # (keeps the order and the hold's share, unlike jittering the times themselves).
        durations = np.diff(WAYPOINT_TIMES) * np.exp(0.15 * rng.standard_normal(len(WAYPOINT_TIMES) - 1))
        times = np.r_[0.0, np.cumsum(durations)] * T_end / durations.sum()
        spline = CubicSpline(times, np.array(joints), bc_type="clamped")
        # Smooth deviation that vanishes (with its velocity) at both ends.
        freq = rng.uniform(0.3, 1.2, (3, 7))
        amp = rng.uniform(-0.01, 0.01, (3, 7))
        phase = rng.uniform(0, 2 * np.pi, (3, 7))
        window = np.sin(np.pi * t / T_end) ** 2
        dwin = np.pi / T_end * np.sin(2 * np.pi * t / T_end)
        ddwin = 2 * (np.pi / T_end) ** 2 * np.cos(2 * np.pi * t / T_end)
        w = 2 * np.pi * freq
        arg = w[None] * t[:, None, None] + phase[None]
        s, ds, dds = (amp * np.sin(arg)).sum(1), (amp * w * np.cos(arg)).sum(1), -(amp * w ** 2 * np.sin(arg)).sum(1)
        q = spline(t) + window[:, None] * s
        qd = spline(t, 1) + dwin[:, None] * s + window[:, None] * ds
        qdd = spline(t, 2) + ddwin[:, None] * s + 2 * dwin[:, None] * ds + window[:, None] * dds
        if (q < Q_LOWER).any() or (q > Q_UPPER).any():
            raise RuntimeError("a generated demonstration leaves the joint limits; use another seed")
        states.append(np.concatenate([q, qd], 1))
        controls.append(qdd)
        contexts.append(context)
        all_times.append(times.tolist())
    return Demonstrations(state=np.array(states), control=np.array(controls), dt=DT, context=np.array(contexts),
                          name="painting", metadata={"source": "scripted IK expert", "seed": seed,
                                                     "box_pose_scale": box_pose_scale,
                                                     "box_poses": poses.tolist(),
                                                     "waypoint_times": all_times})
