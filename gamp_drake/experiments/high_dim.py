"""Robustness over the state dimension (paper, appendix B.2, its figure over d).

Letters are concatenated into demonstrations of dimension d ∈ {2, 4, 8, 16, 32} (d/2 letters,
drawn at random, each with its own random pairing of demos; 5 random concatenations per d). A
time-independent MLP Gaussian policy over ξ = [x, ẋ] ∈ R^{2d} (acceleration control, unit
mass) is initialized by imitation, then trained by GAMP on chunks with perturbed initial states,
with one full-covariance GMM discriminator over ξ. Right after the imitation and at several
times during training, 10 rollouts of twice the demos' horizon start from perturbed demo initial
states; reported (natural logs): the log of the mean distance between their final positions and
the demos' mean final position, and the log of the mean (over coordinates) standard deviation of
their final positions, averaged over the concatenations; and how many rollouts diverged.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..data import Demonstrations, default_data_dir, load_letters
from ..discriminators import NeuralDiscriminatorConfig
from ..dynamics import DoubleIntegrator
from ..metrics import diverged
from ..policies import MLPGaussianPolicy
from ..training import (ChunkedAdversarialTrainer, ChunkedConfig, fit_behaviour_cloning,
                        rollout_time_independent)
from .common import config_hash, resume_results, run_units


@dataclass
class HighDimConfig:
    data_dir: str | None = None
    seed: int = 0
    dims: tuple[int, ...] = (2, 4, 8, 16, 32)
    n_concatenations: int = 5
    imitation_seconds: float = 5.0
    imitation_iterations: int | None = None   # optional caps (with the seconds; reproducible runs)
    iterations_per_eval: int | None = None    # adversarial iterations between evaluations
    eval_times_s: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0)  # training time of each evaluation
    imitation_batch: int = 512
    imitation_learning_rate: float = 3e-3
    hidden: tuple[int, ...] = (150, 150)
    # "auto": Σ = expm(A) up to d = 16, the log-Cholesky factor above, where torch's matrix_exp
    # of 32 × 32 batches took 70 % of an iteration (113 instead of ~660 iterations in 50 s).
    # Measured: with the log-Cholesky factor at d = 2 one letter (I) ended with a final-state
    # std of 0.25 and a diverged rollout, against 0.10 and none with expm.
    covariance: str = "auto"
    init_log_std: float = -1.0
    n_rollouts: int = 10
    horizon_factor: int = 2
    eval_position_noise_std: float = 0.02   # perturbation of the evaluation rollouts' start (m)
    chunks: ChunkedConfig = field(default_factory=lambda: ChunkedConfig(
        n_chunks=32, chunk_length=25, n_components=5, learning_rate=1e-3,
        position_noise_std=0.02, velocity_noise_std=0.05, q_reg=1e-2))
    # D_q · D_φ (eq. 8) on the paper's schedule: D_φ joins at the first evaluation time at or
    # after neural.start_fraction of the last one (the policy's learning rate scaled then).
    neural_discriminator: bool = False
    neural: NeuralDiscriminatorConfig = field(default_factory=NeuralDiscriminatorConfig)

    def __post_init__(self):
        if isinstance(self.chunks, dict):
            self.chunks = ChunkedConfig(**self.chunks)
        if isinstance(self.neural, dict):
            self.neural = NeuralDiscriminatorConfig(**self.neural)
        if not isinstance(self.neural_discriminator, bool):
            raise ValueError(f"neural_discriminator: expected True or False, got {self.neural_discriminator!r}")
        self.dims, self.eval_times_s, self.hidden = tuple(self.dims), tuple(self.eval_times_s), tuple(self.hidden)
        if not self.dims or any(d < 2 or d % 2 for d in self.dims):
            raise ValueError(f"dims: expected even dimensions ≥ 2 (concatenated 2-D letters), got {self.dims}")
        if not (np.isfinite(self.imitation_seconds) and self.imitation_seconds > 0):
            raise ValueError(f"imitation_seconds: expected a finite number > 0, got {self.imitation_seconds}")
        for name in ("imitation_iterations", "iterations_per_eval"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name}: expected an integer ≥ 1 or None, got {getattr(self, name)}")
        if (list(self.eval_times_s) != sorted(self.eval_times_s) or not self.eval_times_s
                or self.eval_times_s[0] <= 0 or not np.all(np.isfinite(self.eval_times_s))):
            raise ValueError(f"eval_times_s: expected increasing positive times, got {self.eval_times_s}")
        if self.covariance not in ("auto", "expm", "cholesky"):
            raise ValueError(f"covariance: expected 'auto', 'expm' or 'cholesky', got {self.covariance!r}")
        if self.n_concatenations < 1 or self.n_rollouts < 2:
            raise ValueError("n_concatenations ≥ 1 and n_rollouts ≥ 2 expected")
        if self.neural_discriminator and self.neural_join_time() is None:
            raise ValueError(f"eval_times_s: with neural_discriminator, some evaluation time before the last must "
                             f"be ≥ neural.start_fraction ({self.neural.start_fraction}) × the last, where the "
                             f"classifier joins; got {self.eval_times_s}")

    def neural_join_time(self) -> float | None:
        """The training time (s) at which D_φ joins: the first segment start (0 or an evaluation
        time before the last) at or after neural.start_fraction of the last; None if none is."""
        starts = (0.0,) + tuple(self.eval_times_s[:-1])
        return next((t for t in starts if t >= self.neural.start_fraction * self.eval_times_s[-1]), None)


def concatenate_letters(letters: dict, dim: int, rng: np.random.Generator) -> Demonstrations:
    """d/2 letters drawn at random (without replacement while there are enough), each with a
    random permutation of its demos, stacked coordinate-wise into (n, T, d) demonstrations."""
    names = sorted(letters)
    k = dim // 2
    chosen = list(rng.choice(names, size=k, replace=k > len(names)))
    n = min(letters[name].n_demos for name in chosen)
    pos, vel, acc = [], [], []
    for name in chosen:
        order = rng.permutation(letters[name].n_demos)[:n]
        d = letters[name]
        pos.append(d.positions[order])
        vel.append(d.velocities[order])
        acc.append(d.control[order])
    dt = letters[chosen[0]].dt
    return Demonstrations.from_positions(np.concatenate(pos, -1), dt, velocities=np.concatenate(vel, -1),
                                         accelerations=np.concatenate(acc, -1), name="+".join(chosen),
                                         metadata={"letters": chosen})


def final_state_figures(policy, dynamics, demos, config: HighDimConfig, generator) -> dict:
    """10 stochastic rollouts of horizon_factor · T steps from perturbed demo initial states."""
    d = dynamics.dim
    pick = torch.randint(demos.n_demos, (config.n_rollouts,), generator=generator).numpy()
    start = demos.state[pick, 0].copy()
    start[:, :d] += config.eval_position_noise_std * torch.randn((config.n_rollouts, d), generator=generator,
                                                                 dtype=torch.float64).numpy()
    with torch.no_grad():
        states, _ = rollout_time_independent(policy, dynamics, start, config.horizon_factor * demos.n_steps,
                                             generator=generator)
    x = states.numpy()[..., :d].transpose(1, 0, 2)  # (n, T', d)
    final = x[:, -1]
    target = demos.positions[:, -1].mean(0)
    dist = np.linalg.norm(final - target, axis=-1).mean()
    std = final.std(0).mean()
    return {"log_final_dist": float(np.log(dist)), "log_final_std": float(np.log(std)),
            "diverged": int(diverged(x, demos.positions).sum())}


def run_high_dim(config: HighDimConfig, out=None, plots=None, progress: bool = True, log=print,
                 resume: bool = False, executor=None) -> dict:
    """Output paths are checked first; each dimension is a unit: with `out`, the results are
    rewritten atomically after every one (failures recorded, `config_hash`, `complete`), and
    resume=True keeps the dimensions an earlier run of the same config finished (their letter
    draws are replayed, so the later dimensions get the same demonstrations)."""
    from ..primitives.serialization import check_output_file
    for path in [out] + ([Path(plots) / "x"] if plots is not None else []):
        if path is not None:
            check_output_file(path)
    torch.set_num_threads(1)
    data_dir = config.data_dir or default_data_dir()
    if data_dir is None:
        raise FileNotFoundError("data_dir: the high-dimensional test needs the PbDlib letters "
                                "(pass --data-dir or set GAMP_DATA_DIR)")
    letters = load_letters(data_dir)
    rng = np.random.default_rng(config.seed)
    results = resume_results(out, config, resume) if out is not None else None
    if results is None:
        results = {"config": asdict(config), "config_hash": config_hash(config), "dims": {}}
    # The letter draws of every dimension, in order (cheap): a resumed run skips the training.
    draws = {str(dim): [concatenate_letters(letters, dim, rng) for _ in range(config.n_concatenations)]
             for dim in config.dims}
    if executor is not None and executor.parallel:
        progress = False  # the workers' bars would interleave
    units = {str(dim): (lambda dim=dim: _run_dim(dim, draws[str(dim)], config, progress, log))
             for dim in config.dims}
    run_units(units, results, "dims", out, log, executor=executor)
    if plots is not None and results["dims"]:
        plot_high_dim(Path(plots) / "high_dim.png", results)
    return results


def _run_dim(dim: int, draws, config: HighDimConfig, progress, log) -> dict:
    """Train and evaluate the runs of one dimension; returns its part of the results."""
    times = [0.0] + list(config.eval_times_s)
    per_run = []
    for c, demos in enumerate(draws):
        dynamics = DoubleIntegrator(dim, demos.dt)
        seed = config.seed + 1000 * dim + c
        torch.manual_seed(seed)
        covariance = config.covariance if config.covariance != "auto" else ("expm" if dim <= 16 else "cholesky")
        policy = MLPGaussianPolicy(2 * dim, dim, hidden=config.hidden, covariance=covariance,
                                   init_log_std=config.init_log_std).normalize_to_demonstrations(demos)
        fit_behaviour_cloning(policy, demos, iterations=config.imitation_iterations or 10 ** 9,
                              learning_rate=config.imitation_learning_rate,
                              seconds=config.imitation_seconds, batch_size=config.imitation_batch, seed=seed)
        trainer = ChunkedAdversarialTrainer(policy, dynamics, demos, config=ChunkedConfig(
            **{**asdict(config.chunks), "seed": seed}))
        generator = torch.Generator().manual_seed(seed + 1)
        figures = [final_state_figures(policy, dynamics, demos, config, generator)]
        trained, train_start = 0.0, time.perf_counter()
        neural_from = None
        for start, t in zip(times[:-1], config.eval_times_s):
            if config.neural_discriminator and start == config.neural_join_time():
                neural_from = trainer.iteration
                trainer.enable_neural_discriminator(config.neural)
            # A step may end past its budget, so a slow machine can reach t before this segment.
            trainer.train(iterations=config.iterations_per_eval, seconds=max(t - trained, 0.0), progress=progress)
            trained += trainer.history["seconds"][-1]  # training time, the warm-up excluded
            figures.append(final_state_figures(policy, dynamics, demos, config, generator))
        per_run.append({"letters": demos.metadata["letters"], "figures": figures,
                        "iterations": trainer.iteration, "neural_from_iteration": neural_from,
                        "classifier_steps": len(trainer.neural.history) if trainer.neural is not None else 0,
                        "wall_seconds": time.perf_counter() - train_start})
        last = figures[-1]
        log(f"d={dim:2d} run {c}: {'+'.join(demos.metadata['letters'])} | after imitation: log dist "
            f"{figures[0]['log_final_dist']:.2f} log std {figures[0]['log_final_std']:.2f} | after "
            f"{trained:.0f} s ({trainer.iteration} it): log dist {last['log_final_dist']:.2f} "
            f"log std {last['log_final_std']:.2f} diverged {last['diverged']}")
    mean = lambda key: [float(np.mean([r["figures"][i][key] for r in per_run])) for i in range(len(times))]
    return {"dims": {str(dim): {
        "times_s": times, "log_final_dist": mean("log_final_dist"), "log_final_std": mean("log_final_std"),
        "diverged": int(sum(r["figures"][-1]["diverged"] for r in per_run)),
        "diverged_per_time": [int(sum(r["figures"][i]["diverged"] for r in per_run)) for i in range(len(times))],
        "runs": per_run}}}


def plot_high_dim(path, results: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for dim, r in results["dims"].items():
        for ax, key in zip(axes, ("log_final_dist", "log_final_std")):
            ax.plot(r["times_s"], r[key], "o-", label=f"d = {dim}")
    axes[0].set_title("log mean distance of final states to the demos' final state")
    axes[1].set_title("log mean std of final states")
    axes[1].axhline(np.log(0.05), color="k", ls="--", lw=0.8, label="std 0.05")
    for ax in axes:
        ax.set_xlabel("training time after imitation (s)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
