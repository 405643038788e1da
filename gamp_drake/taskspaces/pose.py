"""End-effector pose task maps for products of policies on a robot: position and orientation
(rotation vector relative to a reference orientation) of a frame, in the world or in the frame
of an object whose pose comes from the context; Jacobians and J̇q̇ by automatic differentiation
of the torch kinematics."""

from __future__ import annotations

import numpy as np
import torch
from torch.func import jacrev, jvp, vmap

from .maps import TaskMap


def rotation_log(R):
    """Rotation vector (axis · angle, angle in [0, π)) of rotation matrices (..., 3, 3); smooth
    through the identity (the ratio θ / sin θ by its series there)."""
    v = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                           R[..., 1, 0] - R[..., 0, 1]], -1)        # sin θ · axis
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)   # cos θ
    s2 = (v * v).sum(-1)
    s = torch.sqrt(s2 + 1e-30)
    theta = torch.atan2(s, c)
    small = s2 < 1e-12
    ratio = torch.where(small, 1.0 + s2 / 6.0, theta / torch.where(small, torch.ones_like(s), s))
    return v * ratio.unsqueeze(-1)


class PoseMap(TaskMap):
    """y = [p, log(R_refᵀ R)] ∈ R⁶ of a KinematicChain's frame (x = joint positions): in the
    world, or with `in_object_frame` in the frame of an object with pose c = [p_o, vec(R_o)]
    (row-major, the ObjectFrameMap(3) layout): p = R_oᵀ (p_W − p_o), R = R_oᵀ R_W.
    reference_rotation (3, 3): the orientation where the rotation vector is zero (choose it near
    the task's orientations: the log map is regular away from angle π)."""

    dim = 6

    def __init__(self, chain, reference_rotation=None, in_object_frame: bool = False):
        self.chain = chain
        self.R_ref = torch.as_tensor(np.eye(3) if reference_rotation is None else reference_rotation,
                                     dtype=torch.float64)
        self.in_object_frame = bool(in_object_frame)

    @property
    def context_dim(self) -> int:
        return 12 if self.in_object_frame else 0

    def _single(self, q, c):
        R, p = self.chain.pose(q)
        if self.in_object_frame:
            p_o, R_o = c[:3], c[3:].reshape(3, 3)
            p, R = R_o.T @ (p - p_o), R_o.T @ R
        return torch.cat([p, rotation_log(self.R_ref.T @ R)])

    def _batched(self, fn, q, context, *extra):
        q = torch.as_tensor(q, dtype=torch.float64)
        batch = q.shape[:-1]
        flat_q = q.reshape(-1, q.shape[-1])
        flat_extra = [torch.as_tensor(e, dtype=torch.float64).reshape(-1, q.shape[-1]) for e in extra]
        if self.in_object_frame:
            if context is None:
                raise ValueError("context: this map needs the object pose [p (3), row-major R (9)]")
            c = torch.as_tensor(context, dtype=torch.float64)
            if c.shape[-1] != 12:
                raise ValueError(f"context: expected (..., 12) = position and row-major rotation, got {tuple(c.shape)}")
            c = c.expand(batch + (12,)).reshape(-1, 12)
        else:
            c = torch.zeros(flat_q.shape[0], 12, dtype=torch.float64)
        out = vmap(fn)(flat_q, c, *flat_extra)
        return out.reshape(batch + out.shape[1:])

    def __call__(self, x, context=None):
        return self._batched(self._single, x, context)

    def jacobian(self, x, context=None):
        return self._batched(jacrev(self._single, argnums=0), x, context)

    def jacobian_dot_velocity(self, x, xdot, context=None):
        """J̇ q̇: the second derivative of y along q̇ (nested forward-mode derivatives)."""
        def second(q, c, v):
            first = lambda qq: jvp(lambda z: self._single(z, c), (qq,), (v,))[1]
            return jvp(first, (q,), (v,))[1]
        return self._batched(second, x, context, xdot)
