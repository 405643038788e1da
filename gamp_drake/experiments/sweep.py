"""`gamp-drake sweep`: one experiment over a grid of letters × seeds × settings, each unit on the
chosen executor (gamp_drake.parallel.sweep gathers, saves and resumes)."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import re
import tomllib
from pathlib import Path

from ..parallel import LocalExecutor
from ..parallel.sweep import expand_grid, run_sweep, unit_key
from .common import number


def _quiet(*_args, **_kwargs):
    pass


def _failed(results: dict) -> None:
    if results.get("failed"):
        name, message = next(iter(results["failed"].items()))
        raise RuntimeError(f"{name}: {message}")


class _Experiment:
    """How a sweep runs one experiment: its config class (module, config_name, imported when
    needed), the axis of items it sweeps (None: none), defaults for sweep units, run → metrics."""

    item = None
    defaults: dict = {}
    module = config_name = ""

    @classmethod
    def config_class(cls):
        return getattr(importlib.import_module(f"{__package__}.{cls.module}"), cls.config_name)


class _Letters(_Experiment):
    module, config_name = "letters", "LettersConfig"
    item = "letter"
    iteration_fields = ("iterations",)

    @staticmethod
    def items(base: dict, chosen):
        from .letters import LettersConfig, dataset_sources
        return list(dataset_sources(LettersConfig(data_dir=base.get("data_dir"), letters=chosen)))

    @staticmethod
    def place(fields: dict, item) -> dict:
        return {**fields, "letters": [item]}

    @staticmethod
    def run(config, unit_dir, item) -> dict:
        from .letters import run_letters
        results = run_letters(config, progress=False, log=_quiet)
        _failed(results)
        metrics = {f"{method}/{env}/{name}": number(v[name])
                   for method, envs in results["letters"][item].items() for env, v in envs.items()
                   for name in ("mse", "bd")}
        if item in results["iterations"]:
            metrics["gamp/iterations"] = results["iterations"][item]
        for count, envs in results.get("gamp_curve", {}).get(item, {}).items():
            metrics.update({f"gamp/{env}/bd@{count}": number(v["bd"]) for env, v in envs.items()})
        if item in results.get("gamp_nn", {}):
            metrics["gamp_nn/iterations"] = results["gamp_nn"][item]["iterations"]
        return metrics


class _MovingObject(_Experiment):
    module, config_name = "moving_object", "MovingObjectConfig"
    iteration_fields = ("imitation_iterations", "adversarial_iterations")

    @staticmethod
    def run(config, unit_dir, item) -> dict:
        from .moving_object import run_moving_object
        results = run_moving_object(config, progress=False, log=_quiet)
        _failed(results)
        metrics = {}
        for row, variants in results["rows"].items():
            for variant, r in variants.items():
                prefix = f"{row}/{variant}"
                metrics[f"{prefix}/train_mae"] = number(r["train_mae"]["mean"])
                metrics[f"{prefix}/test_mae"] = number(r["test_mae"]["mean"])
                metrics[f"{prefix}/diverged"] = r["diverged"]
                if variant in results["iterations"][row]:
                    metrics[f"{prefix}/iterations"] = results["iterations"][row][variant]
        return metrics


class _HighDim(_Experiment):
    module, config_name = "high_dim", "HighDimConfig"
    iteration_fields = ("imitation_iterations", "iterations_per_eval")

    @staticmethod
    def run(config, unit_dir, item) -> dict:
        from .high_dim import run_high_dim
        results = run_high_dim(config, progress=False, log=_quiet)
        _failed(results)
        return {f"d{dim}/{key}": (number(r[key][-1]) if key != "diverged" else r[key])
                for dim, r in results["dims"].items() for key in ("log_final_dist", "log_final_std", "diverged")}


class _PandaDraw(_Experiment):
    module, config_name = "panda_draw", "PandaDrawConfig"
    item = "letter"
    iteration_fields = ("policy_iterations", "dynamics_iterations")
    defaults = {"record_html": False}  # a sweep's workers open no Meshcat servers

    @staticmethod
    def items(base: dict, chosen):
        return list(chosen) if chosen else [_PandaDraw.config_class()().letter]

    @staticmethod
    def place(fields: dict, item) -> dict:
        return {**fields, "letter": item}

    @staticmethod
    def run(config, unit_dir, item) -> dict:
        from .panda_draw import run_panda_draw
        results = run_panda_draw(config, unit_dir, log=_quiet, executor=LocalExecutor(1))
        _failed(results)
        metrics = {}
        for i, it in enumerate(results.get("iterations", [])):
            metrics[f"ensemble/iteration_{i}/real_bd"] = number((it.get("real") or {}).get("bd"))
            for key in ("model_vs_real_bd_before", "model_vs_real_bd_after", "heldout_model_vs_real_bd_before",
                        "heldout_model_vs_real_bd_after"):
                metrics[f"ensemble/iteration_{i}/{key}"] = number(it.get(key))
        if results["single_model"]["runs"]:
            metrics["single/first_execution_bd_median"] = number(results["single_model"]["first_execution_bd_median"])
        return metrics


class _Painting(_Experiment):
    module, config_name = "painting", "PaintingConfig"
    iteration_fields = ("gamp_iterations",)
    defaults = {"record_html": False}

    @staticmethod
    def run(config, unit_dir, item) -> dict:
        from .painting import run_painting
        results = run_painting(config, unit_dir, progress=False, log=_quiet, executor=LocalExecutor(1))
        _failed(results)
        metrics = {}
        for method, columns in results["rows"].items():
            for column, v in columns.items():
                metrics[f"{method}/{column}/bd"] = number(v["mean"])
                metrics[f"{method}/{column}/failed"] = results["failures"][method][column]["failed"]
        return metrics


EXPERIMENTS = {"letters": _Letters, "moving-object": _MovingObject, "high-dim": _HighDim,
               "panda-draw": _PandaDraw, "painting": _Painting}


def parse_settings(assignments, grid_file=None) -> dict:
    """{name: [values]} from NAME=V1,V2 assignments (a JSON list after = for values holding
    commas, e.g. hidden=[[64,64],[150,150]]) and a TOML file's [grid] (lists) and [fixed]
    (single values) tables."""
    axes = {}
    if grid_file is not None:
        try:
            data = tomllib.loads(Path(grid_file).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"--grid: {grid_file} is not a readable TOML file ({exc})") from None
        unknown = set(data) - {"grid", "fixed"}
        if unknown:
            raise ValueError(f"--grid: unknown tables {sorted(unknown)}; expected [grid] and [fixed]")
        for name, values in data.get("grid", {}).items():
            axes[name] = values if isinstance(values, list) else [values]
        for name, value in data.get("fixed", {}).items():
            axes[name] = [value]
    for text in assignments or []:
        name, sep, values = text.partition("=")
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.]*", name.strip()):
            raise ValueError(f"--set: expected NAME=V1,V2,…, got {text!r}")
        values = values.strip()
        if values.startswith("["):
            try:
                parsed = json.loads(values)
            except ValueError:
                raise ValueError(f"--set {name}: {values!r} is not a JSON list") from None
        else:
            parsed = [_scalar(v.strip()) for v in values.split(",")]
        if not isinstance(parsed, list) or not parsed:
            raise ValueError(f"--set {name}: expected at least one value")
        axes[name.strip()] = parsed
    return axes


def _scalar(text: str):
    try:
        return json.loads(text)
    except ValueError:
        return text


def build_config(cls, fields: dict):
    """cls(**fields), with dotted names (algorithm.time_reduction) set in nested config
    dataclasses; an unknown name raises naming the valid ones."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    flat, nested = {}, {}
    for name, value in fields.items():
        head, _, rest = name.partition(".")
        if head not in known:
            raise ValueError(f"--set {name}: {cls.__name__} has no setting {head!r} (settings: "
                             f"{', '.join(sorted(known))})")
        if rest:
            nested.setdefault(head, {})[rest] = value
        elif isinstance(getattr(cls(), name), tuple) and not isinstance(value, (list, tuple)):
            flat[name] = (value,)  # one element of a tuple setting (methods=gamp)
        else:
            flat[name] = value
    for head, values in nested.items():
        inner = flat[head] if dataclasses.is_dataclass(flat.get(head)) else getattr(cls(), head)
        if not dataclasses.is_dataclass(inner):
            raise ValueError(f"--set {head}.…: {head} is not a nested config")
        flat[head] = build_config(type(inner), {**dataclasses.asdict(inner), **values})
    return cls(**flat)


@dataclasses.dataclass(frozen=True)
class SweepUnit:
    """One unit, run in a worker: the experiment at params (item, seed, settings)."""

    experiment: str
    base: tuple        # (name, value) settings common to every unit
    units_dir: str

    def config(self, params: dict):
        adapter = EXPERIMENTS[self.experiment]
        fields = {**adapter.defaults, **dict(self.base)}
        fields.update({k: v for k, v in params.items() if k != adapter.item})
        if adapter.item is not None:
            fields = adapter.place(fields, params[adapter.item])
        return build_config(adapter.config_class(), fields)

    def __call__(self, params: dict) -> dict:
        import torch
        torch.set_num_threads(1)
        adapter = EXPERIMENTS[self.experiment]
        key = unit_key(params)
        # Readable and unique: the cleaned key may merge distinct keys, its hash does not.
        unit_dir = Path(self.units_dir) / (re.sub(r"[^A-Za-z0-9_.=,-]", "_", key)[:80] + "-"
                                           + hashlib.sha256(key.encode()).hexdigest()[:8])
        metrics = adapter.run(self.config(params), unit_dir, params.get(adapter.item))
        return {"metrics": metrics}


def sweep(experiment: str, out, *, seeds=(0,), items=None, iterations: int | None = None,
          data_dir: str | None = None, settings: dict | None = None, executor=None, log=print,
          time_limit: float | None = None) -> dict:
    """Run `experiment` for every item (letters: the letters; panda-draw: --letter values) ×
    seed × combination of settings {name: [values]} on `executor` (default a local pool of 2);
    `iterations` sets every iteration cap of the experiment (the seconds budgets still apply:
    raise them, e.g. settings {"seconds": [600]}, for units that do not depend on the load);
    time_limit: seconds a unit may take before it is stopped and reported. Every unit's config
    is built (validated) before any work. Writes `out` (JSON) and its .csv twin."""
    if experiment not in EXPERIMENTS:
        raise ValueError(f"--experiment: expected one of {sorted(EXPERIMENTS)}, got {experiment!r}")
    adapter = EXPERIMENTS[experiment]
    seeds = list(seeds)
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"--seeds: expected integers ≥ 0, got {seeds}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds: {seeds} repeats a seed")
    if items is not None and adapter.item is None:
        raise ValueError(f"--letters: {experiment} has no letter axis")
    if iterations is not None and (isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1):
        raise ValueError(f"--iterations: expected an integer ≥ 1, got {iterations!r}")
    settings = dict(settings or {})
    for reserved in ("seed", "letters", "letter", "data_dir"):
        if reserved in settings:
            raise ValueError(f"--set {reserved}: give it with its own option (--seeds, --letters, --data-dir)")
    base = {}
    from ..data import default_data_dir
    takes_data = "data_dir" in {f.name for f in dataclasses.fields(adapter.config_class())}
    if experiment == "letters":  # resolved here: the workers' environment may differ
        from .letters import LASA
        base["data_dir"] = str(data_dir or default_data_dir() or LASA)
    elif takes_data and (data_dir or default_data_dir()) is not None:
        base["data_dir"] = str(data_dir or default_data_dir())
    elif data_dir is not None:
        raise ValueError(f"--data-dir: {experiment} reads no data folder")
    if iterations is not None:
        base.update({name: iterations for name in adapter.iteration_fields})
    axes = {}
    if adapter.item is not None:
        axes[adapter.item] = adapter.items(base, items)
    axes.update(settings)
    axes["seed"] = seeds
    grid = expand_grid(axes)
    out = Path(out)
    unit = SweepUnit(experiment, tuple(sorted(base.items())), str(out.parent / f"{out.stem}_units"))
    for params in grid:  # every config validated before any work
        unit.config(params)
    spec = {"experiment": experiment, "axes": axes, "base": base}
    log(f"sweep: {experiment}, {len(grid)} units ({' × '.join(f'{len(v)} {k}' for k, v in axes.items())})")
    owned = executor is None
    executor = LocalExecutor(2) if owned else executor
    try:
        return run_sweep(unit, grid, executor, out, spec, log, time_limit=time_limit)
    finally:
        if owned:
            executor.close()
