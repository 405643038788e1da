"""Helpers shared by the experiment modules."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, is_dataclass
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


def config_hash(config) -> str:
    """A short fingerprint of a run's config, written into its files so that results of
    different configs are never mixed (and --resume refuses a different config)."""
    data = asdict(config) if is_dataclass(config) else config
    text = json.dumps(finite_for_json(data), sort_keys=True, default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def resume_results(out, config, resume: bool) -> dict | None:
    """The finished units of an earlier run of the same config at `out` (--resume), or None.
    Raises if `out` holds another config's results, or is not one of our results files."""
    out = Path(out)
    if not resume or not out.is_file():
        return None
    try:
        previous = json.loads(out.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"--resume: {out} is not a readable results file ({exc})") from None
    if previous.get("config_hash") != config_hash(config):
        raise ValueError(f"--resume: {out} was written by another config (hash {previous.get('config_hash')}, "
                         f"this run's {config_hash(config)}); give another --out or the same settings")
    return previous


def run_units(units: dict, results: dict, done_key: str, out=None, log=print, after_each=None) -> dict:
    """Run each unit {name: function()} of an experiment that results[done_key] does not hold yet
    (from an earlier run, --resume): a failure is recorded in results["failed"] with its message
    and the run goes on; after each unit, after_each(results) and, with `out`, the results are
    rewritten atomically with `complete` false until the last."""
    results["failed"] = {}
    for name, run in units.items():
        if name in results[done_key]:
            log(f"{name}: kept from the earlier run (--resume)")
            continue
        try:
            run()
        except Exception as exc:  # one unit's failure does not lose the others'
            results[done_key].pop(name, None)  # a half-written unit is not a finished one
            results["failed"][name] = f"{type(exc).__name__}: {exc}"
            log(f"{name}: failed: {results['failed'][name]}")
        if after_each is not None:
            after_each(results)
        results["complete"] = False
        if out is not None:
            write_json(out, results)
    results["complete"] = True
    if out is not None:
        write_json(out, results)
    return results
