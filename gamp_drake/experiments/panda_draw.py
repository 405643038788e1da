"""`gamp-drake panda-draw`: Algorithm 2 on the Drake Panda (paper, sections 3 and 4.2).

A letter drawn by the pen tip in a horizontal plane 5 cm above the table (the PbDlib letter at
half scale, 13 demos of 2 s); command: the Cartesian tip force (τ = Jᵀf + gravity compensation,
orientation hold, null-space posture damping), policy at 1 kHz in the diagram. The policy is
trained against an ensemble of learned models (3 kg point mass + MLP perturbation force + learned
force noise), executed 10 times on the hardware-equivalent diagram from random demo starts in
random arm configurations (a process pool), and the ensemble is refitted to the executions;
repeat. The same loop with a single model, from several initializations, is the comparison.
Environments: free; push (two 10 N pushes of 0.2 s on the hand per execution, random times and
directions); obstacle (letter U; a free 1 kg block on the table across the letter's lower part,
which the pen must push); paper (the letter on the table: the pen tip touches the paper and must
press with a constant 8 N normal force, added to the demos' commands since a demonstration of the
path carries no force; the torch model holds the table as a stiff spring-damper and the ensemble
has to learn the tip's friction on the paper). In push, --push-control adds the controlled
comparison of run_push_control: the first update with and without the pushes, from the same
first policy and execution seeds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..data import default_data_dir, letters_in_plane, load_letters
from ..policies import TimeFeedbackPolicy
from ..primitives import GampModel, refine
from ..systems.executions import ExecutionSetup, execute, panda_executor
from ..systems.hardware import reference_tip_position
from ..training import Algorithm2Config, save_checkpoint
from .common import config_hash, resume_results, run_units

ENVIRONMENTS = ("free", "push", "obstacle", "paper")
HEIGHT_ABOVE_TABLE = 0.05
PRESS_FORCE = 8.0                   # N, normal force on the paper (not in the demos)
SURFACE_MODEL = (1e4, 200.0)        # the torch model's table: stiffness (N/m), damping (N s/m)


@dataclass
class PandaDrawConfig:
    letter: str = "G"
    environment: str = "free"
    data_dir: str | None = None
    iterations: int = 3
    ensemble: int = 5
    n_executions: int = 10
    heldout_executions: int = 5     # per iteration, for the out-of-sample model-vs-real BD
    policy_seconds: float = 10.0
    dynamics_seconds: float = 10.0
    policy_iterations: int | None = None
    dynamics_iterations: int | None = None
    model_inputs: str = "state"     # the perturbation's inputs: "state" or "state_command"
    # The policy update's discriminator features: "state" ξ_t, or "state_control" [ξ_t, u_t]
    # (eq. 5: the commands too, e.g. the press force on the paper, which no state shows).
    features: str = "state"
    # Eq. 8's per-step log-densities in the policy update ("mean", "sum" or a temperature in
    # steps) and the policy's trajectory latent: the letters' "sum" and 2 measured no better here
    # (docs/experiments.md).
    time_reduction: str | float = "mean"
    n_latent: int = 0
    neural_discriminator: bool = False  # the policy updates with D_q · D_φ (eq. 8, the paper's schedule)
    learn_mass: bool = True         # each member learns its apparent mass per axis (the arm's
    mass_spread: float = 0.3        # task-space inertia), prior std of the log mass ratios
    single_model_inits: int = 3
    single_model_iterations: int = 1
    scale: float = 0.5
    record_html: bool = True
    push_force: float = 10.0        # push: each of the two pushes' magnitude (N) and duration (s)
    push_duration: float = 0.2
    # push: also the controlled comparison of run_push_control (same first policy and seeds,
    # the first update with and without the pushes), with these step caps where the config has
    # none (≈ the 10 s budgets on 2 cores; caps, not seconds, make the two branches comparable).
    push_control: bool = False
    control_policy_steps: int = 340
    control_dynamics_steps: int = 350
    seed: int = 0

    def __post_init__(self):
        if self.environment not in ENVIRONMENTS:
            raise ValueError(f"environment: expected one of {ENVIRONMENTS}, got {self.environment!r}")
        if self.iterations < 1 or self.ensemble < 1:
            raise ValueError("iterations ≥ 1 and ensemble ≥ 1 expected")
        if self.single_model_inits < 0:
            raise ValueError(f"single_model_inits: expected ≥ 0, got {self.single_model_inits}")
        self.algorithm(self.ensemble, self.seed)  # the executions' counts validated before any work
        if self.single_model_inits:
            self.algorithm(1, self.single_model_seed(self.single_model_inits - 1))
        if not (self.push_force >= 0 and self.push_duration > 0):
            raise ValueError(f"push_force, push_duration: expected ≥ 0 N and > 0 s, got {self.push_force}, "
                             f"{self.push_duration}")
        if self.push_control and self.environment != "push":
            raise ValueError(f"push_control: compares updates with and without pushes, so environment "
                             f"'push' is expected, got {self.environment!r}")
        if self.control_policy_steps < 1 or self.control_dynamics_steps < 1:
            raise ValueError("control_policy_steps and control_dynamics_steps: expected ≥ 1")

    def single_model_seed(self, k: int) -> int:
        """The seed of the single-model comparison's k-th initialization: apart from every run's
        ensemble seed and from the other seeds' initializations (for seeds below 1,000)."""
        return self.seed + 1_000 * (k + 1)

    def algorithm(self, n_members: int, seed: int, surface=None) -> Algorithm2Config:
        return Algorithm2Config(n_members=n_members, surface=surface, perturbation_inputs=self.model_inputs,
                                policy=replace(Algorithm2Config().policy, features=self.features,
                                               time_reduction=self.time_reduction),
                                n_latent=self.n_latent,
                                neural_discriminator=self.neural_discriminator,
                                learn_mass=self.learn_mass, mass_spread=self.mass_spread if self.learn_mass else 0.0,
                                n_executions=self.n_executions, n_heldout_executions=self.heldout_executions,
                                policy_seconds=self.policy_seconds, dynamics_seconds=self.dynamics_seconds,
                                policy_iterations=self.policy_iterations,
                                dynamics_iterations=self.dynamics_iterations, seed=seed)


def load_task(config: PandaDrawConfig):
    """(demos in 3-D, ExecutionSetup, the model's surface or None) for the config's letter and
    environment."""
    data_dir = config.data_dir or default_data_dir()
    if data_dir is None:
        raise FileNotFoundError("data_dir: panda-draw needs the PbDlib letters (--data-dir or GAMP_DATA_DIR)")
    letter = "U" if config.environment == "obstacle" else config.letter
    demos2d = load_letters(data_dir, letter)[letter]
    tip = reference_tip_position()
    on_paper = config.environment == "paper"
    demos = letters_in_plane(demos2d, tip + np.array([0.0, 0.0, 0.0 if on_paper else HEIGHT_ABOVE_TABLE]),
                             scale=config.scale, name=f"{letter}_panda")
    surface = None
    if on_paper:
        control = demos.control.copy()
        control[..., 2] -= PRESS_FORCE
        demos = type(demos)(state=demos.state, control=control, dt=demos.dt, name=demos.name,
                            metadata={**demos.metadata, "press_force": PRESS_FORCE})
        surface = (float(tip[2]), *SURFACE_MODEL)  # the tip centre's height when touching
    box = None
    if config.environment == "obstacle":
        mean = demos.positions.mean(0)
        low = mean[:, 1] < mean[:, 1].min() + 0.15 * np.ptp(mean[:, 1])
        centre = mean[low].mean(0)
        table = tip[2] - 0.005  # the table surface (pen-tip radius below the tip at Q_REFERENCE)
        box = (float(centre[0]), float(centre[1]), float(table), 0.0)
    push = {"n_pushes": 2, "magnitude": config.push_force, "duration": config.push_duration}
    return demos, ExecutionSetup(environment=config.environment, box_pose=box, push=push), surface


def initial_model(demos, algorithm_config: Algorithm2Config) -> GampModel:
    """The model Algorithm 2 starts from: the eq.-15 policy initialized from the demos on the
    config's point mass."""
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=algorithm_config.n_basis,
                                                    kp_init=algorithm_config.kp_init,
                                                    n_latent=algorithm_config.n_latent)
    return GampModel.untrained(demos, policy, algorithm_config.mass)


def run_loop(demos, setup, algorithm_config, iterations: int, executor, progress: bool, log,
             record=None, final_update: bool = False):
    """gamp_drake.refine on the Panda with panda-draw's per-iteration figures; returns the
    Algorithm2 loop and, per iteration, its policy's gain profiles and the updated ensemble's
    samples."""
    snapshots, state = [], {}

    def after_iteration(loop, i):
        state["loop"] = loop
        figures = loop.history[-1]
        # The policy of this iteration (trained on the models before this iteration's update).
        snapshots.append({"gains": _gain_profiles(loop.policy, demos.n_steps),
                          "model_samples": loop.model_samples(seed=99)})
        if record is not None:
            record(loop, i)
        log(f"  iteration {i}: real BD {_fmt(figures['real'], 'bd')} | model-vs-real BD "
            f"{_fmt(figures, 'model_vs_real_bd_before')} → {_fmt(figures, 'model_vs_real_bd_after')} (held out "
            f"{_fmt(figures, 'heldout_model_vs_real_bd_before')} → {_fmt(figures, 'heldout_model_vs_real_bd_after')}) | "
            f"kp {figures['gains']['kp_mean']:.0f} kv {figures['gains']['kv_mean']:.0f} | log D_q "
            f"{figures['log_dq_mean']:.3g} | mean command z {_fmt_z(figures)} | stopped {len(figures['stopped'])} | "
            f"{figures['seconds']:.1f} s")
    refine(initial_model(demos, algorithm_config), panda_executor(setup, executor), iterations=iterations,
           executions=algorithm_config.n_executions, seed=algorithm_config.seed, config=algorithm_config,
           progress=progress, callback=after_iteration, final_update=final_update, evaluate_final=False)
    return state["loop"], snapshots


def _fmt(d, key):
    return "n/a" if d is None or d.get(key) is None else f"{d[key]:.3f}"


def _gain_profiles(policy, n_steps: int) -> dict:
    """Diagonal stiffness, damping and the policy's own force noise std over time (T, 3) each."""
    with torch.no_grad():
        kp, kv, *_, std = policy.terms(policy.step_phase(n_steps))
    return {"kp": kp.numpy().copy(), "kv": kv.numpy().copy(), "std": std.numpy().copy()}


def run_panda_draw(config: PandaDrawConfig, out, progress: bool = False, log=print, resume: bool = False,
                   executor=None) -> dict:
    """The ensemble loop, the single-model comparison (one unit per initialization) and the push
    control, each a unit: results.json is rewritten atomically after every one (failures
    recorded, `config_hash`, `complete`), and resume=True keeps the units an earlier run of the
    same config finished."""
    from ..primitives.serialization import check_output_file
    torch.set_num_threads(1)
    out = Path(out)
    check_output_file(out / "results.json")  # before any work
    demos, setup, surface = load_task(config)
    meshcat = None
    if config.record_html:
        from pydrake.geometry import Meshcat
        meshcat = Meshcat()

    def record(loop, i):
        from ..systems.visualization import draw_trace, export_html
        meshcat.Delete()
        rng = np.random.default_rng(config.seed + 10_000 + i)
        start = demos.state[rng.integers(demos.n_demos), 0, :3]
        rec, _ = execute(loop.policy, start, config.seed + 10_000 + i, setup, meshcat=meshcat)
        draw_trace(meshcat, "demo_mean", demos.positions.mean(0), rgba=(0.6, 0.6, 0.6, 1.0))
        # The iteration's 10 executions (pool runs) as traces beside the replayed one.
        if loop.executions and loop.history[-1]["real"] is not None:
            for k, path in enumerate(loop.executions[-1].positions):
                draw_trace(meshcat, f"executions/{k}", path, rgba=(0.9, 0.5, 0.2, 0.6), width=1.5)
        draw_trace(meshcat, "pen", rec.state[:, :3])
        export_html(meshcat, out / f"{config.environment}_iteration_{i}.html",
                    frame=np.vstack([demos.positions.mean(0), rec.state[:, :3]]))

    log(f"panda-draw {demos.name} in {config.environment}: ensemble of {config.ensemble}")
    results = resume_results(out / "results.json", config, resume)
    if results is None:
        results = {"config": asdict(config), "config_hash": config_hash(config), "units": {}}

    def ensemble_unit():
        loop, snapshots = run_loop(demos, setup, config.algorithm(config.ensemble, config.seed, surface),
                                   config.iterations, executor, progress, log,
                                   record if config.record_html else None)
        # The last policy and the ensemble after the last update (PerturbedPointMassEnsemble.from_dict
        # with the extra's "ensemble" and "ensemble_state" rebuilds it), with the config.
        save_checkpoint(out / f"{config.environment}_checkpoint.pt", loop.policy, config,
                        extra={"ensemble": loop.ensemble.to_dict(),
                               "ensemble_state": {k: v.detach().clone() for k, v in loop.ensemble.state_dict().items()},
                               "iterations": config.iterations, "config_hash": config_hash(config)})
        plot_loop(out / f"{config.environment}_loop.png", demos, loop, snapshots)
        if len(snapshots) > 1:
            # The first policy was trained against the initial noise, the next one against the
            # first update's (member means per axis).
            first_update = loop.history[0].get("force_noise_std")
            noise = (None if first_update is None else
                     [np.full(loop.ensemble.dim, loop.config.force_noise_std), np.mean(first_update, 0)])
            plot_gains(out / f"{config.environment}_gains.png", snapshots[0]["gains"], snapshots[1]["gains"],
                       demos.dt, model_noise=noise)
        results["units"]["ensemble"] = {"iterations": loop.history}

    def single_unit(k):
        log(f"single model, initialization {k}")
        single, _ = run_loop(demos, setup, config.algorithm(1, config.single_model_seed(k), surface),
                             config.single_model_iterations, executor, progress, log)
        results["units"][f"single_{k}"] = {"seed": config.single_model_seed(k), "iterations": single.history}

    def push_control_unit():
        log("push control: the first update with and without the pushes (same policy and seeds)")
        figures, control_gains = run_push_control(config, demos, setup, surface, log, executor)
        noise = [figures[b]["force_noise_std_per_axis"] for b in ("without_pushes", "with_pushes")]
        plot_gains(out / "push_control_gains.png", *control_gains, demos.dt, labels=("without pushes", "with pushes"),
                   title="the next policy", model_noise=None if None in noise else noise)
        results["units"]["push_control"] = figures

    units = {"ensemble": ensemble_unit,
             **{f"single_{k}": (lambda k=k: single_unit(k)) for k in range(config.single_model_inits)}}
    if config.push_control:
        units["push_control"] = push_control_unit
    run_units(units, results, "units", out / "results.json", log, after_each=_summarize)
    _summarize(results)
    return results


def _summarize(results: dict) -> None:
    """The figures of the finished units, under the keys panda-draw has always written."""
    units = results["units"]
    first = lambda h: None if h[0]["real"] is None else h[0]["real"]["bd"]
    if "ensemble" in units:
        results["iterations"] = units["ensemble"]["iterations"]
        results["ensemble_first_execution_bd"] = first(units["ensemble"]["iterations"])
    runs = [units[k] for k in sorted(units) if k.startswith("single_")]
    single_first = [first(r["iterations"]) for r in runs if first(r["iterations"]) is not None]
    results["single_model"] = {"runs": runs,
                               "first_execution_bd_median": float(np.median(single_first)) if single_first else None}
    if "push_control" in units:
        results["push_control"] = units["push_control"]


def run_push_control(config: PandaDrawConfig, demos, setup, surface, log=print, executor=None):
    """The pushes' effect on the next policy, with common random numbers.

    The paper's claim (in `push`, the update infers a higher stochasticity and the next policy
    has higher gains) compares the policies before and after an update, but a loop's gains also
    move with what the first update corrects in every environment (the apparent mass, the
    members' disagreement) and with training time. The control isolates the pushes: two runs of
    the same loop with step caps (reproducible, unlike wall-clock budgets) train the same first
    policy and execute it with the same seeds, one with the pushes and one without (`free`),
    update their ensembles the same number of steps and train the next policy. Returns (figures, (next gains without, next gains with))."""
    acfg = replace(config.algorithm(config.ensemble, config.seed, surface),
                   policy_iterations=config.policy_iterations or config.control_policy_steps,
                   dynamics_iterations=config.dynamics_iterations or config.control_dynamics_steps,
                   policy_seconds=1e9, dynamics_seconds=1e9)
    branches, profiles = {}, {}
    for name, branch_setup in (("without_pushes", replace(setup, environment="free")), ("with_pushes", setup)):
        # Step caps make both branches start from the same first policy (a deterministic run).
        loop, snapshots = run_loop(demos, branch_setup, acfg, 1, executor, False, lambda *_: None,
                                   final_update=True)
        first = loop.history[0]
        first_gains = snapshots[0]["gains"]
        profiles[name] = _gain_profiles(loop.policy, demos.n_steps)
        branches[name] = {
            "first": _axis_gains(first_gains),
            "real": first["real"], "model_vs_real_bd_before": first["model_vs_real_bd_before"],
            "model_vs_real_bd_after": first["model_vs_real_bd_after"], "stopped": first["stopped"],
            "force_noise_std_per_axis": np.mean(first["force_noise_std"], 0).tolist() if first["real"] else None,
            "apparent_mass_per_axis": np.mean(first["apparent_mass"], 0).tolist() if first["real"] else None,
            "next": _axis_gains(profiles[name])}
    without, with_ = branches["without_pushes"], branches["with_pushes"]
    figures = {"push_force": config.push_force, "push_duration": config.push_duration,
               "policy_steps": acfg.policy_iterations, "dynamics_steps": acfg.dynamics_iterations, **branches,
               "next_kp_mean_ratio": with_["next"]["kp_mean"] / without["next"]["kp_mean"],
               "next_kv_mean_ratio": with_["next"]["kv_mean"] / without["next"]["kv_mean"]}
    log(f"  next policy kp {with_['next']['kp_mean']:.0f} with pushes vs {without['next']['kp_mean']:.0f} "
        f"without ({figures['next_kp_mean_ratio']:.2f}×); first policy kp {with_['first']['kp_mean']:.0f}")
    return figures, (profiles["without_pushes"], profiles["with_pushes"])


def _fmt_z(figures) -> str:
    """The executions' mean vertical force command against the demos' (on the paper: −8 N)."""
    if figures.get("mean_command") is None:
        return "–"
    return f"{figures['mean_command'][2]:.2f} N (demos {figures['demo_mean_command'][2]:.2f})"


def _axis_gains(profiles: dict) -> dict:
    """Time-averaged diagonal stiffness, damping and policy noise std per axis (the policy's
    noise is what a learned model noise has to exceed before the gains respond to it), and the
    mean stiffness and damping (gains_summary's kp_mean, kv_mean)."""
    return {**{f"{key}_per_axis": profiles[key].mean(0).tolist() for key in ("kp", "kv", "std")},
            "kp_mean": float(profiles["kp"].mean()), "kv_mean": float(profiles["kv"].mean())}


def plot_loop(path, demos, loop, snapshots) -> None:
    """Columns as in the paper's figures: demos, first executions, model samples after the
    dynamics update, next executions (x–y plane, metres)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    columns = [("demonstrations", demos.positions)]
    if loop.executions:
        columns.append(("first executions", loop.executions[0].positions))
        columns.append(("model samples after the update", snapshots[0]["model_samples"][..., :3]))
    if len(loop.executions) > 1:
        columns.append(("next executions", loop.executions[1].positions))
    fig, axes = plt.subplots(1, len(columns), figsize=(3.3 * len(columns), 3.3), squeeze=False)
    for ax, (title, pos) in zip(axes[0], columns):
        for p in demos.positions:
            ax.plot(p[:, 0], p[:, 1], color="0.8", lw=0.8)
        for p in pos:
            ax.plot(p[:, 0], p[:, 1], color="tab:red" if title != "demonstrations" else "tab:blue", lw=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_gains(path, before: dict, after: dict, dt, labels=("before", "after"), title: str = "",
               model_noise=None) -> None:
    """Diagonal stiffness, damping and the policy's own force noise std over time of two
    policies (default: the first one and the next one, trained after the first model update),
    dashed and solid. model_noise: the per-axis force noise σ of the models each policy was
    trained against, drawn beside the policy's noise (gains respond to σ only where it exceeds
    the policy's noise: the two enter the model's samples as S² + σ²)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = np.arange(before["kp"].shape[0]) * dt
    keys = [k for k in ("kp", "kv", "std") if k in before and k in after]
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.4))
    names = {"kp": "stiffness K_p (N/m)", "kv": "damping K_v (N s/m)", "std": "force noise std (N)"}
    for ax, key in zip(axes, keys):
        for i, axis in enumerate("xyz"):
            ax.plot(t, before[key][:, i], ls="--", color=f"C{i}", label=f"{axis} {labels[0]}")
            ax.plot(t, after[key][:, i], color=f"C{i}", label=f"{axis} {labels[1]}")
            if key == "std" and model_noise is not None:
                for sigma, style in zip(model_noise, (":", "-.")):
                    ax.axhline(float(sigma[i]), ls=style, lw=0.9, color=f"C{i}")
        name = names[key] + (f"\npolicy S(t); model σ: dotted {labels[0]}, dash-dot {labels[1]}"
                             if key == "std" and model_noise is not None else "")
        ax.set_title(f"{title}: {name}" if title else name, fontsize=9)
        if key == "std":
            ax.set_yscale("log")
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
