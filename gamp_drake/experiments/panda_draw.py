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
has to learn the tip's friction on the paper).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..data import default_data_dir, letters_in_plane, load_letters
from ..systems.executions import ExecutionSetup, execute, execute_many
from ..systems.hardware import reference_tip_position
from ..training import Algorithm2, Algorithm2Config
from .common import write_json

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
    policy_seconds: float = 10.0
    dynamics_seconds: float = 10.0
    policy_iterations: int | None = None
    dynamics_iterations: int | None = None
    model_inputs: str = "state"     # the perturbation's inputs: "state" or "state_command"
    learn_mass: bool = True         # each member learns its apparent mass per axis (the arm's
    mass_spread: float = 0.3        # task-space inertia), prior std of the log mass ratios
    single_model_inits: int = 3
    single_model_iterations: int = 1
    scale: float = 0.5
    processes: int = 2
    record_html: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.environment not in ENVIRONMENTS:
            raise ValueError(f"environment: expected one of {ENVIRONMENTS}, got {self.environment!r}")
        if self.iterations < 1 or self.ensemble < 1:
            raise ValueError("iterations ≥ 1 and ensemble ≥ 1 expected")

    def algorithm(self, n_members: int, seed: int, surface=None) -> Algorithm2Config:
        return Algorithm2Config(n_members=n_members, surface=surface, perturbation_inputs=self.model_inputs,
                                learn_mass=self.learn_mass, mass_spread=self.mass_spread if self.learn_mass else 0.0,
                                n_executions=self.n_executions,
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
    return demos, ExecutionSetup(environment=config.environment, box_pose=box), surface


def run_loop(demos, setup, algorithm_config, iterations: int, processes: int, progress: bool, log,
             record=None):
    def executor(policy, starts, seeds, discriminator):
        return execute_many(policy, starts, seeds, setup, processes=processes, discriminator=discriminator)
    loop = Algorithm2(demos, executor, algorithm_config)
    snapshots = []
    for i in range(iterations):
        figures = loop.iterate(progress=progress)
        # The policy of this iteration (trained on the models before this iteration's update).
        snapshots.append({"gains": _gain_profiles(loop.policy, demos.n_steps),
                          "model_samples": loop.model_samples(seed=99)})
        if record is not None:
            record(loop, i)
        log(f"  iteration {i}: real BD {_fmt(figures['real'], 'bd')} | model-vs-real BD "
            f"{_fmt(figures, 'model_vs_real_bd_before')} → {_fmt(figures, 'model_vs_real_bd_after')} | "
            f"kp {figures['gains']['kp_mean']:.0f} kv {figures['gains']['kv_mean']:.0f} | log D_q "
            f"{figures['log_dq_mean']:.3g} | stopped {len(figures['stopped'])} | {figures['seconds']:.1f} s")
    return loop, snapshots


def _fmt(d, key):
    return "n/a" if d is None or d.get(key) is None else f"{d[key]:.3f}"


def _gain_profiles(policy, n_steps: int) -> dict:
    with torch.no_grad():
        kp, kv, *_ = policy.terms(policy.step_phase(n_steps))
    return {"kp": kp.numpy().copy(), "kv": kv.numpy().copy()}


def run_panda_draw(config: PandaDrawConfig, out, progress: bool = False, log=print) -> dict:
    torch.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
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
        export_html(meshcat, out / f"{config.environment}_iteration_{i}.html")

    log(f"panda-draw {demos.name} in {config.environment}: ensemble of {config.ensemble}")
    loop, snapshots = run_loop(demos, setup, config.algorithm(config.ensemble, config.seed, surface), config.iterations,
                               config.processes, progress, log, record if config.record_html else None)
    results = {"config": asdict(config), "iterations": loop.history, "single_model": {"runs": []}}
    singles = []
    for k in range(config.single_model_inits):
        log(f"single model, initialization {k}")
        single, _ = run_loop(demos, setup, config.algorithm(1, config.seed + 1 + k, surface),
                             config.single_model_iterations,
                             config.processes, progress, log)
        results["single_model"]["runs"].append({"seed": config.seed + 1 + k, "iterations": single.history})
        singles.append(single)
    first = lambda h: None if h[0]["real"] is None else h[0]["real"]["bd"]
    single_first = [first(s.history) for s in singles if first(s.history) is not None]
    results["single_model"]["first_execution_bd_median"] = float(np.median(single_first)) if single_first else None
    results["ensemble_first_execution_bd"] = first(loop.history)
    plot_loop(out / f"{config.environment}_loop.png", demos, loop, snapshots)
    if len(snapshots) > 1:
        plot_gains(out / f"{config.environment}_gains.png", snapshots, demos.dt)
    write_json(out / "results.json", results)
    return results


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


def plot_gains(path, snapshots, dt) -> None:
    """Diagonal stiffness and damping over time of the first policy and of the next one
    (trained after the first model update)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    before, after = snapshots[0]["gains"], snapshots[1]["gains"]
    t = np.arange(before["kp"].shape[0]) * dt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for ax, key in zip(axes, ("kp", "kv")):
        for i, axis in enumerate("xyz"):
            ax.plot(t, before[key][:, i], ls="--", color=f"C{i}", label=f"{axis} before")
            ax.plot(t, after[key][:, i], color=f"C{i}", label=f"{axis} after")
        ax.set_title({"kp": "stiffness K_p (N/m)", "kv": "damping K_v (N s/m)"}[key])
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
