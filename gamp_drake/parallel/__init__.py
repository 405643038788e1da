"""Executors for many independent simulations and trainings, one interface: map(fn, items) with
per-item time limits, failures reported per item, results in input order. `local`: a process
pool on this machine (the default); `ray`: actors on a Ray cluster (extra `cluster`)."""

from .base import BACKENDS, Executor, TaskFailure, as_executor, make_executor
from .local import LocalExecutor
from .ray_executor import RayExecutor

__all__ = ["BACKENDS", "Executor", "LocalExecutor", "RayExecutor", "TaskFailure", "as_executor", "make_executor"]
