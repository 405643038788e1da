"""Sweeps: a grid of units (an experiment at one setting and seed) fanned out on an executor,
gathered into one table (mean ± std over seeds) that is saved, as JSON and CSV, each time a
unit finishes; a rerun keeps the finished units and runs only the others."""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
from pathlib import Path

import numpy as np

from .base import Executor, TaskFailure


def expand_grid(axes: dict) -> list[dict]:
    """Every combination of the axes' values {name: [values]}, in the axes' order (the last
    axis varies fastest)."""
    for name, values in axes.items():
        if not isinstance(values, (list, tuple)) or not values:
            raise ValueError(f"{name}: expected a non-empty list of values, got {values!r}")
    names = list(axes)
    return [dict(zip(names, combo)) for combo in itertools.product(*(axes[n] for n in names))]


def unit_key(params: dict) -> str:
    """A unit's name in the results: its settings as name=value, comma-separated."""
    return ",".join(f"{k}={v}" for k, v in params.items())


def spec_hash(spec: dict) -> str:
    text = json.dumps(spec, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def summarize_units(units: dict, over: str = "seed") -> list[dict]:
    """One row per (setting without `over`, metric): mean, std (population) and count over the
    units that differ only in `over`, with the single values in `values` (in `over`'s order).
    Non-finite values (null) count in n and make the mean NaN: nothing is dropped silently."""
    groups: dict = {}
    for unit in units.values():
        params = {k: v for k, v in unit["params"].items() if k != over}
        group = groups.setdefault(unit_key(params), {"params": params, "by": {}})
        group["by"][unit["params"].get(over)] = unit["metrics"]
    rows = []
    for group in groups.values():
        by = dict(sorted(group["by"].items(), key=lambda kv: (str(type(kv[0])), kv[0])))
        metrics = list(dict.fromkeys(m for metrics in by.values() for m in metrics))
        for metric in metrics:
            values = [by[s].get(metric) for s in by]
            array = np.array([np.nan if v is None else v for v in values], float)
            rows.append({**group["params"], "metric": metric, "mean": float(array.mean()),
                         "std": float(array.std()), "n": len(values), over: list(by), "values": values})
    return rows


def table_csv(rows: list[dict], over: str = "seed") -> str:
    """The table as CSV: the settings, metric, mean, std, n, then the single values."""
    columns = list(dict.fromkeys(k for r in rows for k in r if k not in ("values", over)))
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(columns + [f"{over}s", "values"])
    for r in rows:
        writer.writerow([_cell(r.get(c)) for c in columns] + [" ".join(map(str, r[over])),
                                                              " ".join(_cell(v) for v in r["values"])])
    return text.getvalue()


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "nan" if not math.isfinite(value) else repr(value)
    return str(value)


def run_sweep(run_unit, grid: list[dict], executor: Executor, out, spec: dict, log=print,
              time_limit: float | None = None) -> dict:
    """Run run_unit(params) → {"metrics": {name: number}, ...} for every params of the grid not
    finished in `out` by an earlier run of the same spec, on `executor`. After each unit, `out`
    (JSON: spec, units, failures, table) and its .csv twin are rewritten atomically. A unit that
    raised, ran past `time_limit` seconds or lost its worker more often than the executor
    retries is listed in "failed" (rerun on the next run). Returns the results."""
    from ..data import atomic_write
    from ..data.jsonio import finite_for_json, write_json
    from ..primitives.serialization import check_output_file
    out = Path(out)
    if out.suffix.lower() == ".csv":
        raise ValueError(f"--out: {out} is the CSV twin's name; give the JSON path (F.json writes F.csv beside it)")
    csv_path = out.with_suffix(".csv")
    for path in (out, csv_path):
        check_output_file(path)
    keys = [unit_key(p) for p in grid]
    if len(set(keys)) != len(keys):
        raise ValueError("grid: two units have the same settings")
    digest = spec_hash(spec)
    results = {"spec": spec, "spec_hash": digest, "units": {}, "failed": {}, "table": [], "complete": False}
    if out.is_file():
        try:
            previous = json.loads(out.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"--out: {out} is not a readable sweep file ({exc})") from None
        if previous.get("spec_hash") != digest:
            raise ValueError(f"--out: {out} holds another sweep (spec hash {previous.get('spec_hash')}, this "
                             f"one's {digest}); give another --out or the same settings")
        results["units"] = {k: v for k, v in previous.get("units", {}).items() if k in keys}
        if results["units"]:
            log(f"sweep: {len(results['units'])} of {len(keys)} units kept from {out}")
    todo = [p for p, k in zip(grid, keys) if k not in results["units"]]

    def save():
        results["table"] = summarize_units({k: results["units"][k] for k in keys if k in results["units"]})
        write_json(out, results)
        text = table_csv(finite_for_json(results["table"])).encode()
        atomic_write(csv_path, lambda f: f.write(text))

    def on_result(index, value):
        params = todo[index]
        key = unit_key(params)
        if isinstance(value, TaskFailure):
            results["failed"][key] = value.message
            log(f"sweep: {key} failed: {value.message.strip().splitlines()[0] if value.message else ''}")
        elif not isinstance(value, dict) or not isinstance(value.get("metrics"), dict):
            results["failed"][key] = f"the unit returned {type(value).__name__}, expected {{'metrics': {{...}}}}"
            log(f"sweep: {key} failed: {results['failed'][key]}")
        else:
            results["failed"].pop(key, None)
            results["units"][key] = {"params": params, **value}
            log(f"sweep: {key} done ({len(results['units'])} of {len(keys)})")
        save()

    save()
    executor.map(run_unit, todo, desc="sweep", on_result=on_result, time_limit=time_limit)
    results["complete"] = not results["failed"] and len(results["units"]) == len(keys)
    save()
    return results
