"""Task maps and their Jacobians: robot kinematics in torch built from Drake plants, the
identity, fixed-frame and moving-object-frame maps of products of policies, and end-effector
pose maps (position and rotation vector, in the world or in an object's frame)."""

from .kinematics import KinematicChain
from .pose import PoseMap, rotation_log
from .maps import (FixedFrameMap, IdentityMap, ObjectFrameMap, TaskMap, planar_pose_context,
                   task_space_states)

__all__ = ["KinematicChain", "PoseMap", "rotation_log", "FixedFrameMap", "IdentityMap", "ObjectFrameMap", "TaskMap",
           "planar_pose_context", "task_space_states"]
