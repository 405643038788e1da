"""Checkpoints: a policy's weights with an experiment's config and extra data, in the one
versioned, checksummed file format of gamp_drake (loaded without running code)."""

from __future__ import annotations

import json
from dataclasses import asdict, is_dataclass
from pathlib import Path

from ..data import atomic_write

CHECKPOINT_KIND = "checkpoint"


def save_checkpoint(path, policy, config=None, extra: dict | None = None) -> Path:
    """Write `path` (the checkpoint: policy structure and weights, config, extra — tensors,
    arrays, numbers, strings, lists, dicts) atomically, then `path.with_suffix('.json')`, a
    readable copy of the config derived from it. Any policy kind with config()/from_config()."""
    from ..primitives.serialization import check_output_file, module_spec, write_artifact
    path = Path(path)
    if path.suffix == ".json":
        raise ValueError(f"path: {path} ends in .json, the suffix of the readable copy; use e.g. .pt")
    check_output_file(path.with_suffix(".json"))
    config_dict = asdict(config) if is_dataclass(config) else dict(config or {})
    spec = module_spec(policy)
    write_artifact(path, CHECKPOINT_KIND, {"policy": spec, "config": config_dict, "extra": extra or {}})
    text = json.dumps({"policy_config": spec["config"], "config": config_dict}, indent=2, default=str).encode()
    atomic_write(path.with_suffix(".json"), lambda f: f.write(text))
    return path


def load_checkpoint(path):
    """(policy, config dict, extra dict) from a checkpoint written by save_checkpoint; extra's
    arrays come back as tensors."""
    from ..primitives.serialization import policy_from_spec, read_artifact
    data = read_artifact(path, CHECKPOINT_KIND)
    try:
        policy = policy_from_spec(data["policy"])
    except (KeyError, TypeError, RuntimeError, ValueError, AttributeError) as exc:
        raise ValueError(f"{path}: the checkpoint's policy does not load ({exc})") from None
    return policy, data["config"], data["extra"]
