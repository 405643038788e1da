"""Random short chunks of demonstrations for chunked training of time-independent policies."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Chunks:
    """n chunks of `length` steps: which demo, where they start, their states, controls and
    context, and the (possibly perturbed) initial states to roll out from."""

    demo_index: np.ndarray   # (n,)
    start: np.ndarray        # (n,)
    state: np.ndarray        # (n, length, d_ξ)
    control: np.ndarray      # (n, length, d_u)
    context: np.ndarray | None
    initial_state: np.ndarray  # (n, d_ξ)


def sample_chunks(demos, n_chunks: int, length: int, rng: np.random.Generator,
                  initial_noise_std=0.0) -> Chunks:
    """Draw n_chunks chunks uniformly over demos and start steps; initial_noise_std (scalar or
    (d_ξ,)) perturbs the chunks' initial states ("GAMP + noise")."""
    if not 2 <= length <= demos.n_steps:
        raise ValueError(f"length: expected 2 ≤ length ≤ n_steps = {demos.n_steps}, got {length}")
    if n_chunks < 1:
        raise ValueError(f"n_chunks: expected ≥ 1, got {n_chunks}")
    demo = rng.integers(0, demos.n_demos, n_chunks)
    start = rng.integers(0, demos.n_steps - length + 1, n_chunks)
    steps = start[:, None] + np.arange(length)[None]
    state = demos.state[demo[:, None], steps]
    control = demos.control[demo[:, None], steps]
    noise = np.asarray(initial_noise_std, float) * rng.standard_normal((n_chunks, demos.state_dim))
    return Chunks(demo, start, state, control,
                  None if demos.context is None else demos.context[demo], state[:, 0] + noise)
