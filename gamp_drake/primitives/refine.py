"""`refine`: Algorithm 2 (paper, section 3) with the user's own system in the loop."""

from __future__ import annotations

import copy
import dataclasses
import inspect
import warnings

import numpy as np
from tqdm.auto import tqdm

from ..data import as_execution_records
from ..metrics import distribution_metrics
from ..policies.time_feedback import latent_size
from ..training import Algorithm2, Algorithm2Config
from ..training.algorithm2 import mark_diverged
from .model import GampModel

#: The initial learned perturbation and force noise of the ensemble's members, as shares of
#: the demos' rms force: panda-draw's 5 N and 1 N on its 3 kg model drawing G (7.3 N rms).
PERTURBATION_SHARE = 0.7
FORCE_NOISE_SHARE = 0.14


def refine(model: GampModel, execute, iterations: int = 1, executions: int = 10, seed: int = 0, *,
           config: Algorithm2Config | None = None, progress: bool = True, callback=None,
           final_update: bool = True, evaluate_final: bool = True, **options):
    """Refine a time-feedback model from executions on a system: returns (refined model, report).

    execute(model, n, seed) → Demonstrations (or a list of ExecutionRecord, with `stopped` set
    for runs that ended early): n executions of `model`'s policy on the user's system (typically
    their own Drake diagram with `gamp_drake.systems.add_policy`), seeded by `seed`. An execute
    that takes the keywords `starts` (the n initial positions Algorithm 2 drew among the demos'
    starts) or `discriminator` ((q_data, q_samples) to monitor the runs, see
    DiscriminatorSystem) gets them; starts are positions (n, d), the first half of ξ1.
    Each iteration: (a) the policy is trained against an ensemble of learned models (point mass
    of the model's mass + MLP perturbation force + force noise, apparent mass learned per axis),
    (b) executed `executions` times, (c–d) the ensemble is fitted to the executions. After the
    last iteration (final_update) the policy is trained once more on the updated ensemble, and
    (evaluate_final) executed for the report's `final` figures. The refined model samples
    through the ensemble. callback(loop, i): after iteration i, with the Algorithm2 loop.
    config: a whole Algorithm2Config (its n_executions and seed then replace `executions` and
    `seed`). options: Algorithm2Config fields (policy_seconds, dynamics_seconds, policy_iterations,
    dynamics_iterations, n_members, ...). report: {"iterations": [per-iteration figures of
    Algorithm2.iterate: real (the executions' MSE and BD to the demos), model_vs_real_bd_before
    and _after (the ensemble's samples against the executions), gains, apparent_mass and
    force_noise_std per member and axis, log_dq (the DiscriminatorSystem's log D_q per execution
    where the executions were monitored, None otherwise), ...], "final": {...}, "config": {...}}.
    """
    if not isinstance(model, GampModel):
        raise TypeError(f"model: expected a GampModel, got {type(model).__name__}")
    if model.kind != "time_feedback":
        raise ValueError(f"model.kind: refine trains eq.-15 policies (time_feedback), got {model.kind!r}")
    if not callable(execute):
        raise TypeError("execute: expected a function execute(model, n, seed) → Demonstrations")
    try:
        inspect.signature(execute).bind(model, 2, 0)
    except TypeError:
        raise TypeError(f"execute: expected a function execute(model, n, seed) → Demonstrations; "
                        f"{getattr(execute, '__name__', execute)!r} has the signature {inspect.signature(execute)}") from None
    except ValueError:  # builtins without a signature: called as they are
        pass
    for name, value, low in (("iterations", iterations, 1), ("executions", executions, 2)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}: expected an integer ≥ {low}, got {value!r}")
    from .fit import check_seed
    check_seed(seed)
    cfg = _config(model, executions, seed, config, options)
    executions = cfg.n_executions  # a given config's, where it was given
    ensemble = copy.deepcopy(model.dynamics) if model.is_ensemble else None
    try:
        keywords = set(inspect.signature(execute).parameters)
    except ValueError:  # no signature to read: pass the three arguments only
        keywords = set()

    def executor(policy, starts, seeds, discriminator):
        extra = {k: v for k, v in (("starts", starts), ("discriminator", discriminator)) if k in keywords}
        return checked_executions(execute(model.with_policy(policy, dynamics=loop.ensemble), len(seeds),
                                          int(seeds[0]), **extra), model, len(seeds))

    loop = Algorithm2(model.demos, executor, cfg, policy=copy.deepcopy(model.policy), ensemble=ensemble)
    report = {"config": dataclasses.asdict(cfg), "iterations": []}
    bar = tqdm(total=iterations, desc="refine (Algorithm 2)", disable=None if progress else True, leave=False)
    try:
        for i in range(iterations):
            report["iterations"].append(loop.iterate(progress=progress))
            bar.update(1)
            if callback is not None:
                callback(loop, i)
    finally:
        bar.close()
    if not any(it.get("real") is not None for it in report["iterations"]):
        raise ValueError("execute: fewer than 2 finished executions in every iteration, so nothing was learned "
                         f"about the system (stopped: {[it['stopped'] for it in report['iterations']]})")
    final = {}
    if final_update:
        before = loop.policy_trainer.iteration
        final = {"gains": loop.update_policy(progress), "policy_iterations": loop.policy_trainer.iteration - before}
    refined = model.with_policy(loop.policy, dynamics=loop.ensemble)
    if evaluate_final:
        final_seed = cfg.seed * 100_000 + iterations * 1_000 + 500
        picks = np.random.default_rng(final_seed).integers(0, model.demos.n_demos, executions)
        starts = model.demos.state[picks, 0, :model.control_dim]
        extra = {k: v for k, v in (("starts", starts), ("discriminator", loop.discriminator_models()))
                 if k in keywords}
        records = mark_diverged(checked_executions(execute(refined, executions, final_seed, **extra), model,
                                                   executions))
        good = [r for r in records if r.stopped is None and len(r.state) >= model.n_steps]
        final.update({"n_executions": len(records), "n_used": len(good),
                      "stopped": [r.stopped for r in records if r.stopped is not None],
                      "real": distribution_metrics(model.demos.state, np.stack([r.state[:model.n_steps] for r in good]))
                      if len(good) >= 2 else None})
    report["final"] = final
    _warn_if_identical(loop)
    refined.history = {**model.history, "refine": report}
    return refined, report


def _config(model: GampModel, executions: int, seed: int, config, options) -> Algorithm2Config:
    """Algorithm2Config for this model: its mass, member forces scaled to the demos, the
    apparent mass learned per axis (the system's inertia is what a model gets wrong first)."""
    mass = float(model.dynamics.mass)
    rms_force = float(np.sqrt(np.mean(model.demos.control ** 2)))  # the model's commands: forces
    defaults = {"mass": mass, "n_executions": int(executions), "seed": int(seed), "learn_mass": True,
                "mass_spread": 0.3, "n_basis": model.policy.basis.n_basis,
                "perturbation_std": PERTURBATION_SHARE * rms_force,
                "force_noise_std": max(FORCE_NOISE_SHARE * rms_force, 1e-3)}
    if model.is_ensemble:
        defaults["n_members"] = model.dynamics.n_members
    base = dataclasses.asdict(config) if config is not None else defaults
    fields = {f.name for f in dataclasses.fields(Algorithm2Config)}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise TypeError(f"refine: unknown option(s) {unknown}; see gamp_drake.Algorithm2Config")
    base["n_latent"] = latent_size(model.policy)  # the policy refined is the model's
    base.update(options)
    if config is None:
        base.update(n_executions=int(executions), seed=int(seed))
    return Algorithm2Config(**base)


def checked_executions(result, model: GampModel, n: int):
    """What the user's execute returned, as ExecutionRecords of the model's shape; an error
    that says what execute got wrong otherwise."""
    if result is None:
        raise TypeError("execute: returned None; expected Demonstrations or a list of ExecutionRecord")
    try:
        records = as_execution_records(result)
    except TypeError as exc:
        raise TypeError(f"execute: {exc}") from None
    if len(records) != n:
        raise ValueError(f"execute: asked for {n} executions, returned {len(records)}")
    for i, r in enumerate(records):
        state, control = np.asarray(r.state), np.asarray(r.control)
        if state.ndim != 2 or (len(state) and state.shape[1] != model.state_dim):
            raise ValueError(f"execute: run {i} has states of shape {state.shape}; the model's are (T, {model.state_dim})")
        if control.ndim != 2 or (len(control) and control.shape[1] != model.control_dim):
            raise ValueError(f"execute: run {i} has commands of shape {control.shape}; the model's are "
                             f"(T, {model.control_dim})")
        if len(state) != len(control):
            raise ValueError(f"execute: run {i} has {len(state)} states and {len(control)} commands")
        if r.stopped is None and not np.isclose(r.dt, model.dt, rtol=1e-6):
            raise ValueError(f"execute: run {i} is logged every {r.dt} s; the model's step is {model.dt} s")
    return records


def _warn_if_identical(loop) -> None:
    """Executions without any spread are almost always a bug in `execute` (the same run
    returned n times, e.g. a logger's buffer stored without a copy)."""
    for executions in loop.executions:
        if np.allclose(executions.state, executions.state[:1], rtol=0.0, atol=1e-12):
            warnings.warn(f"execute: the {executions.n_demos} executions of {executions.name} are identical; "
                          "check that each run is seeded and its logs copied", stacklevel=3)
