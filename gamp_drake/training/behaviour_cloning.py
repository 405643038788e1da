"""Behaviour cloning: maximum likelihood of the demonstrations' (ξ_t, u_t) pairs under a policy."""

from __future__ import annotations

import time

import torch


def fit_behaviour_cloning(policy, demos, iterations: int = 200, learning_rate: float = 0.1,
                          seconds: float | None = None) -> list[float]:
    """Maximize Σ_n Σ_t log π(u_t | ξ_t, t) (or log π(u_t | ξ_t, c) for time-independent
    policies, c the demos' context) over the policy's parameters with Adam (in place).

    The same fit initializes GAMP ("Imitation" in the paper) and is the behaviour-cloning
    baseline. Stops after `iterations` steps or `seconds`. Returns the mean negative
    log-likelihood per step at each iteration.
    """
    state = torch.as_tensor(demos.state)
    control = torch.as_tensor(demos.control)
    if hasattr(policy, "step_phase"):  # time-dependent: log π(u_t | ξ_t, t)
        phase = policy.step_phase(demos.n_steps)
        log_prob = lambda: policy.log_prob(state, control, phase)
    else:  # time-independent, with the demos' context if the policy takes one
        context = None
        if getattr(policy, "context_dim", 0):
            if demos.context is None:
                raise ValueError("demos.context: this policy takes a context; the demos have none")
            context = torch.as_tensor(demos.context).unsqueeze(1).expand(-1, demos.n_steps, -1)
        log_prob = lambda: policy.log_prob(state, control, context)
    optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    history, start = [], time.perf_counter()
    for _ in range(iterations):
        if seconds is not None and time.perf_counter() - start > seconds:
            break
        nll = -log_prob().mean()
        optimizer.zero_grad(set_to_none=True)
        nll.backward()
        optimizer.step()
        history.append(float(nll.detach()))
    return history
