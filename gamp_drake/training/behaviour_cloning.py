"""Behaviour cloning: maximum likelihood of the demonstrations' (ξ_t, u_t) pairs under a policy."""

from __future__ import annotations

import time

import torch

from .loop import adam


def fit_behaviour_cloning(policy, demos, iterations: int = 200, learning_rate: float = 0.1,
                          seconds: float | None = None, batch_size: int | None = None,
                          seed: int = 0) -> list[float]:
    """Maximize Σ_n Σ_t log π(u_t | ξ_t, t) (or log π(u_t | ξ_t, c) for time-independent
    policies, c the demos' context) over the policy's parameters with Adam (in place).

    The same fit initializes GAMP ("Imitation" in the paper) and is the behaviour-cloning
    baseline. Stops after `iterations` steps or `seconds`. batch_size (time-independent
    policies): fit on that many random (ξ, u[, c]) pairs per iteration (seeded), rather than on
    all n_demos · T of them, for networks whose full-batch pass is slow. Returns the mean
    negative log-likelihood per step (of the batch) at each iteration.
    """
    state = torch.as_tensor(demos.state)
    control = torch.as_tensor(demos.control)
    if hasattr(policy, "step_phase"):  # time-dependent: log π(u_t | ξ_t, t[, c])
        phase = policy.step_phase(demos.n_steps)
        if getattr(policy, "context_dim", 0):
            if demos.context is None:
                raise ValueError("demos.context: this policy takes a context; the demos have none")
            context = torch.tensor(demos.step_context())
            log_prob = lambda: policy.log_prob(state, control, phase, context)
        else:
            log_prob = lambda: policy.log_prob(state, control, phase)
    else:  # time-independent, with the demos' context if the policy takes one
        context = None
        if getattr(policy, "context_dim", 0):
            if demos.context is None:
                raise ValueError("demos.context: this policy takes a context; the demos have none")
            context = torch.tensor(demos.step_context())
        if batch_size is None:
            log_prob = lambda: policy.log_prob(state, control, context)
        else:
            if batch_size < 1:
                raise ValueError(f"batch_size: expected ≥ 1, got {batch_size}")
            flat = lambda a: None if a is None else a.reshape(-1, a.shape[-1])
            pairs = (flat(state), flat(control), flat(context))
            generator = torch.Generator().manual_seed(seed)

            def log_prob():
                idx = torch.randint(pairs[0].shape[0], (batch_size,), generator=generator)
                return policy.log_prob(*(None if a is None else a[idx] for a in pairs))
    optimizer = adam(policy.parameters(), learning_rate)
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
