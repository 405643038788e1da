"""Executions of a policy on a system (simulated or real), in the Demonstrations layout."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .demonstrations import Demonstrations


@dataclass
class ExecutionRecord:
    """One execution in the Demonstrations layout of one demo: state (T, n), control (T, d_u)."""

    state: np.ndarray
    control: np.ndarray
    dt: float
    realtime_factor: float
    stopped: str | None = None  # why the run stopped early (unstable, simulator failure), if it did
    log_dq: float | None = None  # the DiscriminatorSystem's final log D_q, when one monitored the run

    @classmethod
    def failed(cls, message: str, state_dim: int = 6, control_dim: int = 3, dt: float = 0.01) -> "ExecutionRecord":
        """An execution that produced nothing (it raised, timed out or lost its worker): stopped,
        with the reason."""
        return cls(np.zeros((0, state_dim)), np.zeros((0, control_dim)), dt, 0.0,
                   stopped=f"execution failed: {message}")


def executions_to_demonstrations(records, name: str = "panda_executions") -> Demonstrations:
    """Stack ≥ 2 executions (cut to the shortest) into Demonstrations."""
    n = min(len(r.state) for r in records)
    return Demonstrations(state=np.stack([r.state[:n] for r in records]),
                          control=np.stack([r.control[:n] for r in records]),
                          dt=records[0].dt, name=name)


def as_execution_records(result, dt: float | None = None) -> list[ExecutionRecord]:
    """What an executor returned (Demonstrations, or a sequence of ExecutionRecord) as records:
    each demonstration of a Demonstrations becomes one finished execution."""
    if isinstance(result, Demonstrations):
        return [ExecutionRecord(s, c, result.dt, float("nan")) for s, c in zip(result.state, result.control)]
    records = list(result)
    for i, r in enumerate(records):
        if not isinstance(r, ExecutionRecord):
            raise TypeError(f"executions[{i}]: expected an ExecutionRecord or Demonstrations, got "
                            f"{type(r).__name__}")
    return records
