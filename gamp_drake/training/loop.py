"""The training loop shared by the adversarial trainers: steps until an iteration count or a
wall-clock budget, with a progress bar and a loss history."""

from __future__ import annotations

import copy
import time

import numpy as np
import torch
from tqdm.auto import tqdm


def adam(parameters, learning_rate: float) -> torch.optim.Adam:
    """The trainers' optimizer: Adam, fused (one pass per tensor, the same values to rounding)."""
    return torch.optim.Adam(parameters, lr=learning_rate, fused=True)


class TrainingLoop:
    """Mixin: subclasses define step() → loss, `iteration` and `history` (with "loss" and
    "seconds" lists), and a `progress_label`. Their steps end in `descend(loss)` (or
    `reject_step` when the rollouts diverged), which never lets a non-finite loss, gradient or
    parameter replace good parameters."""

    progress_label = "GAMP (Algorithm 1)"
    #: Consecutive rejected steps after which training stops with an error.
    max_rejected_steps = 5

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

    def scale_learning_rate(self, factor: float) -> None:
        """Multiply the optimizer's learning rate (the schedule's smaller rate once D_φ joins)."""
        for group in self.optimizer.param_groups:
            group["lr"] *= factor

    def train_with_learned_discriminator(self, iterations: int | None = None, seconds: float | None = None,
                                         config=None, progress: bool = True) -> dict:
        """The paper's schedule (§2.2) within one budget: D_q alone for config.start_fraction of
        the iterations and of the seconds, then D_q · D_φ (enable_neural_discriminator, the policy
        at a smaller learning rate) for the rest. history["neural_from_iteration"] records where
        the classifier joined."""
        from ..discriminators import NeuralDiscriminatorConfig
        config = config or NeuralDiscriminatorConfig()
        share = config.start_fraction
        first = None if iterations is None else int(round(share * iterations))
        self.train(iterations=first, seconds=None if seconds is None else share * seconds, progress=progress)
        self.history["neural_from_iteration"] = self.iteration
        self.enable_neural_discriminator(config)
        rest = None if iterations is None else iterations - first
        self.train(iterations=rest, seconds=None if seconds is None else (1 - share) * seconds, progress=progress)
        return self.history

    # Guarded optimizer steps -------------------------------------------------------------
    def descend(self, loss, parameters, grad_clip: float, backward=None) -> float:
        """Backpropagate `loss` and take the optimizer step on `parameters`, unless the loss or a
        gradient is not finite or the step makes a parameter non-finite: then the parameters go
        back to the last good ones (the optimizer's moments restart), the step counts as
        rejected, and `max_rejected_steps` rejections in a row raise. Returns the loss.
        backward: a callable that fills the parameters' gradients in place of loss.backward()
        (for a loss computed outside autograd: then `loss` is its value)."""
        value = float(loss.detach()) if isinstance(loss, torch.Tensor) else float(loss)
        _clear_gradients(self.optimizer)
        if not np.isfinite(value):
            return self.reject_step(f"the loss is {value}")
        (backward or loss.backward)()
        grads = [p.grad for p in parameters if p.grad is not None]
        norm = _total_norm(grads)  # NaN or inf if any gradient entry is
        if not np.isfinite(norm):
            return self.reject_step("a gradient is not finite")
        if grad_clip > 0 and norm > grad_clip:
            torch._foreach_mul_(grads, grad_clip / norm)
        good = [p.detach().clone() for p in parameters]
        self.optimizer.step()
        if not np.isfinite(_total_norm(parameters)):
            with torch.no_grad():
                torch._foreach_copy_(parameters, good)
            return self.reject_step("the step made a parameter non-finite")
        self.rejected_in_a_row = 0
        self.iteration += 1
        self.history["loss"].append(value)
        return value

    def reject_step(self, reason: str) -> float:
        """Count a step that changed nothing (the parameters are the last good ones); raise after
        max_rejected_steps in a row, naming the iteration and the likely cause."""
        self.rejected_in_a_row = getattr(self, "rejected_in_a_row", 0) + 1
        self.history.setdefault("rejected_steps", []).append([self.iteration, reason])
        _clear_gradients(self.optimizer)
        self.optimizer.state.clear()  # Adam's moments may carry the divergence
        if self.rejected_in_a_row >= self.max_rejected_steps:
            raise FloatingPointError(
                f"training diverged at iteration {self.iteration}: {self.rejected_in_a_row} steps in a row rejected "
                f"({reason}); the parameters are the last good ones. Likely cause: a learning rate too large "
                f"for these demonstrations (lower learning_rate), or dynamics that amplify the policy's noise")
        return float("nan")


def _clear_gradients(optimizer) -> None:
    """optimizer.zero_grad(set_to_none=True) without its profiler scope (the assignments are cheaper
    than entering it)."""
    for group in optimizer.param_groups:
        for parameter in group["params"]:
            parameter.grad = None


def _total_norm(tensors) -> float:
    """The 2-norm of all entries together (one fused call; NaN or inf if any entry is)."""
    tensors = [t.detach() for t in tensors]
    if not tensors:
        return 0.0
    return float(torch.linalg.vector_norm(torch.stack(torch._foreach_norm(tensors))))


def clip_grad_norm(parameters, max_norm: float) -> None:
    """Scale gradients to a total norm ≤ max_norm (torch's helper costs ~0.25 ms per call here,
    a twentieth of an Algorithm-1 iteration)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    norm = _total_norm(grads)
    if norm > max_norm:
        torch._foreach_mul_(grads, max_norm / norm)
