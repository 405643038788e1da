"""Checkpoints: policy weights + experiment config, written atomically."""

from __future__ import annotations

import io
import json
from dataclasses import asdict, is_dataclass
from pathlib import Path

import torch

from ..data import atomic_write

CHECKPOINT_VERSION = 1


def save_checkpoint(path, policy, config=None, extra: dict | None = None) -> Path:
    """Write `path` (torch file) and `path.with_suffix('.json')` (the config, readable).

    Both go through a temporary file and a rename: an interrupted or failed save leaves the
    previous checkpoint intact.
    """
    path = Path(path)
    config_dict = asdict(config) if is_dataclass(config) else dict(config or {})
    payload = {"version": CHECKPOINT_VERSION, "policy_config": policy.config(),
               "policy_state": {k: v.detach().clone() for k, v in policy.state_dict().items()},
               "config": config_dict, "extra": extra or {}}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write(path, lambda f: f.write(buffer.getvalue()))
    text = json.dumps({"policy_config": payload["policy_config"], "config": config_dict}, indent=2,
                      default=str).encode()
    atomic_write(path.with_suffix(".json"), lambda f: f.write(text))
    return path


def load_checkpoint(path):
    """(policy, config dict, extra dict) from a checkpoint written by save_checkpoint."""
    from ..policies import TimeFeedbackPolicy
    kinds = {"TimeFeedbackPolicy": TimeFeedbackPolicy}
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    payload = torch.load(path, weights_only=False)
    if payload.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"version: checkpoint {path} has version {payload.get('version')}, "
                         f"expected {CHECKPOINT_VERSION}")
    kind = payload["policy_config"].get("kind")
    if kind not in kinds:
        raise ValueError(f"policy_config.kind: unknown policy kind {kind!r}")
    policy = kinds[kind].from_config(payload["policy_config"])
    policy.load_state_dict(payload["policy_state"])
    return policy, payload["config"], payload["extra"]
