"""`gamp-drake painting`: adaptation on the Panda (paper, section 4.1 and its Bhattacharyya table).

The brush dips in a fixed paint container and wipes the top face of a box whose pose (6-DoF)
changes (data/painting.py generates 7 demonstrations, T = 225 at dt = 0.02 s). GAMP learns a
product of three eq.-(15) time-dependent feedback policies for acceleration control of the
joints (state [q, q̇] ∈ R¹⁴, command q̈ ∈ R⁷, double-integrator model): in joint space, in the
tool's pose in the world, and in the tool's pose in the box frame (position + rotation vector
relative to the tool pointing down, angular-velocity rates, Jacobians and J̇q̇ from the torch
kinematics). Discriminator: a Gaussian per time step in each of the three spaces, multiplied
(eq. 6: one block-diagonal TimeGaussian). Initialization: behaviour cloning of the product.
Baseline: a ProMP over the joint trajectories conditioned on the box pose (joint Gaussian
over weights and context), its trajectories tracked by a joint PD + feed-forward acceleration.
Both run in the hardware-equivalent diagram (systems/painting.py: inverse dynamics, the box
held still at the context pose). Metric: Bhattacharyya distance between Gaussians of the final
tool pose in the box frame, the 7 demonstrations vs the executions at a context; contexts: the
training ones and test ones drawn from the Gaussian of the demonstrated box poses with its
standard deviation scaled by σ_c (the same standard-normal draws for every σ_c and method).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from ..data import atomic_write
from ..data.painting import box_context, build_painting_dataset
from ..discriminators import NeuralDiscriminatorConfig
from ..training import TimeProductConfig, build_time_product_trainer
from ..baselines import promp_tracker  # noqa: F401 (re-exported)
from ..systems.painting import (TOOL_DOWN, final_box_poses, final_pose_bd,  # noqa: F401 (re-exported)
                                painting_task_maps)
from .common import config_hash, number, resume_results, run_units

SIGMA_LABELS = {1.0: "sigma_1", math.sqrt(2.0): "sigma_1.41", 2.0: "sigma_2"}


@dataclass
class PaintingConfig:
    """Settings of the painting experiment (defaults: the measured protocol of docs/experiments.md)."""

    n_demos: int = 7
    seed: int = 0
    n_test_contexts: int = 20
    sigma_scales: tuple = (1.0, math.sqrt(2.0), 2.0)
    n_executions: int = 10
    # GAMP: the product of three eq.-15 experts, BC initialization, then Algorithm 1 (defaults:
    # TimeProductConfig's, measured on this task).
    n_basis: int = TimeProductConfig.n_basis
    kp_init: float = TimeProductConfig.kp_init
    kp_max: float = TimeProductConfig.kp_max
    kv_max: float = TimeProductConfig.kv_max
    full_noise: bool = TimeProductConfig.full_noise
    bc_iterations: int = TimeProductConfig.bc_iterations
    bc_learning_rate: float = TimeProductConfig.bc_learning_rate
    gamp_seconds: float = 90.0        # wall-clock budget of the adversarial phase
    gamp_iterations: int | None = None
    n_samples: int = TimeProductConfig.n_samples
    learning_rate: float = TimeProductConfig.learning_rate
    q_reg: float = TimeProductConfig.q_reg
    q_data_shrinkage: float = TimeProductConfig.q_data_shrinkage
    features: str = TimeProductConfig.features  # "state_control": each space's command in its discriminator
    time_reduction: str | float = TimeProductConfig.time_reduction  # eq. 8's steps: "mean", "sum", a temperature
    compiled: bool = TimeProductConfig.compiled  # False: the per-step torch graph (the reference)
    neural_discriminator: bool = False  # D_q · D_φ (eq. 8) on the paper's schedule within the budget
    neural: NeuralDiscriminatorConfig = field(default_factory=NeuralDiscriminatorConfig)
    # ProMP baseline.
    promp_basis: int = 20
    # Ridge on the context covariance (7 poses, 12-D context): "loo" chooses it among
    # PROMP_CONTEXT_REGS by leave-one-out over the training poses (painting.json "promp_context_reg");
    # a number fixes it.
    promp_context_reg: float | str = "loo"
    promp_gains: tuple = (100.0, 20.0)  # joint PD (1/s², 1/s) around each sampled trajectory
    # Metric: covariance floor of the final-pose Gaussians ((m², rad²): 2 mm, 0.01 rad).
    bd_reg: tuple = (4e-6, 1e-4)
    record_html: bool = True
    evaluate_imitation: bool = True   # also execute the BC initialization (the "imitation" row)
    evaluate_promp: bool = True       # the ProMP row (independent of GAMP's settings: off for GAMP ablations)

    def gamp(self) -> TimeProductConfig:
        return TimeProductConfig(**{f.name: getattr(self, f.name) for f in fields(TimeProductConfig)})

    def __post_init__(self):
        if isinstance(self.neural, dict):
            self.neural = NeuralDiscriminatorConfig(**self.neural)
        if self.promp_context_reg != "loo" and (isinstance(self.promp_context_reg, bool) or not (
                isinstance(self.promp_context_reg, (int, float))
                                                    and np.isfinite(self.promp_context_reg)
                                                    and self.promp_context_reg > 0)):
            raise ValueError(f"promp_context_reg: expected 'loo' or a number > 0, got {self.promp_context_reg!r}")
        for name in ("n_demos", "n_executions", "n_samples", "n_basis", "promp_basis"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name}: expected ≥ 2, got {getattr(self, name)}")
        if not (np.isfinite(self.gamp_seconds) and self.gamp_seconds > 0):
            raise ValueError(f"gamp_seconds: expected a finite number > 0, got {self.gamp_seconds}")
        for name in ("gamp_iterations",):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name}: expected an integer ≥ 1 or None, got {getattr(self, name)}")
        if self.bc_iterations < 0:
            raise ValueError(f"bc_iterations: expected ≥ 0, got {self.bc_iterations}")
        if self.n_test_contexts < 0:
            raise ValueError(f"n_test_contexts: expected ≥ 0, got {self.n_test_contexts}")
        if any(not s > 0 for s in self.sigma_scales):
            raise ValueError(f"sigma_scales: expected positive scales, got {self.sigma_scales}")
        self.gamp()  # GAMP's own settings (TimeProductConfig) checked before any work too


PROMP_CONTEXT_REGS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)


def draw_test_contexts(demos, config: PaintingConfig) -> dict:
    """{label: (n_test, 12)}: box poses from N(mean, (σ_c · std)²) of the demonstrated poses."""
    poses = np.asarray(demos.metadata["box_poses"], float)
    mean, std = poses.mean(0), poses.std(0, ddof=1)
    draws = np.random.default_rng([config.seed, 7]).standard_normal((config.n_test_contexts, 6))
    out = {}
    for scale in config.sigma_scales:
        label = SIGMA_LABELS.get(scale, f"sigma_{scale:.2f}")
        out[label] = np.array([box_context(mean + scale * std * d) for d in draws])
    return out


def train_gamp(demos, config: PaintingConfig, progress: bool = True, log=print):
    """(policy, its BC initialization, figures): BC of the product, then Algorithm 1 with the
    per-space discriminator (gamp_drake.training.build_time_product_trainer)."""
    import copy
    start = time.perf_counter()
    trainer, nll = build_time_product_trainer(demos, painting_task_maps(), config.gamp())
    bc_seconds = time.perf_counter() - start
    imitation = copy.deepcopy(trainer.policy)
    trainer.progress_label = "GAMP (painting)"
    if config.neural_discriminator:
        trainer.train_with_learned_discriminator(iterations=config.gamp_iterations, seconds=config.gamp_seconds,
                                                 config=config.neural, progress=progress)
    else:
        trainer.train(iterations=config.gamp_iterations, seconds=config.gamp_seconds, progress=progress)
    seconds = time.perf_counter() - start
    log(f"painting: GAMP trained in {seconds:.1f} s (BC {bc_seconds:.1f} s, NLL {nll[0]:.1f} → {nll[-1]:.2f}; "
        f"{trainer.iteration} adversarial iterations, loss {trainer.history['loss'][0]:.2f} → "
        f"{trainer.history['loss'][-1]:.2f})")
    return trainer.policy, imitation, {"train_seconds": seconds, "bc_seconds": bc_seconds,
                                       "bc_nll": [nll[0], nll[-1]], "gamp_iterations": trainer.iteration,
                                       "neural_from_iteration": trainer.history.get("neural_from_iteration"),
                                       "gamp_loss": trainer.history["loss"]}


def evaluate(method: str, make_jobs, contexts: dict, demo_final, config: PaintingConfig,
             duration: float, executor=None) -> tuple[dict, dict, dict]:
    """Run the executions of every context column; (rows {column: {mean, std, per_context}},
    failure counts {column: {executions, failed, reasons}}, the first context's final poses
    and number of stopped runs per column, for the plot)."""
    from ..systems.painting import execute_painting_many
    rows, failures, first = {}, {}, {}
    for column, ctx in contexts.items():
        policies, seeds = make_jobs(column, ctx)
        runs = execute_painting_many(policies, ctx, seeds, duration, executor=executor)
        bds, n_fail, reasons, n_stopped, n_unusable = [], 0, [], 0, 0
        for c, executions in zip(ctx, runs):
            n_fail += sum(e.failure is not None for e in executions)
            reasons += [e.failure for e in executions if e.failure is not None]
            # Every execution that logged a state counts, at its final pose: a stopped run (too
            # fast, a simulator failure) at the pose where it stopped, one that left a joint limit
            # at its last pose. Runs that logged nothing cannot, and are counted apart.
            usable = [e for e in executions if len(e.state)]
            n_stopped += sum(len(e.state) < demo_final["n_steps"] for e in usable)
            n_unusable += len(executions) - len(usable)
            final = (final_box_poses(np.stack([e.state[-1:] for e in usable]), np.repeat(c[None], len(usable), 0))
                     if usable else np.zeros((0, 6)))
            if column not in first:
                first[column] = (final, sum(len(e.state) < demo_final["n_steps"] for e in executions))
            bds.append(final_pose_bd(demo_final["poses"], final, config.bd_reg) if len(usable) >= 2 else float("nan"))
        bds = np.array(bds)
        finite = np.isfinite(bds).any()
        rows[column] = {"mean": float(np.nanmean(bds)) if finite else float("nan"),
                        "std": float(np.nanstd(bds)) if finite else float("nan"),
                        "per_context": bds.tolist(), "contexts_without_metric": int((~np.isfinite(bds)).sum())}
        failures[column] = {"executions": int(sum(len(e) for e in runs)), "failed": n_fail,
                            "stopped_in_metric": n_stopped, "without_metric": n_unusable,
                            "reasons": sorted(set(reasons))[:10]}
    return rows, failures, first


def run_painting(config: PaintingConfig, out, progress: bool = True, log=print, resume: bool = False,
                 executor=None) -> dict:
    """Training (its checkpoints) and each method's evaluation are units: painting.json is
    rewritten atomically after every one (failures recorded, `config_hash`, `complete`), and
    resume=True keeps the units an earlier run of the same config finished (the trained
    policies come back from their checkpoints). executor: where the executions run
    (gamp_drake.parallel; default a local pool of 2 processes)."""
    from ..baselines.promp import ContextualProMP
    from ..primitives.serialization import check_output_file
    from ..training import load_checkpoint, save_checkpoint
    out = Path(out)
    check_output_file(out / "painting.json")  # before any work
    demos = build_painting_dataset(config.n_demos, seed=config.seed)
    duration = demos.n_steps * demos.dt
    demo_final = {"poses": final_box_poses(demos.state, demos.context), "n_steps": demos.n_steps}
    contexts = {"train": demos.context, **draw_test_contexts(demos, config)}
    results = resume_results(out / "painting.json", config, resume)
    if results is None:
        results = {"config": asdict(config), "config_hash": config_hash(config), "units": {}}
    trained = {}

    def train_unit():
        policy, imitation, training = train_gamp(demos, config, progress, log)
        extra = {"train_seconds": training["train_seconds"], "config_hash": config_hash(config)}
        save_checkpoint(out / "painting_gamp.pt", policy, config, extra=extra)
        save_checkpoint(out / "painting_imitation.pt", imitation, config, extra=extra)
        losses = np.array(training["gamp_loss"])
        atomic_write(out / "painting_losses.npz", lambda f: np.savez(f, gamp_loss=losses), suffix=".npz")
        trained.update(gamp=policy, imitation=imitation)
        results["units"]["train"] = {k: v for k, v in training.items() if k != "gamp_loss"}

    def trained_policy(name):
        if name not in trained:  # a resumed run: the policy of the earlier run's training unit
            if "train" not in results["units"]:
                raise RuntimeError("the training unit did not finish; nothing to evaluate")
            policy, _, extra = load_checkpoint(out / f"painting_{name}.pt")
            if extra.get("config_hash") != config_hash(config):
                raise ValueError(f"painting_{name}.pt: written by another config (hash {extra.get('config_hash')})")
            trained[name] = policy
        return trained[name]

    def seeds(column, ctx):
        base = 1000 * (list(contexts).index(column) + 1)
        return [[base + 10 * i + k for k in range(config.n_executions)] for i in range(len(ctx))]

    joint = {}
    promp_rng = np.random.default_rng([config.seed, 11])  # one stream over the columns, in order

    def promp_jobs(column, ctx):
        if "promp" not in joint:
            reg = config.promp_context_reg
            if reg == "loo":
                reg, errors = ContextualProMP.choose_context_reg(demos, PROMP_CONTEXT_REGS, n_basis=config.promp_basis)
                results["promp_context_reg"] = {"chosen": reg, "loo_mse": {f"{k:g}": v for k, v in errors.items()}}
                log(f"painting: ProMP context ridge {reg:g} by leave-one-out")
            joint["promp"] = ContextualProMP.fit(demos, n_basis=config.promp_basis, context_reg=reg)
        return ([promp_tracker(joint["promp"].condition(c), demos.n_steps, demos.dt, config.promp_gains, promp_rng,
                               config.n_executions) for c in ctx], seeds(column, ctx))

    def method_unit(method):
        jobs = promp_jobs if method == "promp" else (
            lambda column, ctx: ([trained_policy(method)] * len(ctx), seeds(column, ctx)))
        start = time.perf_counter()
        rows, failures, finals = evaluate(method, jobs, contexts, demo_final, config, duration, executor)
        log(f"painting: {method} executions in {time.perf_counter() - start:.0f} s")
        results["units"][method] = {"rows": rows, "failures": failures,
                                    "finals": {c: [f.tolist(), n] for c, (f, n) in finals.items()}}

    methods = (["promp"] if config.evaluate_promp else []) + ["gamp"] + (["imitation"] if config.evaluate_imitation
                                                                          else [])
    units = {"train": train_unit, **{m: (lambda m=m: method_unit(m)) for m in methods}}
    run_units(units, results, "units", out / "painting.json", log, after_each=_summarize)
    _summarize(results)
    if results.get("rows") and "train_seconds" in results:
        log(format_table(results))
        finals = {m: {c: (np.asarray(f, float).reshape(-1, 6), n) for c, (f, n) in results["units"][m]["finals"].items()}
                  for m in methods if m in results["units"]}
        plot_final_poses(out / "painting_final_poses.png", finals, demo_final)
    if config.record_html and "train" in results["units"]:
        record_html(out, trained_policy("gamp"), contexts, duration, config)
    return results


def _summarize(results: dict) -> None:
    """The figures of the finished units, under the keys painting has always written."""
    units = results["units"]
    evaluated = {m: u for m, u in units.items() if m != "train"}
    results["rows"] = {m: {c: {"mean": v["mean"], "std": v["std"]} for c, v in u["rows"].items()}
                       for m, u in evaluated.items()}
    results["per_context"] = {m: {c: v["per_context"] for c, v in u["rows"].items()} for m, u in evaluated.items()}
    results["failures"] = {m: u["failures"] for m, u in evaluated.items()}
    if "train" in units:
        results["training"] = units["train"]
        results["train_seconds"] = units["train"]["train_seconds"]


def format_table(summary: dict) -> str:
    columns = list(next(iter(summary["rows"].values())))
    head = "| method | " + " | ".join(columns) + " |"
    lines = [head, "|" + "---|" * (len(columns) + 1)]
    for method, row in summary["rows"].items():
        lines.append(f"| {method} | " + " | ".join(f"{number(row[c]['mean']):.2f} ± {number(row[c]['std']):.2f}" for c in columns) + " |")
    fails = ", ".join(f"{m} {sum(f['failed'] for f in fs.values())}/{sum(f['executions'] for f in fs.values())}"
                      for m, fs in summary["failures"].items())
    return "\n".join(lines) + f"\nfailed executions: {fails}; GAMP training {summary['train_seconds']:.1f} s"


def plot_final_poses(path, finals, demo_final) -> None:
    """Final tool positions in the box frame (x, y seen from above), the demonstrations against
    the executions at the first context of each column, one row per method."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    methods = list(finals)
    columns = list(finals[methods[0]])
    fig, axes = plt.subplots(len(methods), len(columns), figsize=(3.2 * len(columns), 3.1 * len(methods)),
                             squeeze=False)
    demo = demo_final["poses"] * 1000.0
    colors = {"promp": "tab:orange", "gamp": "tab:green", "imitation": "tab:purple"}
    for i, method in enumerate(methods):
        for j, column in enumerate(columns):
            final, stopped = finals[method][column]
            ax = axes[i, j]
            ax.scatter(demo[:, 0], demo[:, 1], color="tab:blue", s=18, label="demos")
            if len(final):
                ax.scatter(final[:, 0] * 1000.0, final[:, 1] * 1000.0, color=colors.get(method, "tab:red"), s=18,
                           marker="x", label=method)
            ax.set_title(f"{method}, {column}" + (f" ({stopped} stopped)" if stopped else ""), fontsize=9)
            ax.set_xlabel("x in box frame (mm)")
            ax.set_ylabel("y in box frame (mm)")
            ax.legend(fontsize=7)
    fig.suptitle("final tool position in the box frame (first context of each column)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def record_html(out: Path, policy, contexts, duration: float, config: PaintingConfig) -> None:
    """Meshcat recordings of GAMP executions at a training and at a σ_c = 2 context."""
    from pydrake.geometry import Meshcat
    from ..systems.painting import execute_painting
    from ..systems.visualization import export_html
    targets = [("train", contexts["train"][0])]
    wide = [c for c in contexts if c.startswith("sigma_")]
    if wide:
        targets.append((wide[-1], contexts[wide[-1]][0]))
    for label, c in targets:
        meshcat = Meshcat()
        meshcat.SetCameraPose([1.3, -1.0, 0.8], [0.45, 0.0, 0.1])  # the table, the arm in profile
        execute_painting(policy, c, [80_000], duration, meshcat=meshcat)
        export_html(meshcat, out / f"painting_gamp_{label}.html")
