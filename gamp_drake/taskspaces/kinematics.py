"""Batched, differentiable forward kinematics in torch, built from a parsed MultibodyPlant.

The chain (fixed joint offsets, revolute axes, welds, the target frame's offset) is read from the
plant's kinematic tree, so the model file and the torch kinematics cannot drift apart.
"""

from __future__ import annotations

import numpy as np
import torch
from pydrake.multibody.tree import JointIndex


class KinematicChain:
    """Pose and geometric Jacobian of a frame of `plant` as functions of the revolute joint
    positions along the path from the world (torch, batched over leading axes of q)."""

    def __init__(self, plant, frame, joint_names=None):
        self.frame_name = frame.name()
        inboard = {}
        for i in range(plant.num_joints()):
            joint = plant.get_joint(JointIndex(i))
            inboard[int(joint.child_body().index())] = joint
        steps, body = [], frame.body()
        while int(body.index()) != int(plant.world_body().index()):
            joint = inboard[int(body.index())]
            steps.append(joint)
            body = joint.parent_body()
        steps.reverse()
        # The chain as a list of fixed transforms (R, p) and revolute axes, read once: per joint
        # X_PF (joint frame on the parent body), the joint's motion (axis, or X_FM of a weld),
        # X_MC (child body from the joint frame on the child); last the target's offset.
        self._steps = []  # ("fixed", R, p) or ("revolute", axis)
        revolute = []

        def fixed(X):
            self._steps.append(("fixed", torch.tensor(X.rotation().matrix()),
                                torch.tensor(np.array(X.translation()))))
        for joint in steps:
            fixed(joint.frame_on_parent().GetFixedPoseInBodyFrame())
            kind = joint.type_name()
            if kind == "revolute":
                self._steps.append(("revolute", torch.tensor(np.array(joint.revolute_axis()))))
                revolute.append(joint.name())
            elif kind == "weld":
                fixed(joint.X_FM())
            else:
                raise ValueError(f"joint {joint.name()!r}: kinematics supports revolute and weld "
                                 f"joints, got {kind}")
            fixed(joint.frame_on_child().GetFixedPoseInBodyFrame().inverse())
        fixed(frame.GetFixedPoseInBodyFrame())
        self._steps = _merge_fixed(self._steps)
        self.joint_names = tuple(revolute)
        self._memo = None
        if joint_names is not None and tuple(joint_names) != self.joint_names:
            raise ValueError(f"joint_names: the chain to {self.frame_name!r} has {self.joint_names}")

    def __getstate__(self):
        # The memo holds the last call's tensors (maybe part of an autograd graph): not state.
        state = dict(self.__dict__)
        state["_memo"] = None
        return state

    def config(self) -> dict:
        """The chain as data (its fixed transforms and joint axes): rebuilt by from_config
        without the plant, so that a saved policy loads without its robot model."""
        steps = [[kind] + [x.tolist() for x in values] for kind, *values in self._steps]
        return {"frame_name": self.frame_name, "joint_names": list(self.joint_names), "steps": steps}

    @classmethod
    def from_config(cls, config: dict) -> "KinematicChain":
        chain = cls.__new__(cls)
        chain.frame_name = str(config["frame_name"])
        chain.joint_names = tuple(config["joint_names"])
        chain._steps = [(kind, *(torch.tensor(v, dtype=torch.float64) for v in values))
                        for kind, *values in config["steps"]]
        chain._memo = None
        return chain

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def forward(self, q):
        """q (..., n_joints) → rotation R_WT (..., 3, 3), position p_WT (..., 3), and for each
        revolute joint its world axis (..., n, 3) and origin (..., n, 3)."""
        q = torch.as_tensor(q, dtype=torch.float64)
        batch = q.shape[:-1]
        R = torch.eye(3, dtype=q.dtype).expand(batch + (3, 3))
        p = torch.zeros(batch + (3,), dtype=q.dtype)
        if q.shape[-1] != self.n_joints:
            raise ValueError(f"q: expected (..., {self.n_joints}) positions of {self.joint_names}, "
                             f"got shape {tuple(q.shape)}")
        axes, origins, k = [], [], 0
        for step in self._steps:
            if step[0] == "fixed":
                _, Rl, pl = step
                p = p + R @ pl
                R = R @ Rl
            else:
                _, axis, K, K2 = step
                axes.append(R @ axis)
                origins.append(p)
                s, c = torch.sin(q[..., k])[..., None, None], torch.cos(q[..., k])[..., None, None]
                R = R + R @ (s * K + (1 - c) * K2)  # Rodrigues: R (I + sin K + (1 − cos) K²)
                k += 1
        return R, p, torch.stack(axes, -2), torch.stack(origins, -2)

    def pose(self, q):
        """(R_WT (..., 3, 3), p_WT (..., 3))."""
        R, p, _, _ = self.forward(q)
        return R, p

    def jacobian(self, q):
        """Geometric Jacobian (..., 6, n): rows [ω; v] of the target frame's origin in the world,
        the layout of Drake's CalcJacobianSpatialVelocity."""
        R, p, axes, origins = self.forward(q)
        linear = torch.cross(axes, p.unsqueeze(-2) - origins, dim=-1)
        return torch.cat([axes, linear], dim=-1).transpose(-1, -2)


    def velocity_terms(self, q, qdot):
        """Pose, geometric Jacobian and bias acceleration in one pass (analytic, no autodiff):
        R_WT (..., 3, 3), p_WT (..., 3), J (..., 6, n) as in `jacobian`, and J̇ q̇ (..., 6), the
        frame's spatial acceleration [α; a] at q̈ = 0 (Drake's CalcBiasSpatialAcceleration).

        With world axes a_i, origins o_i, Ω_i = Σ_{j<i} a_j q̇_j (the angular velocity of the
        body that carries joint i) and w_j = a_j q̇_j: ȧ_i = Ω_i × a_i, ȯ_i = Ω_i × o_i −
        Σ_{j<i} w_j × o_j, ṗ = Σ_j w_j × (p − o_j), and
        J̇ q̇ = Σ_i q̇_i [ȧ_i; ȧ_i × (p − o_i) + a_i × (ṗ − ȯ_i)].
        The last call's result is reused when called again with the same tensors (the task
        maps of a product share one chain)."""
        key = (q, qdot)
        if self._memo is not None and self._memo[0][0] is q and self._memo[0][1] is qdot:
            return self._memo[1]
        R, p, axes, origins = self.forward(q)
        qdot = torch.as_tensor(qdot, dtype=torch.float64)
        w = axes * qdot.unsqueeze(-1)                         # (..., n, 3)
        omega_before = torch.cumsum(w, -2) - w                # Ω_i
        lever = p.unsqueeze(-2) - origins                     # p − o_i
        linear = torch.cross(axes, lever, dim=-1)
        J = torch.cat([axes, linear], dim=-1).transpose(-1, -2)
        wo = torch.cross(w, origins, dim=-1)
        origin_velocity = torch.cross(omega_before, origins, dim=-1) - (torch.cumsum(wo, -2) - wo)
        tip_velocity = (linear * qdot.unsqueeze(-1)).sum(-2)
        axis_rate = torch.cross(omega_before, axes, dim=-1)
        angular = (axis_rate * qdot.unsqueeze(-1)).sum(-2)
        lin = (torch.cross(axis_rate, lever, dim=-1)
               + torch.cross(axes, tip_velocity.unsqueeze(-2) - origin_velocity, dim=-1))
        bias = torch.cat([angular, (lin * qdot.unsqueeze(-1)).sum(-2)], -1)
        out = (R, p, J, bias)
        self._memo = (key, out)
        return out


def _merge_fixed(steps):
    """Compose runs of fixed transforms into one (fewer batched products per evaluation) and
    give each revolute step its axis's cross-product matrix K and K² (Rodrigues)."""
    merged = []
    for step in steps:
        if step[0] == "fixed" and merged and merged[-1][0] == "fixed":
            _, R0, p0 = merged[-1]
            _, R1, p1 = step
            merged[-1] = ("fixed", R0 @ R1, p0 + R0 @ p1)
        elif step[0] == "revolute":
            x, y, z = (float(a) for a in step[1])
            K = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=torch.float64)
            merged.append(("revolute", step[1], K, K @ K))
        else:
            merged.append(step)
    return merged
