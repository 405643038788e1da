"""Affine task maps (y = J x + offset: the identity, fixed frames, object frames) as per-sample
numpy arrays, and the task-space features of rollouts through them in one compiled pass each way,
for the compiled trainers (the torch maps stay the reference: `task_space_states`)."""

from __future__ import annotations

import numba
import numpy as np

from .maps import FixedFrameMap, IdentityMap, ObjectFrameMap

#: The maps affine in x: what the compiled rollouts and the compiled discriminator features take.
AFFINE_MAP_TYPES = (IdentityMap, FixedFrameMap, ObjectFrameMap)

#: Feature layouts per task space: [y, J ẋ] ("state"), [y, J ẋ, J u] ("state_control"), and
#: [y, J u] for first-order dynamics (the state is x, the command ẋ).
FEATURE_LAYOUTS = ("state", "state_control", "velocity")


def is_affine(task_map) -> bool:
    return type(task_map) in AFFINE_MAP_TYPES


def affine_terms(task_maps, context, n_samples: int):
    """Per-sample numpy (J_p (N, d_p, d), offset_p (N, d_p)) of affine maps, for a context (c,)
    shared by the N samples, one per sample (N, c), or None."""
    Js, offsets = [], []
    for task_map in task_maps:
        J, offset = task_map.affine(context)
        # Copies: one layout (C, writable) for the kernels whether or not the map varied per sample.
        Js.append(np.broadcast_to(np.asarray(J, np.float64), (n_samples,) + J.shape[-2:]).copy())
        offsets.append(np.broadcast_to(np.asarray(offset, np.float64), (n_samples,) + offset.shape[-1:]).copy())
    return tuple(Js), tuple(offsets)


def feature_dim(layout: str, space_dim: int) -> int:
    return (3 if layout == "state_control" else 2) * space_dim


def affine_features(states, commands, J, offset, layout: str) -> np.ndarray:
    """One space's features (T, N, D_p) of states (T, N, n) and commands (T, N, d) through the
    per-sample map (J (N, d_p, d), offset (N, d_p)), in `layout` (FEATURE_LAYOUTS)."""
    T, N, _ = states.shape
    features = np.empty((T, N, feature_dim(layout, J.shape[1])))
    _features_kernel(np.ascontiguousarray(states, float), np.ascontiguousarray(commands, float), J, offset,
                     FEATURE_LAYOUTS.index(layout), features)
    return features


def add_affine_features_adjoint(grad_features, J, layout: str, grad_states, grad_commands) -> None:
    """grad_states (T, N, n) and grad_commands (T, N, d) += the features' gradient (T, N, D_p)
    pulled back through the map (Jᵀ per block), in place."""
    _features_adjoint_kernel(np.ascontiguousarray(grad_features, float), J, FEATURE_LAYOUTS.index(layout),
                             grad_states, grad_commands)


@numba.njit(cache=True, error_model="numpy")
def _features_kernel(X, U, J, offset, layout, Z):
    """Z[t, n] ← [J_n x + offset_n, J_n ẋ] (layout 0), [.., J_n ẋ, J_n u] (1), [J_n x + offset_n, J_n u] (2)."""
    T, N, _ = X.shape
    dp, d = J.shape[1], J.shape[2]
    for t in range(T):
        for n in range(N):
            for i in range(dp):
                y, v, c = offset[n, i], 0.0, 0.0
                for j in range(d):
                    y += J[n, i, j] * X[t, n, j]
                    if layout != 2:
                        v += J[n, i, j] * X[t, n, d + j]
                    if layout != 0:
                        c += J[n, i, j] * U[t, n, j]
                Z[t, n, i] = y
                if layout == 2:
                    Z[t, n, dp + i] = c
                else:
                    Z[t, n, dp + i] = v
                    if layout == 1:
                        Z[t, n, 2 * dp + i] = c


@numba.njit(cache=True, error_model="numpy")
def _features_adjoint_kernel(GZ, J, layout, GX, GU):
    """The transpose of _features_kernel's linear part, accumulated into GX and GU."""
    T, N, _ = GZ.shape
    dp, d = J.shape[1], J.shape[2]
    velocity_block = -1 if layout == 2 else dp
    command_block = dp if layout == 2 else (2 * dp if layout == 1 else -1)
    for t in range(T):
        for n in range(N):
            for j in range(d):
                gx, gv, gu = 0.0, 0.0, 0.0
                for i in range(dp):
                    gx += J[n, i, j] * GZ[t, n, i]
                    if velocity_block >= 0:
                        gv += J[n, i, j] * GZ[t, n, velocity_block + i]
                    if command_block >= 0:
                        gu += J[n, i, j] * GZ[t, n, command_block + i]
                GX[t, n, j] += gx
                if velocity_block >= 0:
                    GX[t, n, d + j] += gv
                if command_block >= 0:
                    GU[t, n, j] += gu
