"""Task maps T_p(x) with their command Jacobians, for products of policies over task spaces.

Every map takes positions x (..., d) and an optional context (..., c) (e.g. an object's pose)
and returns task-space positions y (..., d_p) and the Jacobian J = ∂y/∂x (..., d_p, d), which
maps commands (velocities, accelerations) into the task space. Torch, batched, differentiable.
"""

from __future__ import annotations

import numpy as np
import torch


class TaskMap:
    """Interface: __call__(x, context) → y; jacobian(x, context) → J."""

    dim: int

    def __call__(self, x, context=None):
        raise NotImplementedError

    def jacobian(self, x, context=None):
        raise NotImplementedError

    def affine(self, context=None):
        """Numpy (J (d_p, d), offset (d_p,)) with y = J x + offset, for maps affine in x (all
        maps here), for a context (c,) (Drake snapshots); for contexts (N, c), one per sample:
        (J (N, d_p, d), offset (N, d_p)) where they depend on it."""
        raise NotImplementedError

    def jacobian_dot_velocity(self, x, xdot, context=None):
        """J̇ ẋ (..., d_p) for acceleration control; None for maps linear in x (J̇ = 0), as all
        maps here are (the object is still during a movement)."""
        return None

    def terms(self, x, xdot, context=None, with_bias: bool = True):
        """(y, J, J̇ẋ or None) together: maps override it to share work between the three."""
        bias = self.jacobian_dot_velocity(x, xdot, context) if with_bias else None
        return self(x, context), self.jacobian(x, context), bias

    def config(self) -> dict:
        """JSON-able constructor arguments with the map's "kind" (task_map_from_config)."""
        raise NotImplementedError


class IdentityMap(TaskMap):
    """y = x (joint space, or the end-effector space itself)."""

    def __init__(self, dim: int):
        self.dim = int(dim)

    def __call__(self, x, context=None):
        return torch.as_tensor(x, dtype=torch.float64)

    def jacobian(self, x, context=None):
        x = torch.as_tensor(x, dtype=torch.float64)
        return torch.eye(self.dim, dtype=x.dtype).expand(x.shape[:-1] + (self.dim, self.dim))

    def affine(self, context=None):
        return np.eye(self.dim), np.zeros(self.dim)

    def config(self) -> dict:
        return {"kind": "IdentityMap", "dim": self.dim}


class FixedFrameMap(TaskMap):
    """y = Rᵀ (x − t): positions in a fixed frame with rotation R (d, d) and origin t (d,)."""

    def __init__(self, rotation, origin):
        self.R = torch.as_tensor(rotation, dtype=torch.float64)
        self.t = torch.as_tensor(origin, dtype=torch.float64)
        self.dim = self.t.shape[0]

    def __call__(self, x, context=None):
        return (torch.as_tensor(x, dtype=torch.float64) - self.t) @ self.R

    def jacobian(self, x, context=None):
        x = torch.as_tensor(x, dtype=torch.float64)
        return self.R.T.expand(x.shape[:-1] + (self.dim, self.dim))

    def affine(self, context=None):
        R, t = self.R.numpy(), self.t.numpy()
        return R.T.copy(), -R.T @ t

    def config(self) -> dict:
        return {"kind": "FixedFrameMap", "rotation": self.R.tolist(), "origin": self.t.tolist()}


class ObjectFrameMap(TaskMap):
    """y = R(c)ᵀ (x − p(c)): positions in the frame of a (static during a movement) object whose
    pose comes from the context c = [p (d), vec(R) (d·d, row-major)]: 2-D (d = 2) now, the same
    layout serves SE(3) (d = 3)."""

    def __init__(self, dim: int):
        self.dim = int(dim)

    @property
    def context_dim(self) -> int:
        return self.dim + self.dim ** 2

    def split(self, context):
        c = torch.as_tensor(context, dtype=torch.float64)
        if c.shape[-1] != self.context_dim:
            raise ValueError(f"context: expected (..., {self.context_dim}) = position and "
                             f"row-major rotation, got {tuple(c.shape)}")
        return c[..., :self.dim], c[..., self.dim:].reshape(c.shape[:-1] + (self.dim, self.dim))

    def __call__(self, x, context=None):
        p, R = self.split(context)
        return ((torch.as_tensor(x, dtype=torch.float64) - p).unsqueeze(-2) @ R).squeeze(-2)

    def jacobian(self, x, context=None):
        _, R = self.split(context)
        x = torch.as_tensor(x, dtype=torch.float64)
        return R.transpose(-1, -2).expand(x.shape[:-1] + (self.dim, self.dim))

    def affine(self, context=None):
        p, R = (a.numpy() for a in self.split(context))
        J = np.ascontiguousarray(np.swapaxes(R, -1, -2))
        return J, -(J @ p[..., None])[..., 0]

    def config(self) -> dict:
        return {"kind": "ObjectFrameMap", "dim": self.dim}


def task_map_from_config(config: dict) -> TaskMap:
    """The map of TaskMap.config()'s dict (IdentityMap, FixedFrameMap, ObjectFrameMap, PoseMap)."""
    from .pose import PoseMap
    kinds = {"IdentityMap": IdentityMap, "FixedFrameMap": FixedFrameMap,
             "ObjectFrameMap": ObjectFrameMap, "PoseMap": PoseMap}
    args = dict(config)
    kind = args.pop("kind", None)
    if kind not in kinds:
        raise ValueError(f"task_map.kind: expected one of {sorted(kinds)}, got {kind!r}")
    if kind == "PoseMap":
        return PoseMap.from_config(config)
    return kinds[kind](**args)


def task_space_states(task_maps, state, context=None, with_bias: bool = False):
    """[(z_p = [y_p, ẏ_p], J_p)] for state ξ = [x, ẋ] (..., 2d): y_p = T_p(x, c), ẏ_p = J_p ẋ;
    with_bias: [(z_p, J_p, J̇_p ẋ or None)] (acceleration control).
    Used by products of policies (the experts' inputs) and by per-space discriminators."""
    xi = torch.as_tensor(state, dtype=torch.float64)
    d = xi.shape[-1] // 2
    x, xdot = xi[..., :d], xi[..., d:]
    out = []
    for task_map in task_maps:
        y, J, bias = task_map.terms(x, xdot, context, with_bias)
        z = torch.cat([y, (J @ xdot.unsqueeze(-1)).squeeze(-1)], -1)
        out.append((z, J, bias) if with_bias else (z, J))
    return out


def task_space_accelerations(task_maps, state, acceleration, context=None):
    """[(z_p, ÿ_p)] for states ξ = [x, ẋ] and accelerations ẍ: ÿ_p = J_p ẍ + J̇_p ẋ, what each
    expert of a product sees of (demonstrated) motions (initialization, normalization)."""
    acc = torch.as_tensor(acceleration, dtype=torch.float64)
    out = []
    for z, J, bias in task_space_states(task_maps, state, context, with_bias=True):
        ydd = (J @ acc.unsqueeze(-1)).squeeze(-1)
        out.append((z, ydd if bias is None else ydd + bias))
    return out


def planar_pose_context(position, angle):
    """Context [p, vec(R(angle))] of a 2-D object pose, for ObjectFrameMap(2)."""
    position = torch.as_tensor(position, dtype=torch.float64)
    angle = torch.as_tensor(angle, dtype=torch.float64)
    c, s = torch.cos(angle), torch.sin(angle)
    R = torch.stack([c, -s, s, c], -1)
    return torch.cat([position, R], -1)
