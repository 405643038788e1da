"""Task maps and their Jacobians: robot kinematics in torch built from Drake plants, and the
identity, fixed-frame and moving-object-frame maps of products of policies."""

from .kinematics import KinematicChain
from .maps import (FixedFrameMap, IdentityMap, ObjectFrameMap, TaskMap, planar_pose_context,
                   task_space_states)

__all__ = ["KinematicChain", "FixedFrameMap", "IdentityMap", "ObjectFrameMap", "TaskMap",
           "planar_pose_context", "task_space_states"]
