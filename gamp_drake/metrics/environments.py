"""Metrics of a sampler in several test environments θ_f (the paper's tables)."""

from __future__ import annotations

import numpy as np

from .distribution import distribution_metrics


def evaluate_in_environments(sample_states, demos, environments: dict, n_samples: int = 20,
                             seed: int = 0) -> dict:
    """{env: MSE and BD against the demos' states} for one method.

    sample_states(params, n_samples, seed) → (n_samples, T, d_ξ) states of the method run in
    the dynamics `params`; every method gets the same seed, hence the same noise draws. Samples
    that left the finite range are counted as `diverged` and the metrics use the others (all
    of them diverged: the metrics are inf).
    """
    out = {}
    for name, params in environments.items():
        states = np.asarray(sample_states(params, n_samples, seed), float)
        finite = np.isfinite(states).all(axis=(1, 2))
        if finite.sum() >= 2:
            out[name] = distribution_metrics(demos.state, states[finite])
        else:
            out[name] = {"mse": float("inf"), "bd": float("inf")}
        if not finite.all():
            out[name]["diverged"] = int((~finite).sum())
    return out
