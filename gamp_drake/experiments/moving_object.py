"""The moving-object experiment (paper, section 2.1.1 and appendix B.2, its MAE table).

Demonstrations: the S→J blend (gamp_drake.data.moving_object), 5 training and 5 testing object
poses. The paper's system (appendix B.2, eqs. 13–14) is a point commanded in velocity (a simple
integrator, state x); the double integrator (state [x, ẋ], acceleration control) is an option.
Two time-independent policies:
- "task_space": a product of two MLP Gaussian policies, one in the fixed frame and one in the
  object's frame (pose from the context), fused in closed form;
- "mlp": one MLP Gaussian policy that takes the object pose (position, vectorized rotation) as an
  extra input ("MLP adaptation").
Each is initialized by maximum likelihood on the demos' (ξ, u) pairs ("imitation"), then trained
adversarially on random chunks ("gamp"), or on chunks with perturbed initial states
("gamp_noise"), with one GMM discriminator per task space (fixed frame and object frame): the
paper's K = 20, 10 EM steps on 1,000 of the samples' states before each policy step, k-means
every 50 steps.
Metric: rollouts of the policy mean from every demo's initial state over the whole horizon; MAE
(over steps and coordinates) between its positions and the closest demo of the same situation;
mean ± std over the rollouts of the training and of the testing situations. A rollout that
leaves the demos' bounding box enlarged by its extent on each side is counted as diverged (its
MAE stays in the statistics).
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..data import default_data_dir, load_letters
from ..data.moving_object import N_PER_SITUATION, build_moving_object_dataset
from ..discriminators import NeuralDiscriminatorConfig
from ..dynamics import DoubleIntegrator, SimpleIntegrator
from ..metrics import diverged, mae_to_closest
from ..policies import MLPGaussianPolicy, ProductOfPolicies
from ..taskspaces import FixedFrameMap, ObjectFrameMap
from ..training import (ChunkedAdversarialTrainer, ChunkedConfig, fit_behaviour_cloning,
                        rollout_time_independent)
from .common import config_hash, number, resume_results, run_units

ROWS = ("task_space", "mlp")
SYSTEMS = ("simple_integrator", "double_integrator")
VARIANTS = ("gamp_noise", "gamp", "imitation")


@dataclass
class MovingObjectConfig:
    """Everything a moving-object run depends on (saved in the results)."""

    data_dir: str | None = None
    seed: int = 0
    dataset_seed: int = 0
    system: str = "simple_integrator"    # the paper's (velocity control), or "double_integrator"
    rows: tuple[str, ...] = ROWS
    imitation_seconds: float = 5.0       # the paper's schedule: 5 s imitation ...
    adversarial_seconds: float = 15.0    # ... then 15 s adversarial training
    imitation_iterations: int | None = None    # optional caps (with the seconds; reproducible runs)
    adversarial_iterations: int | None = None
    imitation_batch: int = 512
    imitation_learning_rate: float = 3e-3
    hidden: tuple[int, ...] = (150, 150)
    covariance: str = "expm"             # the paper's Σ = expm(A); "cholesky" trains unstably (README)
    init_log_std: float = -1.0
    # features: under the double integrator each space's [y_p, ẏ_p, J_p u] (eq. 7's commands; the
    # simple integrator's are [y_p, J_p u] anyway), chosen by the measurement in docs/experiments.md.
    chunks: ChunkedConfig = field(default_factory=lambda: ChunkedConfig(
        n_chunks=64, chunk_length=25, n_components=20, q_samples_em_steps=10, q_samples_points=1000,
        memory=0.0, reinit_every=50, learning_rate=1e-3, features="state_control"))
    neural_discriminator: bool = False   # D_q · D_φ (eq. 8) on the paper's schedule within each budget
    neural: NeuralDiscriminatorConfig = field(default_factory=NeuralDiscriminatorConfig)
    position_noise_std: float = 0.03     # "GAMP + noise": chunk start perturbation (m) ...
    velocity_noise_std: float = 0.1      # ... and (m/s, double integrator)

    def __post_init__(self):
        if isinstance(self.chunks, dict):
            self.chunks = ChunkedConfig(**self.chunks)
        if isinstance(self.neural, dict):
            self.neural = NeuralDiscriminatorConfig(**self.neural)
        self.rows, self.hidden = tuple(self.rows), tuple(self.hidden)
        if self.system not in SYSTEMS:
            raise ValueError(f"system: expected one of {SYSTEMS}, got {self.system!r}")
        bad = [r for r in self.rows if r not in ROWS]
        if bad or not self.rows:
            raise ValueError(f"rows: expected a non-empty subset of {ROWS}, got {self.rows}")
        for name in ("imitation_seconds", "adversarial_seconds"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {getattr(self, name)}")
        for name in ("imitation_iterations", "adversarial_iterations"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name}: expected an integer ≥ 1 or None, got {getattr(self, name)}")


def load_dataset(config: MovingObjectConfig):
    data_dir = config.data_dir or default_data_dir()
    if data_dir is None:
        raise FileNotFoundError("data_dir: the moving-object dataset needs the PbDlib S and J letters "
                                "(pass --data-dir or set GAMP_DATA_DIR)")
    letters = load_letters(data_dir, "S,J")
    train, test = build_moving_object_dataset(letters["S"], letters["J"], seed=config.dataset_seed)
    if config.system == "simple_integrator":
        return train.velocity_control(), test.velocity_control()
    return train, test


def system_dynamics(config: MovingObjectConfig, dt: float):
    return SimpleIntegrator(2, dt) if config.system == "simple_integrator" else DoubleIntegrator(2, dt)


def discriminator_maps():
    """Fixed (world) frame and the object's frame: q_data and q_samples in both (eqs. 6–7)."""
    return [FixedFrameMap(np.eye(2), np.zeros(2)), ObjectFrameMap(2)]


def build_policy(row: str, config: MovingObjectConfig, demos):
    torch.manual_seed(config.seed)
    if row == "task_space":
        control = "velocity" if config.system == "simple_integrator" else "acceleration"
        policy = ProductOfPolicies.with_mlp_experts(discriminator_maps(), 2, context_dim=6, hidden=config.hidden,
                                                    covariance=config.covariance,
                                                    init_log_std=config.init_log_std, control=control)
    else:
        policy = MLPGaussianPolicy(demos.state_dim, 2, context_dim=6, hidden=config.hidden,
                                   covariance=config.covariance, init_log_std=config.init_log_std)
    return policy.normalize_to_demonstrations(demos)


def evaluate(policy, dynamics, demos) -> dict:
    """Mean-policy rollouts from every demo's initial state; MAE to the closest demo of the same
    situation, and the divergence count."""
    with torch.no_grad():
        states, _ = rollout_time_independent(policy, dynamics, demos.state[:, 0], demos.n_steps,
                                             demos.context, noise_scale=0.0)
    positions = states.numpy().transpose(1, 0, 2)[..., :dynamics.dim]
    mae = np.empty(demos.n_demos)
    for s in range(demos.n_demos // N_PER_SITUATION):
        idx = slice(s * N_PER_SITUATION, (s + 1) * N_PER_SITUATION)
        mae[idx], _ = mae_to_closest(positions[idx], demos.positions[idx])
    div = diverged(positions, demos.positions)
    return {"mae": {"mean": float(mae.mean()), "std": float(mae.std())}, "diverged": int(div.sum()),
            "positions": positions}


def run_moving_object(config: MovingObjectConfig, out=None, plots=None, progress: bool = True,
                      log=print, resume: bool = False, executor=None) -> dict:
    """Each row (policy class) is trained and evaluated in turn (or on `executor`, in parallel);
    with `out`, the results are rewritten atomically after every row (failures recorded per row,
    `config_hash`, `complete`), and resume=True keeps the rows an earlier run of the same config
    finished."""
    from ..primitives.serialization import check_output_file
    torch.set_num_threads(1)
    for path in [out] + ([Path(plots) / "x"] if plots is not None else []):
        if path is not None:
            check_output_file(path)
    train, test = load_dataset(config)
    dynamics = system_dynamics(config, train.dt)
    results = resume_results(out, config, resume) if out is not None else None
    if results is None:
        results = {"config": asdict(config), "config_hash": config_hash(config), "rows": {}, "train_seconds": {},
                   "iterations": {}}
    if executor is not None and executor.parallel:
        progress = False  # the workers' bars would interleave
    units = {row: (lambda row=row: _run_row(row, config, train, test, dynamics, plots, progress, log))
             for row in config.rows}
    run_units(units, results, "rows", out, log, executor=executor)
    if results["rows"]:
        log(format_table(results["rows"]))
    return results


def _run_row(row, config, train, test, dynamics, plots, progress, log) -> dict:
    """Train and evaluate one policy class; returns its part of the results."""
    rollouts, results = {}, {"train_seconds": {}, "iterations": {}, "rows": {}}
    policy = build_policy(row, config, train)
    start = time.perf_counter()
    fit_behaviour_cloning(policy, train, iterations=config.imitation_iterations or 10 ** 9,
                          learning_rate=config.imitation_learning_rate,
                          seconds=config.imitation_seconds, batch_size=config.imitation_batch,
                          seed=config.seed)
    imitation_seconds = time.perf_counter() - start
    policies = {"imitation": policy}
    results["train_seconds"][row] = {"imitation": imitation_seconds}
    results["iterations"][row] = {}
    for variant, noisy in (("gamp", False), ("gamp_noise", True)):
        chunks = replace(config.chunks, seed=config.seed,
                              position_noise_std=config.position_noise_std if noisy else 0.0,
                              velocity_noise_std=config.velocity_noise_std if noisy else 0.0)
        trainer = ChunkedAdversarialTrainer(copy.deepcopy(policy), dynamics, train,
                                            discriminator_maps(), chunks)
        start = time.perf_counter()
        if config.neural_discriminator:
            trainer.train_with_learned_discriminator(config.adversarial_iterations, config.adversarial_seconds,
                                                     config.neural, progress)
        else:
            trainer.train(iterations=config.adversarial_iterations, seconds=config.adversarial_seconds,
                          progress=progress)
        results["train_seconds"][row][variant] = imitation_seconds + time.perf_counter() - start
        results["iterations"][row][variant] = trainer.iteration
        policies[variant] = trainer.policy
    results["rows"][row] = {}
    for variant in VARIANTS:
        tr, te = evaluate(policies[variant], dynamics, train), evaluate(policies[variant], dynamics, test)
        rollouts[row, variant] = (tr.pop("positions"), te.pop("positions"))
        results["rows"][row][variant] = {"train_mae": tr["mae"], "test_mae": te["mae"],
                                         "diverged": tr["diverged"] + te["diverged"],
                                         "diverged_train": tr["diverged"], "diverged_test": te["diverged"]}
        log(f"{row:10s} {variant:10s} train MAE {tr['mae']['mean']:.4g} ± {tr['mae']['std']:.3g} | "
            f"test MAE {te['mae']['mean']:.4g} ± {te['mae']['std']:.3g} | diverged "
            f"{tr['diverged']} + {te['diverged']} of {train.n_demos} + {test.n_demos}")
    if plots is not None:
        from .moving_object_plots import plot_flow_fields
        plot_flow_fields(Path(plots) / f"flow_{row}.png", policies, dynamics, train, test,
                         {v: rollouts[row, v] for v in VARIANTS}, title=row)
    return results


def format_table(rows: dict) -> str:
    lines = ["| policy | method | train MAE | test MAE | diverged |", "|---|---|---|---|---|"]
    for row, variants in rows.items():
        for variant, r in variants.items():
            tr, te = r["train_mae"], r["test_mae"]
            lines.append(f"| {row} | {variant} | {number(tr['mean']):.3g} ± {number(tr['std']):.2g} | "
                         f"{number(te['mean']):.3g} ± {number(te['std']):.2g} | {r['diverged']} |")
    return "\n".join(lines)
