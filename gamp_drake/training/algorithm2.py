"""Algorithm 2: GAMP with learned dynamics refined from executions on the real system (paper,
section 3). The "real system" is any executor, here the hardware-equivalent Panda diagram."""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from ..data import Demonstrations, as_execution_records
from ..data.demonstrations import MAX_MAGNITUDE
from ..discriminators import NeuralDiscriminatorConfig, TimeGaussian, trajectory_features
from ..dynamics import DynamicsParameters, FixedParameterSets, GaussianInitialState, PerturbedPointMassEnsemble
from ..metrics import bhattacharyya_distance, distribution_metrics
from ..policies import TimeFeedbackPolicy
from ..policies.time_feedback import check_latent_size, latent_size
from .algorithm1 import Algorithm1Config, RobustTrainer
from .generator import EnsembleTrajectoryGenerator


@dataclass
class Algorithm2Config:
    """Settings of Algorithm 2 (defaults: panda-draw's schedule on a 3 kg point-mass model)."""

    n_members: int = 5               # L learned models (1: the single-model comparison)
    n_executions: int = 10           # M executions per iteration
    # Extra executions per iteration used neither by the dynamics update nor by its model
    # selection: the model-vs-real BD on them (heldout_model_vs_real_bd_before/after) is out of
    # sample, where the figures on the M executions are what the update was fitted (and chosen) on.
    n_heldout_executions: int = 0
    policy_seconds: float = 10.0     # (a) Algorithm 1 over the L members
    dynamics_seconds: float = 10.0   # (d) dynamics update, policy frozen
    policy_iterations: int | None = None    # optional caps on (a) and (d) (reproducible runs)
    dynamics_iterations: int | None = None
    mass: float = 3.0
    hidden: tuple[int, ...] = (20, 20)
    perturbation_std: float = 5.0    # initial perturbation forces (N, std over the demos)
    force_noise_std: float = 1.0     # initial learned force noise (N, every axis; learned per axis)
    surface: tuple | None = None     # (height, stiffness, damping): a known table in the model
    perturbation_inputs: str = "state"  # "state" (the paper's model g(ξ)) or "state_command"
    learn_mass: bool = False         # learn each member's apparent mass per axis too
    mass_spread: float = 0.0         # prior std of the members' log mass ratios (learn_mass)
    # Which axes learn their mass (None: those the demonstrations move along). An axis the task
    # holds still (the height of a letter drawn in a plane) barely shows its inertia in the
    # executions; measured, its learned mass drifted to the bound (24 kg), the next policies
    # lowered their height stiffness (161 → 73 N/m) and the pen's vertical chatter then
    # dominated the executions' BD.
    mass_axes: tuple | None = None
    n_basis: int = 30
    kp_init: float = 300.0           # N/m on the 3 kg model (ω ≈ 10 rad/s)
    n_latent: int = 0                # the eq.-15 policy's trajectory latent (TimeFeedbackPolicy)
    n_model_samples: int = 10        # per member, for the model-vs-real figures
    # (d) keeps the best ensemble it visits: every `select_every` steps the model-vs-real BD
    # (model samples of a selection seed, not the reported one) is checked and the update ends
    # on the best parameters seen, the starting ones included. Near a match the adversarial
    # steps on 10 executions mostly wander (measured: a 0.38 model drifted to 0.66, an axis the
    # letter hardly moves to the mass bound, and the next policy's executions from BD 1.0 to 12.8).
    keep_best_model: bool = True
    select_every: int = 20
    policy: Algorithm1Config = field(default_factory=lambda: Algorithm1Config(
        n_samples=16, features="state", q_data_shrinkage=0.3, learning_rate=0.01))
    # The dynamics update: measured on G (free), two iterations each, model-vs-real BD ratios
    # 0.89, 0.64 (lr 0.01), 0.84, 0.59 (0.05), 0.64, 0.44 (0.15); without q_data shrinkage
    # (lr 0.15) 0.93, 1.08.
    dynamics: Algorithm1Config = field(default_factory=lambda: Algorithm1Config(
        n_samples=16, features="state", q_data_shrinkage=0.3, learning_rate=0.15))
    # (a) with D_q · D_φ (eq. 8) on the paper's schedule within each policy update: D_q alone
    # for neural.start_fraction of its budget, then a classifier re-initialized (the run's seed)
    # at a smaller learning rate.
    neural_discriminator: bool = False
    neural: NeuralDiscriminatorConfig = field(default_factory=NeuralDiscriminatorConfig)
    seed: int = 0

    def __post_init__(self):
        for name in ("policy", "dynamics"):
            if isinstance(getattr(self, name), dict):
                setattr(self, name, Algorithm1Config(**getattr(self, name)))
        if isinstance(self.neural, dict):
            self.neural = NeuralDiscriminatorConfig(**self.neural)
        if not isinstance(self.neural_discriminator, bool):
            raise ValueError(f"neural_discriminator: expected True or False, got {self.neural_discriminator!r}")
        self.hidden = tuple(self.hidden)
        if self.select_every < 1:
            raise ValueError(f"select_every: expected ≥ 1, got {self.select_every}")
        check_latent_size(self.n_latent)
        if self.n_members < 1 or self.n_executions < 2:
            raise ValueError("n_members ≥ 1 and n_executions ≥ 2 expected")
        if isinstance(self.n_heldout_executions, bool) or not isinstance(self.n_heldout_executions, int) \
                or self.n_heldout_executions < 0 or self.n_heldout_executions == 1:
            raise ValueError(f"n_heldout_executions: expected 0 or an integer ≥ 2, got {self.n_heldout_executions!r}")
        if self.n_executions + self.n_heldout_executions > 1000:  # an iteration's seeds span 1,000
            raise ValueError(f"n_executions + n_heldout_executions: expected ≤ 1000, got "
                             f"{self.n_executions + self.n_heldout_executions}")
        for name in ("policy_seconds", "dynamics_seconds", "mass"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
        for name in ("policy_iterations", "dynamics_iterations"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
                raise ValueError(f"{name}: expected an integer ≥ 1 or None, got {value!r}")
        for name in ("perturbation_std", "force_noise_std", "mass_spread"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite number ≥ 0, got {value!r}")


class Algorithm2:
    """The loop of Algorithm 2 around an `executor(policy, initial_positions, seeds,
    discriminator) → list of ExecutionRecord or Demonstrations` (e.g.
    systems.executions.execute_many; `gamp_drake.refine` wraps a user's `execute`).

    iterate() runs one iteration and returns its figures: (a) policy update by Algorithm 1
    over the ensemble; (b) executions from random demo initial states; (c) q_θ,data fitted on
    the executions; (d) dynamics update by the same trainer with the policy frozen and the
    ensemble's parameters optimized. Executions that stopped early are counted and left out of
    the fits.
    """

    def __init__(self, demos: Demonstrations, executor, config: Algorithm2Config | None = None,
                 policy: TimeFeedbackPolicy | None = None,
                 ensemble: PerturbedPointMassEnsemble | None = None):
        """policy: start from this policy (e.g. a trained model's; default: initialized from the
        demos); ensemble: start from these learned models (default: new ones around a point
        mass of config.mass)."""
        self.config = cfg = config or Algorithm2Config()
        self.demos, self.executor = demos, executor
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        if ensemble is not None and ensemble.n_members != cfg.n_members:
            raise ValueError(f"ensemble: has {ensemble.n_members} members, config.n_members is {cfg.n_members}")
        self.ensemble = ensemble if ensemble is not None else PerturbedPointMassEnsemble(cfg.n_members, demos.state_dim // 2, demos.dt, cfg.mass,
                                                   cfg.hidden, cfg.perturbation_std, demos.state,
                                                   cfg.force_noise_std, surface=cfg.surface,
                                                   inputs=cfg.perturbation_inputs,
                                                   reference_commands=demos.control, learn_mass=cfg.learn_mass,
                                                   mass_spread=cfg.mass_spread, mass_axes=self.mass_axes(demos),
                                                   seed=cfg.seed)
        if policy is not None and latent_size(policy) != cfg.n_latent:
            raise ValueError(f"n_latent: the given policy has a trajectory latent of {latent_size(policy)}, "
                             f"the config says {cfg.n_latent}")
        self.policy = policy if policy is not None else TimeFeedbackPolicy.from_demonstrations(
            demos, n_basis=cfg.n_basis, kp_init=cfg.kp_init, n_latent=cfg.n_latent)
        self.initial_state = GaussianInitialState.fit(demos)
        self.parameter_sets = FixedParameterSets([DynamicsParameters()] * cfg.n_members)
        generator = EnsembleTrajectoryGenerator(self.policy, self.ensemble, self.initial_state, demos.n_steps)
        self.policy_trainer = RobustTrainer(self.policy, None, self.initial_state, self.parameter_sets, demos,
                                            replace(cfg.policy, n_dynamics=cfg.n_members, seed=cfg.seed),
                                            generator=generator)
        self.iteration = 0
        self.history: list[dict] = []
        self.executions: list[Demonstrations] = []

    def mass_axes(self, demos: Demonstrations) -> tuple:
        """config.mass_axes, or the axes along which the demonstrations' velocities vary."""
        if self.config.mass_axes is not None:
            return tuple(self.config.mass_axes)
        dim = demos.state_dim // 2
        var = demos.state[..., dim:].reshape(-1, dim).var(0)
        return tuple(bool(v) for v in var > 1e-6 * var.max())

    def model_samples(self, initial_state=None, seed: int = 0, with_controls: bool = False) -> np.ndarray:
        """States (L·m, T, n) of the policy through every member (no gradients); with_controls:
        [ξ_t, u_t] (L·m, T, n + d_u)."""
        gen = EnsembleTrajectoryGenerator(self.policy, self.ensemble, initial_state or self.initial_state,
                                          self.demos.n_steps)
        states, controls = gen.sample(self.parameter_sets.sets, self.config.n_model_samples, seed=seed)
        z = trajectory_features(states, controls) if with_controls else states
        return z.reshape((-1,) + z.shape[2:])

    def discriminator_models(self):
        """(q_data, q_samples) for the DiscriminatorSystem that monitors the executions:
        q_samples fitted on the current model's samples (all members pooled)."""
        z = self.model_samples(seed=self.config.seed + 17, with_controls=self.config.policy.features != "state")
        # q_data is the policy trainer's (fitted once on the demos, same features and floor).
        return self.policy_trainer.q_data, TimeGaussian.fit(z, reg=self.policy_trainer.q_reg)

    def update_policy(self, progress: bool = False) -> dict:
        """(a): Algorithm 1 over the current ensemble (its budget or step cap); returns the
        policy's gains summary."""
        cfg = self.config
        trainer = self.policy_trainer
        trainer.q_samples = None  # restarts: the models changed
        if cfg.neural_discriminator:  # each update starts on D_q alone, at the policy's own learning rate
            trainer.neural = None
            for group in trainer.optimizer.param_groups:
                group["lr"] = cfg.policy.learning_rate
            trainer.train_with_learned_discriminator(cfg.policy_iterations, cfg.policy_seconds, cfg.neural, progress)
        else:
            trainer.train(iterations=cfg.policy_iterations, seconds=cfg.policy_seconds, progress=progress)
        return self.policy.gains_summary(self.demos.n_steps)

    def iterate(self, progress: bool = False) -> dict:
        cfg = self.config
        start = time.perf_counter()
        # (a) policy update over the ensemble (a diverging one keeps its last good policy).
        try:
            gains = self.update_policy(progress)
            policy_update = None
        except FloatingPointError as exc:
            gains, policy_update = self.policy.gains_summary(self.demos.n_steps), f"stopped early: {exc}"
        # (b) executions from random demo initial states (random arm configurations inside).
        M, H = cfg.n_executions, cfg.n_heldout_executions
        picks = self.rng.integers(0, self.demos.n_demos, M + H)
        seeds = cfg.seed * 100_000 + self.iteration * 1_000 + np.arange(M + H)
        records = as_execution_records(self.executor(
            self.policy, self.demos.state[picks, 0, :self.demos.state_dim // 2], seeds, self.discriminator_models()))
        mark_diverged(records)
        records, heldout_records = records[:M], records[M:]
        complete = lambda rs: [r for r in rs if r.stopped is None and len(r.state) >= self.demos.n_steps]
        good, heldout = complete(records), complete(heldout_records)
        figures = {"iteration": self.iteration, "gains": gains,
                   "stopped": [r.stopped for r in records if r.stopped is not None],
                   "n_executions": len(records), "n_used": len(good),
                   "log_dq": [r.log_dq for r in records],
                   "log_dq_mean": float(np.mean([r.log_dq for r in records if r.log_dq is not None]))
                   if any(r.log_dq is not None for r in records) else None,
                   "policy_iterations": self.policy_trainer.iteration}
        if policy_update is not None:
            figures["policy_update"] = policy_update
        held = None
        if H:
            figures.update({"n_heldout": len(heldout_records), "n_heldout_used": len(heldout),
                            "heldout_stopped": [r.stopped for r in heldout_records if r.stopped is not None],
                            "heldout_model_vs_real_bd_before": None, "heldout_model_vs_real_bd_after": None})
            if len(heldout) >= 2:
                held_states = np.stack([r.state[:self.demos.n_steps] for r in heldout])
                held = (held_states, GaussianInitialState.fit(Demonstrations(
                    state=held_states, control=np.stack([r.control[:self.demos.n_steps] for r in heldout]),
                    dt=self.demos.dt)))
                figures["heldout_model_vs_real_bd_before"] = self._heldout_bd(held)
        if len(good) < 2:
            figures.update({"real": None, "model_vs_real_bd_before": None, "model_vs_real_bd_after": None,
                            "seconds": time.perf_counter() - start})
            self.history.append(figures)
            self.iteration += 1
            return figures
        T = self.demos.n_steps
        executions = Demonstrations(state=np.stack([r.state[:T] for r in good]),
                                    control=np.stack([r.control[:T] for r in good]), dt=self.demos.dt,
                                    name=f"executions_{self.iteration}")
        self.executions.append(executions)
        figures["real"] = distribution_metrics(self.demos.state, executions.state)
        # What the policy commands on average per axis, beside the demos' (e.g. a press force).
        figures["mean_command"] = executions.control.mean((0, 1)).tolist()
        figures["demo_mean_command"] = self.demos.control.mean((0, 1)).tolist()
        # (c) q_θ,data on the executions, and (d) the dynamics update, policy frozen.
        exec_init = GaussianInitialState.fit(executions)
        figures["model_vs_real_bd_before"] = bhattacharyya_distance(
            executions.state, self.model_samples(exec_init, seed=self.iteration))
        generator = EnsembleTrajectoryGenerator(self.policy, self.ensemble, exec_init, T, freeze_policy=True)
        try:
            dyn = RobustTrainer(self.policy, None, exec_init, self.parameter_sets, executions,
                                replace(cfg.dynamics, n_dynamics=cfg.n_members, seed=cfg.seed + self.iteration),
                                generator=generator, parameters=self.ensemble.parameters())
        except np.linalg.LinAlgError:  # executions without spread: no q_θ,data to fit the models to
            figures.update({"dynamics_update": "skipped: the executions have no spread to fit q_θ,data on",
                            "model_vs_real_bd_after": None, "seconds": time.perf_counter() - start})
            self.history.append(figures)
            self.iteration += 1
            return figures
        selection = (_BestModel(self, executions.state, exec_init, seed=7_000 + self.iteration)
                     if cfg.keep_best_model else None)
        try:
            dyn.train(iterations=cfg.dynamics_iterations, seconds=cfg.dynamics_seconds, progress=progress,
                      callback=selection)
        except FloatingPointError as exc:  # the ensemble keeps its last good parameters
            figures["dynamics_update"] = f"stopped early: {exc}"
        if selection is not None:
            selection.restore()
            figures["dynamics_selected_iteration"] = selection.iteration
        figures["model_vs_real_bd_after"] = bhattacharyya_distance(
            executions.state, self.model_samples(exec_init, seed=self.iteration))
        if held is not None:
            figures["heldout_model_vs_real_bd_after"] = self._heldout_bd(held)
        figures["dynamics_iterations"] = dyn.iteration
        figures["force_noise_std"] = self.ensemble.force_noise_std.detach().numpy().tolist()
        figures["apparent_mass"] = self.ensemble.apparent_mass.detach().numpy().tolist()
        figures["seconds"] = time.perf_counter() - start
        self.history.append(figures)
        self.iteration += 1
        return figures

    def _heldout_bd(self, held) -> float:
        """Model-vs-real BD on the held-out executions (model samples from their starts)."""
        states, initial = held
        return bhattacharyya_distance(states, self.model_samples(initial, seed=self.iteration))

    def config_dict(self) -> dict:
        return asdict(self.config)


def mark_diverged(records):
    """A run that blew up is a stopped run, not data: its `stopped` says so. Returns records."""
    for r in records:
        if r.stopped is None and len(r.state) and not (np.all(np.isfinite(r.state))
                                                       and np.abs(r.state).max() <= MAX_MAGNITUDE):
            r.stopped = "diverged: non-finite or huge states"
    return records


class _BestModel:
    """The dynamics update's model selection: a training callback that keeps the ensemble
    parameters with the lowest model-vs-real BD (checked every config.select_every steps)."""

    def __init__(self, loop: Algorithm2, real_states, initial_state, seed: int):
        self.loop, self.real, self.initial, self.seed = loop, real_states, initial_state, seed
        self.iteration = 0
        self.bd = self._score()
        self.state = copy.deepcopy(loop.ensemble.state_dict())

    def _score(self) -> float:
        return bhattacharyya_distance(self.real, self.loop.model_samples(self.initial, seed=self.seed))

    def __call__(self, trainer) -> None:
        if trainer.iteration % self.loop.config.select_every:
            return
        bd = self._score()
        if bd < self.bd:
            self.bd, self.iteration = bd, trainer.iteration
            self.state = copy.deepcopy(self.loop.ensemble.state_dict())

    def restore(self) -> None:
        self.loop.ensemble.load_state_dict(self.state)
