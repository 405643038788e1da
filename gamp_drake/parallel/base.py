"""What every executor shares: the failure record, the settings' checks and the choice of a
backend by name."""

from __future__ import annotations

import math
import traceback
from dataclasses import dataclass

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class TaskFailure:
    """An item that did not produce a result: why (the exception, the time limit, a dead
    worker), and its index in the input."""

    index: int
    message: str


def failure_message(exc: BaseException) -> str:
    """The exception's type, text and the last frames: what a user reads in a report."""
    return f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}"


def check_workers(workers) -> int:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer ≥ 1, got {workers!r}")
    return workers


def check_time_limit(time_limit) -> float | None:
    if time_limit is None:
        return None
    if isinstance(time_limit, bool) or not isinstance(time_limit, (int, float)) or \
            not (time_limit > 0 and math.isfinite(time_limit)):
        raise ValueError(f"time_limit: expected a finite number of seconds > 0 or None, got {time_limit!r}")
    return float(time_limit)


def check_retries(retries) -> int:
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries: expected an integer ≥ 0, got {retries!r}")
    return retries


class Executor:
    """map(fn, items) → one result per item, in input order; an item that raised, exceeded its
    time limit or lost its worker more than `retries` times comes back as a TaskFailure. A
    finished item is handed to on_result(index, result) at once (in this process), so that a
    caller can save it before the others end. Executors are context managers (close() frees the
    workers)."""

    time_limit: float | None = None
    workers: int = 1

    def map(self, fn, items, *, time_limit=..., desc: str | None = None, on_result=None) -> list:
        raise NotImplementedError

    @property
    def parallel(self) -> bool:
        """True when items run outside this process (progress bars and logs of the items are
        then the workers')."""
        return self.workers > 1

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_executor(kind: str = "local", workers: int | None = None, address: str | None = None,
                  time_limit: float | None = None, retries: int = 1, progress: bool = False) -> Executor:
    """An executor by name: "local" (a process pool on this machine; workers default 2) or "ray"
    (actors on a Ray cluster at `address`, a local Ray if None; workers default: the cluster's
    CPUs)."""
    if kind not in BACKENDS:
        raise ValueError(f"executor: expected one of {BACKENDS}, got {kind!r}")
    if kind == "local":
        if address is not None:
            raise ValueError("ray_address: only the ray executor connects to a cluster")
        from .local import LocalExecutor
        return LocalExecutor(2 if workers is None else workers, time_limit=time_limit, retries=retries,
                             progress=progress)
    from .ray_executor import RayExecutor
    return RayExecutor(workers, address=address, time_limit=time_limit, retries=retries, progress=progress)


def as_executor(executor, default_workers: int = 2) -> Executor:
    """An Executor as given, a local pool of `executor` workers for an int, of default_workers
    for None."""
    if executor is None:
        executor = default_workers
    if isinstance(executor, Executor):
        return executor
    if isinstance(executor, int) and not isinstance(executor, bool):
        from .local import LocalExecutor
        return LocalExecutor(executor)
    raise TypeError(f"executor: expected an Executor (gamp_drake.parallel) or a worker count, got "
                    f"{type(executor).__name__}")
