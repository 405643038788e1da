"""The training loop shared by the adversarial trainers: steps until an iteration count or a
wall-clock budget, with a progress bar and a loss history."""

from __future__ import annotations

import copy
import time

import numpy as np
import torch
from tqdm.auto import tqdm


class TrainingLoop:
    """Mixin: subclasses define step() → loss, `iteration` and `history` (with "loss" and
    "seconds" lists), and a `progress_label`."""

    progress_label = "GAMP (Algorithm 1)"

    #: Steps of the warm-up (on a copy) that compile every kernel a step uses: the first step
    #: refits q_samples from scratch, the second updates it with memory.
    warmup_steps = 2

    def warmup(self) -> float:
        """Run `warmup_steps` steps on a copy of the trainer, so that numba's first-call
        compilation (seconds on a cold cache) happens outside a wall-clock budget; the trainer
        itself is untouched. Returns the seconds it took."""
        start = time.perf_counter()
        clone = copy.deepcopy(self)
        for _ in range(self.warmup_steps):
            clone.step()
        return time.perf_counter() - start

    def train(self, iterations: int | None = None, seconds: float | None = None,
              progress: bool = True, callback=None) -> dict:
        """Run step() until `iterations` steps or `seconds` of wall-clock time, whichever first.
        With `seconds`, the clock starts after a warm-up (see warmup; its time is in
        history["warmup_seconds"]), so the budget is training time on a cold cache too."""
        if iterations is None and seconds is None:
            raise ValueError("iterations/seconds: give at least one stopping criterion")
        if iterations is not None and (isinstance(iterations, bool) or int(iterations) != iterations
                                       or iterations < 0):
            raise ValueError(f"iterations: expected an integer ≥ 0, got {iterations!r}")
        if seconds is not None and not (np.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"seconds: expected a finite number ≥ 0, got {seconds!r}")
        if seconds is not None:
            self.history.setdefault("warmup_seconds", []).append(self.warmup())
        start = time.perf_counter()
        # disable=None: quiet when output is not a terminal (a log gets no bar updates).
        bar = tqdm(total=iterations if iterations else None, disable=None if progress else True,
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
