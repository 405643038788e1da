"""Policy kinds by name: the one place a saved policy's `config()["kind"]` is turned back into
its class (checkpoints and model files); a new policy type registers here."""

from __future__ import annotations

from .mlp import MLPGaussianPolicy
from .task_product import ProductOfPolicies, TimeProductOfPolicies
from .time_feedback import TimeFeedbackPolicy

POLICY_KINDS = {cls.__name__: cls for cls in
                (TimeFeedbackPolicy, MLPGaussianPolicy, ProductOfPolicies, TimeProductOfPolicies)}


def policy_from_config(config: dict):
    """A policy (untrained weights) from its `config()` dict; load its state_dict next."""
    kind = config.get("kind") if isinstance(config, dict) else None
    if kind not in POLICY_KINDS:
        raise ValueError(f"policy_config.kind: expected one of {sorted(POLICY_KINDS)}, got {kind!r}")
    return POLICY_KINDS[kind].from_config(config)
