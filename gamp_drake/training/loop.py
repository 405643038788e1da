"""The training loop shared by the adversarial trainers: steps until an iteration count or a
wall-clock budget, with a progress bar and a loss history."""

from __future__ import annotations

import time

import numpy as np
import torch
from tqdm.auto import tqdm


class TrainingLoop:
    """Mixin: subclasses define step() → loss, `iteration` and `history` (with "loss" and
    "seconds" lists), and a `progress_label`."""

    progress_label = "GAMP (Algorithm 1)"

    def train(self, iterations: int | None = None, seconds: float | None = None,
              progress: bool = True, callback=None) -> dict:
        """Run step() until `iterations` steps or `seconds` of wall-clock time, whichever first."""
        if iterations is None and seconds is None:
            raise ValueError("iterations/seconds: give at least one stopping criterion")
        start = time.perf_counter()
        bar = tqdm(total=iterations if iterations else None, disable=not progress,
                   desc=self.progress_label, unit="it", leave=False)
        done = 0
        try:
            while True:
                if iterations is not None and done >= iterations:
                    break
                elapsed = time.perf_counter() - start
                if seconds is not None and elapsed >= seconds:
                    break
                loss = self.step()
                if not np.isfinite(loss):
                    raise FloatingPointError(f"loss became {loss} at iteration {self.iteration}")
                done += 1
                bar.update(1)
                if done % 50 == 0:
                    bar.set_postfix(loss=f"{loss:.3f}")
                if callback is not None:
                    callback(self)
        finally:
            bar.close()
        self.history["seconds"].append(time.perf_counter() - start)
        return self.history




def clip_grad_norm(parameters, max_norm: float) -> None:
    """Scale gradients to a total norm ≤ max_norm (torch's helper costs ~0.25 ms per call here,
    a twentieth of an Algorithm-1 iteration)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    norm = float(torch.sqrt(sum((g * g).sum() for g in grads)))
    if norm > max_norm:
        for g in grads:
            g.mul_(max_norm / norm)
