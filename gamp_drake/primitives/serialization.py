"""The one file format of every trained artifact (models, checkpoints): a torch file holding a
checksummed payload of tensors, numbers, strings, lists and dicts, read back with
`torch.load(weights_only=True)`, so opening a file never runs code from it."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
from pathlib import Path

import numpy as np
import torch

from ..data import atomic_write
from ..data.demonstrations import refuse_non_regular

FILE_FORMAT = "gamp_drake"
FILE_VERSION = 2


class ArtifactError(ValueError):
    """A file that is not a readable gamp_drake artifact; the message names the path."""


def to_safe(value):
    """`value` as what weights_only loading accepts: numpy arrays become tensors, tuples lists,
    dataclasses dicts, numpy scalars and paths Python values."""
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value).copy())
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_safe(dataclasses.asdict(value))
    if isinstance(value, dict):
        return {str(k): to_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_safe(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"not storable in a gamp_drake file: {type(value).__name__}")


def to_numpy(value):
    """Tensors in a loaded payload back to numpy arrays (nested)."""
    if isinstance(value, torch.Tensor):
        return value.numpy()
    if isinstance(value, dict):
        return {k: to_numpy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [to_numpy(v) for v in value]
    return value


def check_output_file(path) -> Path:
    """`path` as a file we may (over)write: a new name, or an existing regular file (never a
    device, a FIFO, a folder or a symlink to one); its folder is created. Raise before any work."""
    path = refuse_non_regular(Path(path))
    if path.parent.exists() and not path.parent.is_dir():
        raise ValueError(f"{path.parent}: is not a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{path.parent}: cannot create the folder ({exc.strerror})") from None
    if not os.access(path.parent, os.W_OK):
        raise ValueError(f"{path.parent}: not writable")
    return path


def write_artifact(path, kind: str, payload: dict) -> Path:
    """Write `payload` (see to_safe) as a `kind` artifact, atomically (an interrupted write
    leaves the previous file whole)."""
    path = check_output_file(path)
    inner = io.BytesIO()
    torch.save(to_safe(payload), inner)
    data = inner.getvalue()
    outer = io.BytesIO()
    torch.save({"format": FILE_FORMAT, "version": FILE_VERSION, "kind": kind,
                "sha256": hashlib.sha256(data).hexdigest(), "payload": data}, outer)
    atomic_write(path, lambda f: f.write(outer.getvalue()))
    return path


def read_artifact(path, kind: str | None = None) -> dict:
    """The payload of a file written by write_artifact (of `kind`, if given); errors name the
    path and what is wrong (missing, not ours, another version or kind, corrupted)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        outer = torch.load(path, weights_only=True)
    except Exception as exc:  # torch raises several types for foreign or truncated files
        raise ArtifactError(f"{path}: not a gamp_drake file ({type(exc).__name__})") from None
    if not isinstance(outer, dict) or outer.get("format") != FILE_FORMAT:
        raise ArtifactError(f"{path}: not a gamp_drake file")
    if outer.get("version") != FILE_VERSION:
        raise ArtifactError(f"{path}: format version {outer.get('version')}, this gamp_drake reads "
                            f"version {FILE_VERSION}")
    if kind is not None and outer.get("kind") != kind:
        raise ArtifactError(f"{path}: holds a {outer.get('kind')!r}, expected a {kind!r}")
    data = outer.get("payload")
    if not isinstance(data, bytes) or hashlib.sha256(data).hexdigest() != outer.get("sha256"):
        raise ArtifactError(f"{path}: checksum mismatch (the file is corrupted)")
    return torch.load(io.BytesIO(data), weights_only=True)


def module_spec(module) -> dict:
    """A policy or learned model as data: its config() and its parameters and buffers."""
    return {"config": module.config(), "state": {k: v.detach().clone() for k, v in module.state_dict().items()}}


def policy_from_spec(spec: dict):
    from ..policies.registry import policy_from_config
    policy = policy_from_config(spec["config"])
    policy.load_state_dict(spec["state"])
    return policy


def dynamics_spec(dynamics) -> dict:
    """The double integrator (its constants) or a learned ensemble (structure and parameters)."""
    from ..dynamics import DoubleIntegrator, PerturbedPointMassEnsemble
    if isinstance(dynamics, DoubleIntegrator):
        return {"kind": "DoubleIntegrator", "config": dynamics.to_dict()}
    if isinstance(dynamics, PerturbedPointMassEnsemble):
        return {"kind": "PerturbedPointMassEnsemble", "config": dynamics.to_dict(),
                "state": {k: v.detach().clone() for k, v in dynamics.state_dict().items()}}
    raise TypeError(f"dynamics: no file format for {type(dynamics).__name__}")


def dynamics_from_spec(spec: dict):
    from ..dynamics import DoubleIntegrator, PerturbedPointMassEnsemble
    if spec.get("kind") == "DoubleIntegrator":
        return DoubleIntegrator(**spec["config"])
    if spec.get("kind") == "PerturbedPointMassEnsemble":
        config = dict(spec["config"])
        config["surface"] = None if config.get("surface") is None else tuple(config["surface"])
        return PerturbedPointMassEnsemble.from_dict(config, spec["state"])
    raise ArtifactError(f"dynamics.kind: unknown {spec.get('kind')!r}")
