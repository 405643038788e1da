"""Executors for many independent simulations and trainings: a local process pool that always
returns (failures and time limits reported per item)."""

from .local import LocalExecutor, TaskFailure

__all__ = ["LocalExecutor", "TaskFailure"]
