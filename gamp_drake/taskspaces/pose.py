"""End-effector pose task maps for products of policies on a robot: position and orientation
(rotation vector relative to a reference orientation) of a frame, in the world or in the frame
of an object whose pose comes from the context. Velocities: the angular velocity (analytic
Jacobian and J̇q̇ from the chain, the fast default) or the rotation vector's own derivative
(automatic differentiation of the torch kinematics)."""

from __future__ import annotations

import numpy as np
import torch
from torch.func import jacrev, jvp, vmap

from .maps import ObjectFrameMap, TaskMap

_OBJECT_FRAME = ObjectFrameMap(3)  # the context layout [p, row-major R] of an object pose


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
    the task's orientations: the log map is regular away from angle π).

    velocity: "angular" — ẏ = J q̇ = [ṗ, ω] with ω the angular velocity in the reference
    frame's axes ((R_o R_ref)ᵀ ω_W), the tangent-space velocity of Cartesian impedance control
    (the rotation vector's derivative to first order); J and J̇q̇ analytic, from the chain.
    "rotation_vector" — J = ∂y/∂q exactly, J̇q̇ by nested forward-mode derivatives (about 40×
    slower; for checks and for maps whose ẏ must be the derivative of y)."""

    dim = 6
    VELOCITIES = ("angular", "rotation_vector")

    def __init__(self, chain, reference_rotation=None, in_object_frame: bool = False,
                 velocity: str = "angular"):
        if velocity not in self.VELOCITIES:
            raise ValueError(f"velocity: expected one of {self.VELOCITIES}, got {velocity!r}")
        self.chain = chain
        self.R_ref = torch.as_tensor(np.eye(3) if reference_rotation is None else reference_rotation,
                                     dtype=torch.float64)
        self.in_object_frame = bool(in_object_frame)
        self.velocity = velocity

    @property
    def context_dim(self) -> int:
        return 12 if self.in_object_frame else 0

    def config(self) -> dict:
        return {"kind": "PoseMap", "chain": self.chain.config(), "reference_rotation": self.R_ref.tolist(),
                "in_object_frame": self.in_object_frame, "velocity": self.velocity}

    @classmethod
    def from_config(cls, config: dict) -> "PoseMap":
        from .kinematics import KinematicChain
        return cls(KinematicChain.from_config(config["chain"]), np.asarray(config["reference_rotation"]),
                   in_object_frame=config["in_object_frame"], velocity=config["velocity"])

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
            p_o, R_o = self._object(context, batch)
            c = torch.cat([p_o, R_o.reshape(batch + (9,))], -1).reshape(-1, 12)
        else:
            c = torch.zeros(flat_q.shape[0], 12, dtype=torch.float64)
        out = vmap(fn)(flat_q, c, *flat_extra)
        return out.reshape(batch + out.shape[1:])

    def _object(self, context, batch):
        """(p_o (..., 3), R_o (..., 3, 3)) of the object, or None for the world map."""
        if not self.in_object_frame:
            return None
        if context is None:
            raise ValueError("context: this map needs the object pose [p (3), row-major R (9)]")
        p_o, R_o = _OBJECT_FRAME.split(context)  # validates the 12-D layout
        return p_o.expand(batch + (3,)), R_o.expand(batch + (3, 3))

    def _angular_terms(self, x, xdot, context):
        q = torch.as_tensor(x, dtype=torch.float64)
        R, p, J, bias = self.chain.velocity_terms(q, torch.zeros_like(q) if xdot is None else xdot)
        obj = self._object(context, q.shape[:-1])
        # Rows [linear; angular] (the chain's are [ω; v]); positions in the object's axes,
        # angular rates in the reference frame's.
        R_lin = None if obj is None else obj[1].transpose(-1, -2)
        R_ang = self.R_ref.T if obj is None else self.R_ref.T @ obj[1].transpose(-1, -2)
        rot = lambda M, v: M @ v if M is not None else v
        if obj is not None:
            p = (R_lin @ (p - obj[0]).unsqueeze(-1)).squeeze(-1)
        y = torch.cat([p, rotation_log(R_ang @ R)], -1)
        J = torch.cat([rot(R_lin, J[..., 3:, :]), R_ang @ J[..., :3, :]], -2)
        bias = torch.cat([rot(R_lin, bias[..., 3:].unsqueeze(-1)).squeeze(-1),
                          (R_ang @ bias[..., :3].unsqueeze(-1)).squeeze(-1)], -1)
        return y, J, bias

    def terms(self, x, xdot, context=None, with_bias: bool = True):
        if self.velocity == "angular":
            y, J, bias = self._angular_terms(x, xdot, context)
            return y, J, bias if with_bias else None
        return super().terms(x, xdot, context, with_bias)

    def __call__(self, x, context=None):
        if self.velocity == "angular":
            return self._angular_terms(x, None, context)[0]
        return self._batched(self._single, x, context)

    def jacobian(self, x, context=None):
        if self.velocity == "angular":
            return self._angular_terms(x, None, context)[1]
        return self._batched(jacrev(self._single, argnums=0), x, context)

    def jacobian_dot_velocity(self, x, xdot, context=None):
        """J̇ q̇: analytic ("angular"), or the second derivative of y along q̇ (nested
        forward-mode derivatives, "rotation_vector")."""
        if self.velocity == "angular":
            return self._angular_terms(x, xdot, context)[2]
        def second(q, c, v):
            first = lambda qq: jvp(lambda z: self._single(z, c), (qq,), (v,))[1]
            return jvp(first, (q,), (v,))[1]
        return self._batched(second, x, context, xdot)
