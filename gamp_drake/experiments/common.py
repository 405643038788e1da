"""Helpers shared by the experiment modules."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..data import atomic_write


def json_default(value):
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value)}")


def write_json(path, data) -> None:
    """Serialize first, then write atomically: a failure leaves any previous file intact."""
    text = json.dumps(data, indent=2, default=json_default).encode()
    atomic_write(Path(path), lambda f: f.write(text))
