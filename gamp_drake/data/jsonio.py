"""Results as JSON: numpy values converted, non-finite numbers as null (valid JSON), written
atomically."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .demonstrations import atomic_write


def json_default(value):
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value)}")


def number(value) -> float:
    """A figure read back from JSON (null stands for NaN or infinity) as a float."""
    return float("nan") if value is None else float(value)


def finite_for_json(value):
    """JSON has no NaN or infinity: such numbers become null (nested)."""
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return finite_for_json(value.tolist())
    if isinstance(value, dict):
        return {k: finite_for_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_for_json(v) for v in value]
    return value


def write_json(path, data) -> None:
    """Serialize first (valid JSON: non-finite numbers as null), then write atomically: a
    failure leaves any previous file intact."""
    text = json.dumps(finite_for_json(data), indent=2, default=json_default, allow_nan=False).encode()
    atomic_write(Path(path), lambda f: f.write(text))
