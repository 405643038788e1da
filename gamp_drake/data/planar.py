"""Planar demonstrations placed in 3-D (the Panda draws letters in a horizontal plane)."""

from __future__ import annotations

import numpy as np

from .demonstrations import Demonstrations


def letters_in_plane(demos: Demonstrations, origin, scale: float = 0.5, mass: float = 3.0,
                     name: str | None = None) -> Demonstrations:
    """2-D demos (positions (n, T, 2)) scaled by `scale` and placed in the horizontal plane
    through `origin` (3,): ξ = [p, ṗ] ∈ R⁶, u = mass · p̈ (the force on a point mass)."""
    if demos.state_dim != 4:
        raise ValueError(f"demos: expected 2-D demonstrations (state width 4), got {demos.state_dim}")
    origin = np.asarray(origin, float)
    if origin.shape != (3,):
        raise ValueError(f"origin: expected shape (3,), got {origin.shape}")
    n, T = demos.n_demos, demos.n_steps
    z = np.zeros((n, T, 1))
    pos = np.concatenate([scale * demos.positions, z], -1) + origin
    vel = np.concatenate([scale * demos.velocities, z], -1)
    acc = np.concatenate([scale * demos.control, z], -1)  # 2-D letters: u = ẍ (unit mass)
    return Demonstrations.from_positions(pos, demos.dt, velocities=vel, accelerations=acc, mass=mass,
                                         name=name or f"{demos.name}_3d",
                                         metadata={**demos.metadata, "origin": origin.tolist(), "scale": scale})
