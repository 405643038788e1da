"""Task maps and their Jacobians: robot kinematics in torch, built from Drake plants."""

from .kinematics import KinematicChain

__all__ = ["KinematicChain"]
