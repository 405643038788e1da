"""The S→J moving-object dataset (paper, appendix B.2), built from the PbDlib S and J letters.

Construction (deterministic given the seed):
- 10 situations, each an object pose (p, θ): p = the mean S end point + [0.25, 0] m + U(±0.1 m)²,
  θ ~ U(−π/4, π/4). Situations 0–4 are for training, 5–9 for testing.
- 10 demonstrations per situation, demo j pairing S demo (j mod n_S) with J demo (j mod n_J)
  (a per-situation rotation of the pairing, so situations do not share identical pairs).
- Each demonstration lasts 400 steps at dt = 0.01 s: the S in the fixed (world) frame for the
  first 200 steps; then the J, taken relative to its own first point and placed in the object's
  frame, J_W(t) = p + R(θ) (J(t) − J(0)). The two are blended over steps 175–225 by the quintic
  smoothstep w (0 before, 1 after, continuous up to accelerations):
  x(t) = (1 − w) S(min(t, 199)) + w J_W(max(t − 200, 0)).
- Velocities and accelerations are the time gradients; the control is the acceleration (unit
  mass); the context is the object pose [p, vec(R(θ))] (ObjectFrameMap(2)'s layout).
"""

from __future__ import annotations

import numpy as np

from .demonstrations import Demonstrations

N_SITUATIONS, N_PER_SITUATION, HALF = 10, 10, 200


def build_moving_object_dataset(s_demos, j_demos, seed: int = 0, blend_half_width: int = 25):
    """(train, test) Demonstrations with the object pose as context (see the module's text)."""
    for label, d in (("s_demos", s_demos), ("j_demos", j_demos)):
        if d.n_steps != HALF or d.state_dim != 4:
            raise ValueError(f"{label}: expected 2-D letters of {HALF} steps, got "
                             f"{d.n_steps} steps and state width {d.state_dim}")
    rng = np.random.default_rng(seed)
    S, J = s_demos.positions, j_demos.positions
    nominal = S[:, -1].mean(0) + np.array([0.25, 0.0])
    t = np.arange(2 * HALF)
    u = np.clip((t - (HALF - blend_half_width)) / (2.0 * blend_half_width), 0.0, 1.0)
    w = u ** 3 * (10.0 - 15.0 * u + 6.0 * u ** 2)
    positions, contexts = [], []
    for situation in range(N_SITUATIONS):
        p = nominal + rng.uniform(-0.1, 0.1, 2)
        theta = rng.uniform(-np.pi / 4, np.pi / 4)
        R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        for j in range(N_PER_SITUATION):
            s = S[(j + situation) % len(S)]
            jj = J[(j + 2 * situation) % len(J)]
            j_world = p + (jj - jj[0]) @ R.T
            a = s[np.minimum(t, HALF - 1)]
            b = j_world[np.maximum(t - HALF, 0)]
            positions.append((1 - w)[:, None] * a + w[:, None] * b)
            contexts.append(np.concatenate([p, R.ravel()]))
    positions, contexts = np.array(positions), np.array(contexts)
    n_train = N_SITUATIONS // 2 * N_PER_SITUATION
    meta = {"source": "S→J moving-object blend", "seed": seed}
    make = lambda sl, split: Demonstrations.from_positions(
        positions[sl], s_demos.dt, context=contexts[sl], name=f"moving_object_{split}",
        metadata={**meta, "split": split})
    return make(slice(0, n_train), "train"), make(slice(n_train, None), "test")
