"""Helpers shared by the experiment modules."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, is_dataclass
from pathlib import Path

import numpy as np

from ..data.jsonio import finite_for_json, json_default, number, write_json  # noqa: F401 (re-exported)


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


def merge_unit(results: dict, update: dict) -> None:
    """A unit's part of the results, {key: {name: value}}, into the results."""
    if not isinstance(update, dict):
        raise TypeError(f"a unit returned {type(update).__name__}, expected its results {{key: {{name: value}}}}")
    for key, part in update.items():
        results.setdefault(key, {}).update(part)


def run_units(units: dict, results: dict, done_key: str, out=None, log=print, after_each=None,
              executor=None) -> dict:
    """Run each unit {name: function()} of an experiment that results[done_key] does not hold yet
    (from an earlier run, --resume). A unit returns its part of the results ({key: {name:
    value}}, merged here) or None when it wrote into `results` itself (only in this process). A
    failure is recorded in results["failed"] with its message and the run goes on; after each
    unit, after_each(results) and, with `out`, the results are rewritten atomically with
    `complete` false until the last. executor: run the units on it (gamp_drake.parallel; they
    must then return their part), each merged and saved as it finishes."""
    results["failed"] = {}
    todo = []
    for name in units:
        if name in results[done_key]:
            log(f"{name}: kept from the earlier run (--resume)")
        else:
            todo.append(name)

    def finished(name, update=None, error=None):
        if error is None:
            try:
                if update is not None:
                    if not (isinstance(update, dict) and isinstance(update.get(done_key), dict)
                            and name in update[done_key]):
                        raise TypeError(f"the unit returned no results[{done_key!r}][{name!r}]")
                    merge_unit(results, update)
                if name not in results[done_key]:
                    raise RuntimeError(f"the unit did not write results[{done_key!r}][{name!r}]")
            except Exception as exc:  # a malformed part fails its unit, not the run
                error = f"{type(exc).__name__}: {exc}"
        if error is not None:
            results[done_key].pop(name, None)  # a half-written unit is not a finished one
            results["failed"][name] = error
            log(f"{name}: failed: {error}")
        if after_each is not None:
            after_each(results)
        results["complete"] = False
        if out is not None:
            write_json(out, results)

    if executor is not None and executor.parallel and todo:
        from ..parallel import TaskFailure

        def on_result(index, value):
            name = todo[index]
            if isinstance(value, TaskFailure):
                finished(name, error=value.message.strip().splitlines()[0] if value.message else "failed")
            elif value is None:
                finished(name, error="TypeError: a unit run on an executor must return its results")
            else:
                finished(name, value)
        executor.map(_UnitRunner(units), todo, desc="units", on_result=on_result)
    else:
        for name in todo:
            try:
                update = units[name]()
            except Exception as exc:  # one unit's failure does not lose the others'
                finished(name, error=f"{type(exc).__name__}: {exc}")
            else:
                finished(name, update)
    results["complete"] = True
    if out is not None:
        write_json(out, results)
    return results


class _UnitRunner:
    """The units by name, called in a worker."""

    def __init__(self, units: dict):
        self.units = units

    def __call__(self, name):
        return self.units[name]()


def mean_over_seeds(runs: list, missing: list | None = None, path: str = "") -> object:
    """One run's structure with every figure the mean over the runs: numbers (bools excepted)
    and, element by element, lists and dicts of the same shape in every run; anything else
    (text, flags, lists whose lengths differ) is the first run's. null (NaN) stays in the mean.
    A dict entry that only some runs have (a unit that failed in a seed) is the mean over those
    that have it, and its path goes to `missing`."""
    first = runs[0]
    if isinstance(first, dict):
        keys = list(dict.fromkeys(k for r in runs if isinstance(r, dict) for k in r))
        out = {}
        for k in keys:
            having = [r[k] for r in runs if isinstance(r, dict) and k in r]
            if len(having) < len(runs) and missing is not None:
                missing.append(f"{path}{k}")
            out[k] = mean_over_seeds(having, missing, f"{path}{k}/")
        return out
    if isinstance(first, (list, tuple)):
        if all(isinstance(r, (list, tuple)) and len(r) == len(first) for r in runs):
            return [mean_over_seeds([r[i] for r in runs]) for i in range(len(first))]
        return first
    numeric = lambda v: v is None or (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool))
    if all(numeric(v) for v in runs) and any(v is not None for v in runs):
        return float(np.mean([np.nan if v is None else float(v) for v in runs]))
    return first


def run_seeds(run, config, seeds, out, folders=(), results_name: str | None = None, log=print) -> dict:
    """run(config, out, *folders) for each seed; one seed: exactly that run. Several: each
    seed's run writes beside `out` (OUT.seedS.json; for experiments whose `out` is a folder,
    results_name given: OUT/seed_S/), its plots and checkpoints in FOLDER/seed_S, each
    resumable on its own; the combined results (today's structure with each figure the mean over
    the seeds, plus "seeds" and "per_seed", the single runs) go to `out` (OUT/results_name)."""
    from dataclasses import asdict, replace
    from ..primitives.serialization import check_output_file
    seeds = list(seeds)
    if len(seeds) == 1:
        return run(replace(config, seed=seeds[0]), out, *folders)
    if out is not None:  # the combined file's place, before any run
        check_output_file(Path(out) if results_name is None else Path(out) / results_name)
    runs = []
    for i, seed in enumerate(seeds):
        log(f"seed {seed} ({i + 1} of {len(seeds)})")
        if out is None:
            here = None
        elif results_name is None:
            here = Path(out).with_name(f"{Path(out).stem}.seed{seed}{Path(out).suffix}")
        else:
            here = Path(out) / f"seed_{seed}"
        runs.append(run(replace(config, seed=seed), here,
                        *(None if f is None else Path(f) / f"seed_{seed}" for f in folders)))
    missing = []
    combined = mean_over_seeds(runs, missing)
    combined.update({"config": {**asdict(config), "seed": None}, "seeds": seeds, "per_seed": runs,
                     "config_hash": config_hash(replace(config, seed=seeds[0])) + f"+seeds{seeds}",
                     "missing_in_some_seeds": missing, "complete": all(r.get("complete", True) for r in runs),
                     "failed": {f"seed_{s}/{k}": v for s, r in zip(seeds, runs) for k, v in r.get("failed", {}).items()}})
    if out is not None:
        write_json(Path(out) if results_name is None else Path(out) / results_name, combined)
    return combined
