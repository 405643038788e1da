"""`fit`: robust GAMP (Algorithm 1) on the user's demonstrations, with the settings measured best
on the paper's experiments, for every policy kind."""

from __future__ import annotations

import contextlib
import dataclasses
import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..data import Demonstrations
from ..discriminators import NeuralDiscriminatorConfig
from ..dynamics import DoubleIntegrator, GaussianInitialState, UniformParameterDistribution
from ..policies import MLPGaussianPolicy, ProductOfPolicies, TimeFeedbackPolicy
from ..policies.time_feedback import check_latent_init, check_latent_size
from ..taskspaces import FixedFrameMap, ObjectFrameMap
from ..training import (Algorithm1Config, ChunkedAdversarialTrainer, ChunkedConfig, RobustTrainer,
                        fit_behaviour_cloning)
from .model import GampModel

POLICY_KINDS = ("time_feedback", "mlp", "product")
#: Share of a time-independent fit's `seconds` spent on the imitation (maximum-likelihood)
#: initialization: the paper's moving-object schedule, 5 s of 20.
IMITATION_SHARE = 0.25


#: The eq.-15 policy's trajectory latent size by default (FitConfig.n_latent; measured there).
DEFAULT_N_LATENT = 2

#: force_noise_std="auto": p(θ_f)'s force-noise std reaches this many control stds of the demos
#: (the letters: 14 N over a mean control std of 5.5 N).
FORCE_NOISE_PER_CONTROL_STD = 2.5


def measured_algorithm_config() -> Algorithm1Config:
    """Algorithm 1 as measured best on the letters, the default of `fit` and of the letters
    experiment. State features: with white policy noise, matching the per-step marginals of u as
    well (eq. 5's [ξ, u]) forbids the noise that produces the demonstrations' state spread (on G:
    sample spread 18 % of the demos' with [ξ, u], 58 % with ξ). q_data's covariances shrunk 30 %
    towards their diagonals (13 demos in 4-D; mean BD in θ1 over the 14 letters 0.475 → 0.363).
    Eq. 8's sum over the steps, not their mean (lower BD than the time average on 83–95 % of the
    14 letters × 3 seeds, docs/design.md)."""
    return Algorithm1Config(features="state", q_data_shrinkage=0.3, time_reduction="sum")


@dataclass
class FitConfig:
    """What `fit` does; every field is validated before any work.

    Robustness p(θ_f): force noise std and extra initial-position noise std, each uniform in
    variance over its (low, high) range (metres, newtons; measured on the 14 letters: BD θ2 0.52
    → 0.45 against ranges uniform in std). force_noise_std="auto" (the default): up to
    FORCE_NOISE_PER_CONTROL_STD × the demos' control std, the letters' 14 N for their mean control
    std of 5.5 N, so that the noise follows a dataset's forces (measured on five LASA shapes, whose
    controls are 2–3× smaller: BD θ1 / θ2 / θ3 0.66 / 0.51 / 0.62 with 14 N, 0.36 / 0.51 / 0.36
    with 7 N). Time-independent kinds
    train on chunks whose starts are perturbed instead (chunk_position_noise_std,
    chunk_velocity_noise_std: the moving-object experiment's "GAMP + noise").
    Gain bounds of eq.-15 policies: kp_max = kp_max_factor · m / dt², kv_max = kv_max_factor · m /
    dt (m the mass, dt the demos' step): 1000 N/m and 150 N·s/m at 1 kg and 10 ms. kv_max at
    1.5 m / dt is three quarters of the discrete velocity loop's stability limit 2 m / dt
    (closed-loop eigenvalues ≤ 0.93 in modulus with kp_max). Measured at 4000 iterations: with
    m / dt (100) the damping sat at its bound on 59 % and 94 % of the steps of LASA's GShape and
    Angle, with 1.5 m / dt on none, mean BD unchanged (θ1/θ2/θ3 0.540/0.465/0.521 vs
    0.539/0.464/0.521 on GShape, Angle, G, W). A fit reports the share of steps a bound is
    active on (`history["gain_bounds"]`) and warns where it is most of an axis the demos move.
    Trajectory latent of eq.-15 policies (n_latent, see TimeFeedbackPolicy): a force P(t) w with
    w ~ N(0, I) drawn once per trajectory, beside the white per-step noise. Measured on the 14
    letters × 3 seeds at 3,000 iterations: BD θ1 / θ2 / θ3 0.204 / 0.384 / 0.243 with 2 against
    0.317 / 0.465 / 0.347 without, lower in every one of the 42 units and environments (the
    mean's MSE 0.0021 against 0.0015). latent_init="demos" starts P(t) at the demos' leading
    whole-trajectory variations instead of zero (TimeFeedbackPolicy.initialize_latent; compared
    in docs/experiments.md).
    """

    policy: str = "time_feedback"
    seconds: float | None = None
    iterations: int | None = None
    seed: int = 0
    mass: float = 1.0
    force_noise_std: tuple[float, float] | str = "auto"
    init_position_noise_std: tuple[float, float] = (0.0, 0.035)
    noise_uniform_in: str = "variance"
    # Eq.-15 policy.
    n_basis: int = 30
    kp_init: float = 100.0              # N/m per kg of mass (ω ≈ 10 rad/s), critically damped
    noise_std_init: float | None = None  # None: the demos' control spread
    full_noise: bool = True
    n_latent: int | None = None         # trajectory latent's size (None: 2 for eq. 15, else 0)
    latent_init: str = "zero"           # the latent's start: zero (eq. 15) or "demos" (initialize_latent)
    kp_max_factor: float = 0.1
    kv_max_factor: float = 1.5
    algorithm: Algorithm1Config = field(default_factory=measured_algorithm_config)
    # Time-independent kinds (MLP, product): the moving-object experiment's settings.
    hidden: tuple[int, ...] = (150, 150)
    covariance: str = "expm"
    init_log_std: float = -1.0
    imitation_iterations: int = 300
    imitation_batch: int = 512
    imitation_learning_rate: float = 3e-3
    chunk_position_noise_std: float = 0.03
    chunk_velocity_noise_std: float = 0.1
    chunks: ChunkedConfig = field(default_factory=lambda: ChunkedConfig(
        n_chunks=64, chunk_length=25, n_components=10, learning_rate=1e-3))
    progress: bool = True
    # The learned classifier D_φ multiplying D_q (eq. 8), on the paper's schedule (D_q alone for
    # neural.start_fraction of the budget, then both at a smaller policy learning rate).
    neural_discriminator: bool = False
    neural: NeuralDiscriminatorConfig = field(default_factory=NeuralDiscriminatorConfig)

    def __post_init__(self):
        if isinstance(self.algorithm, dict):
            self.algorithm = Algorithm1Config(**self.algorithm)
        if isinstance(self.chunks, dict):
            self.chunks = ChunkedConfig(**self.chunks)
        if isinstance(self.neural, dict):
            self.neural = NeuralDiscriminatorConfig(**self.neural)
        if not isinstance(self.neural_discriminator, bool):
            raise ValueError(f"neural_discriminator: expected True or False, got {self.neural_discriminator!r}")
        if self.policy not in POLICY_KINDS:
            raise ValueError(f"policy: expected one of {POLICY_KINDS}, got {self.policy!r}")
        if self.seconds is None and self.iterations is None:
            raise ValueError("seconds/iterations: give a training budget (seconds) or an iteration count")
        if self.seconds is not None:
            _check_number(self.seconds, "seconds", low=0.0, open_low=True)
        if self.iterations is not None:
            _check_int(self.iterations, "iterations", 1)
        check_seed(self.seed)
        if not isinstance(self.progress, bool):
            raise ValueError(f"progress: expected True or False, got {self.progress!r}")
        for name in ("mass", "kp_init", "kp_max_factor", "kv_max_factor"):
            _check_number(getattr(self, name), name, low=0.0, open_low=True)
        for name in ("force_noise_std", "init_position_noise_std"):
            value = getattr(self, name)
            if name == "force_noise_std" and isinstance(value, str) and value == "auto":
                continue
            try:
                if np.ndim(value) == 0:
                    value = (0.0, value)
                lo, hi = (float(v) for v in value) if len(value) == 2 else (np.nan, np.nan)
            except (TypeError, ValueError):
                lo = hi = np.nan
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"{name}: expected a (low, high) range with 0 ≤ low ≤ high, got {getattr(self, name)!r}")
            setattr(self, name, (lo, hi))
        if self.noise_uniform_in not in ("std", "variance"):
            raise ValueError(f"noise_uniform_in: expected 'std' or 'variance', got {self.noise_uniform_in!r}")
        if self.noise_std_init is not None:
            _check_number(self.noise_std_init, "noise_std_init", low=0.0, open_low=True)
        if self.n_latent is not None:
            check_latent_size(self.n_latent)
        check_latent_init(self.latent_init, self.latent_size)  # 0 for the time-independent kinds
        if self.n_latent and self.policy != "time_feedback":
            raise ValueError(f"n_latent: a trajectory latent is a time_feedback policy's; got policy={self.policy!r}")
        _check_int(self.n_basis, "n_basis", 2)
        _check_int(self.imitation_iterations, "imitation_iterations", 0)
        _check_int(self.imitation_batch, "imitation_batch", 1)
        _check_number(self.imitation_learning_rate, "imitation_learning_rate", low=0.0, open_low=True)
        _check_number(self.chunk_position_noise_std, "chunk_position_noise_std", low=0.0)
        _check_number(self.chunk_velocity_noise_std, "chunk_velocity_noise_std", low=0.0)
        try:
            widths = tuple(self.hidden)
        except TypeError:
            widths = ()
        if not widths or not all(isinstance(h, (int, np.integer)) and not isinstance(h, bool) and h >= 1
                                 for h in widths):
            raise ValueError(f"hidden: expected a sequence of integer layer widths ≥ 1, got {self.hidden!r}")
        self.hidden = tuple(int(h) for h in widths)
        if self.covariance not in ("expm", "cholesky"):
            raise ValueError(f"covariance: expected 'expm' or 'cholesky', got {self.covariance!r}")

    @property
    def latent_size(self) -> int:
        """n_latent, its default (None) resolved for the policy kind."""
        if self.n_latent is None:
            return DEFAULT_N_LATENT if self.policy == "time_feedback" else 0
        return int(self.n_latent)

    def resolved_for(self, demos) -> "FitConfig":
        """This config with force_noise_std "auto" made a range for the demos (their commands'
        std, averaged over axes, × FORCE_NOISE_PER_CONTROL_STD) and n_latent's default made its
        size, so that a model records what it was trained with."""
        changes = {} if self.n_latent is not None else {"n_latent": self.latent_size}
        if isinstance(self.force_noise_std, str) and self.force_noise_std == "auto":
            high = FORCE_NOISE_PER_CONTROL_STD * float(np.asarray(demos.control).std(axis=(0, 1)).mean())
            changes["force_noise_std"] = (0.0, high)
        return replace(self, **changes) if changes else self

    def parameter_distribution(self) -> UniformParameterDistribution:
        """p(θ_f) of these ranges (resolve "auto" first: resolved_for)."""
        if isinstance(self.force_noise_std, str):
            raise ValueError("force_noise_std: 'auto' is resolved against the demonstrations (resolved_for) first")
        return UniformParameterDistribution(self.noise_uniform_in, force_noise_std=self.force_noise_std,
                                            init_position_noise_std=self.init_position_noise_std)

    def gain_bounds(self, dt: float) -> tuple[float, float]:
        return self.kp_max_factor * self.mass / dt ** 2, self.kv_max_factor * self.mass / dt

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def fit(demos: Demonstrations, seconds: float | None = None, iterations: int | None = None,
        seed: int = 0, *, policy: str = "time_feedback", config: FitConfig | None = None,
        **options) -> GampModel:
    """Train a movement primitive on `demos` by robust GAMP; returns a GampModel.

    seconds: training budget (wall clock, after the compiled kernels are warmed up); iterations:
    an iteration count (reproducible); both: whichever comes first. policy: "time_feedback"
    (eq. 15), "mlp" or "product" (fixed frame × the object's frame from the demos' contexts).
    options: any FitConfig field, e.g. force_noise_std=(0.0, 14.0),
    init_position_noise_std=(0.0, 0.035), mass=3.0, progress=False.
    """
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos: expected gamp_drake.Demonstrations, got {type(demos).__name__}")
    base = dataclasses.asdict(config) if config is not None else {}
    unknown = sorted(set(options) - {f.name for f in dataclasses.fields(FitConfig)})
    if unknown:
        raise TypeError(f"fit: unknown option(s) {unknown}; see gamp_drake.FitConfig")
    base.update(options)
    base.update(policy=policy, seed=seed)
    if seconds is not None or iterations is not None or config is None:
        base.update(seconds=seconds, iterations=iterations)
    cfg = FitConfig(**base)
    with _torch_threads(1):  # small batched ops: threads cost more than they bring
        return _fit(demos, cfg)


def _fit(demos: Demonstrations, cfg: FitConfig) -> GampModel:
    # The model's commands are forces on its mass: controls recorded for another mass are rescaled.
    demos = demos.with_mass(cfg.mass)
    cfg = cfg.resolved_for(demos)  # the model records the range it was trained with
    check_trainable(demos)
    if demos.state_dim != 2 * demos.control_dim:
        raise ValueError(f"demos: expected ξ = [x, ẋ] with a command per coordinate (state_dim = 2 · "
                         f"control_dim), got {demos.state_dim} and {demos.control_dim}")
    torch.manual_seed(cfg.seed)
    start = time.perf_counter()
    dynamics = DoubleIntegrator(demos.control_dim, demos.dt, cfg.mass)
    initial_state = GaussianInitialState.fit(demos)
    distribution = cfg.parameter_distribution()
    if cfg.policy == "time_feedback":
        trainer = build_time_feedback_trainer(demos, cfg, dynamics, initial_state)
        setup = time.perf_counter() - start
        _train(trainer, cfg, cfg.seconds)
        history = _history(trainer, setup)
        q_data = trainer.q_data
        _check_trained(trainer, cfg)
    else:
        policy_net, imitation = _imitation(demos, cfg)
        trainer = ChunkedAdversarialTrainer(policy_net, dynamics, demos, discriminator_maps(demos),
                                            chunk_config(cfg))
        setup = time.perf_counter() - start
        _train(trainer, cfg, None if cfg.seconds is None else cfg.seconds * (1 - IMITATION_SHARE))
        history = _history(trainer, setup)
        history["imitation"] = imitation
        q_data = trainer.q_data
        _check_trained(trainer, cfg)
    model = GampModel(trainer.policy, dynamics, initial_state, distribution, demos, q_data,
                      cfg.to_dict(), history)
    bounds = model.gain_bounds_report()
    if bounds is not None:
        model.history["gain_bounds"] = bounds
        # An axis the demos hold still (e.g. a drawing's height) may sit at its bound harmlessly.
        moving = demos.velocities.reshape(-1, demos.control_dim).var(0)
        moving = moving > 1e-6 * moving.max()
        bounds["moving_axes"] = moving.tolist()
        for gain in ("kp", "kv"):
            share = np.asarray(bounds[f"{gain}_at_bound_fraction"])
            busy = [int(i) for i in np.flatnonzero((share > 0.5) & moving)]
            if busy:
                warnings.warn(f"{gain}_max = {bounds[f'{gain}_max']:.4g} is active on "
                              f"{', '.join(f'{100 * share[i]:.0f} %' for i in busy)} of the steps of axis "
                              f"{', '.join(map(str, busy))}: raise {gain}_max_factor (FitConfig) if the demos "
                              f"need stiffer or more damped feedback", stacklevel=3)
    return model


@contextlib.contextmanager
def _torch_threads(n: int):
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def check_trainable(demos) -> None:
    """GAMP matches the demos' distribution: identical demonstrations give it none to match."""
    if float(np.ptp(demos.state, axis=0).max()) == 0.0:
        raise ValueError(f"demos: the {demos.n_demos} demonstrations are identical; GAMP matches the demos' "
                         "distribution, so it needs demonstrations that differ")


def _train(trainer, cfg: FitConfig, seconds) -> None:
    if cfg.neural_discriminator:
        trainer.train_with_learned_discriminator(cfg.iterations, seconds, cfg.neural, cfg.progress)
    else:
        trainer.train(iterations=cfg.iterations, seconds=seconds, progress=cfg.progress)


def build_time_feedback_trainer(demos, cfg: FitConfig, dynamics=None, initial_state=None) -> RobustTrainer:
    """Algorithm 1 for an eq.-15 policy initialized from the demos (what `fit` trains)."""
    check_trainable(demos)
    cfg = cfg.resolved_for(demos)
    dynamics = dynamics or DoubleIntegrator(demos.control_dim, demos.dt, cfg.mass)
    kp_max, kv_max = cfg.gain_bounds(demos.dt)
    kp_init = cfg.kp_init * cfg.mass
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=cfg.n_basis, kp_init=kp_init,
                                                    kv_init=2.0 * np.sqrt(kp_init * cfg.mass),
                                                    std_init=cfg.noise_std_init, full_noise=cfg.full_noise,
                                                    kp_max=kp_max, kv_max=kv_max, n_latent=cfg.latent_size,
                                                    latent_init=cfg.latent_init)
    return RobustTrainer(policy, dynamics, initial_state or GaussianInitialState.fit(demos),
                         cfg.parameter_distribution(), demos, replace(cfg.algorithm, seed=cfg.seed))


def discriminator_maps(demos):
    """The task spaces of a time-independent fit's discriminator: the demos' own space, and
    the object's frame when the demos carry object poses (eqs. 6–7)."""
    d = demos.control_dim
    maps = [FixedFrameMap(np.eye(d), np.zeros(d))]
    if demos.context is not None:
        maps.append(ObjectFrameMap(d))
    return maps


def chunk_config(cfg: FitConfig) -> ChunkedConfig:
    return replace(cfg.chunks, seed=cfg.seed, position_noise_std=cfg.chunk_position_noise_std,
                   velocity_noise_std=cfg.chunk_velocity_noise_std)


def time_independent_policy(demos, cfg: FitConfig):
    """The untrained time-independent policy of cfg.policy ("mlp", or "product": fixed frame ×
    object frame from the demos' contexts), normalized to the demos."""
    d = demos.control_dim
    context_dim = 0 if demos.context is None else demos.context.shape[1]
    if cfg.policy == "product":
        if demos.context is None or context_dim != d + d * d:
            raise ValueError(f"demos.context: a product policy adapts to an object pose [position ({d}), "
                             f"row-major rotation ({d}×{d})] per demo, width {d + d * d}; got "
                             f"{'none' if demos.context is None else context_dim}")
        policy = ProductOfPolicies.with_mlp_experts([FixedFrameMap(np.eye(d), np.zeros(d)), ObjectFrameMap(d)],
                                                    d, context_dim=context_dim, hidden=cfg.hidden,
                                                    covariance=cfg.covariance, init_log_std=cfg.init_log_std,
                                                    mass=cfg.mass, control="force")
    else:
        policy = MLPGaussianPolicy(demos.state_dim, d, context_dim=context_dim, hidden=cfg.hidden,
                                   covariance=cfg.covariance, init_log_std=cfg.init_log_std)
    return policy.normalize_to_demonstrations(demos)


def _imitation(demos, cfg: FitConfig):
    """The time-independent policy of cfg.policy, initialized by maximum likelihood."""
    policy = time_independent_policy(demos, cfg)
    seconds = None if cfg.seconds is None else cfg.seconds * IMITATION_SHARE
    start = time.perf_counter()
    losses = fit_behaviour_cloning(policy, demos, iterations=cfg.imitation_iterations,
                                   learning_rate=cfg.imitation_learning_rate, seconds=seconds,
                                   batch_size=cfg.imitation_batch, seed=cfg.seed)
    return policy, {"iterations": len(losses), "seconds": time.perf_counter() - start,
                    "final_nll": losses[-1] if losses else None}


def _check_trained(trainer, cfg: FitConfig) -> None:
    if trainer.iteration == 0:
        raise ValueError(f"seconds: the budget ({cfg.seconds} s) ended before one training iteration; raise it")


def _history(trainer, setup_seconds: float) -> dict:
    history = {"loss": list(trainer.history["loss"]), "iterations": trainer.iteration,
               "train_seconds": float(sum(trainer.history["seconds"])),
               "setup_seconds": float(setup_seconds + sum(trainer.history.get("warmup_seconds", [])))}
    if "neural_from_iteration" in trainer.history:
        history["neural_from_iteration"] = trainer.history["neural_from_iteration"]
        history["classifier_loss"] = list(trainer.neural.history)
    return history


def _check_number(value, name: str, low: float | None = None, open_low: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not np.isfinite(value) or (low is not None and (value <= low if open_low else value < low)):
        bound = "" if low is None else (f" > {low}" if open_low else f" ≥ {low}")
        raise ValueError(f"{name}: expected a finite number{bound}, got {value!r}")


def _check_int(value, name: str, low: int, high: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low \
            or (high is not None and value > high):
        bound = f"in [{low}, {high}]" if high is not None else f"≥ {low}"
        raise ValueError(f"{name}: expected an integer {bound}, got {value!r}")


#: Seeds are 32-bit: what every generator here (numpy, torch, Drake's RandomGenerator) takes.
MAX_SEED = 2 ** 32 - 1


def check_seed(seed, name: str = "seed") -> int:
    _check_int(seed, name, 0, MAX_SEED)
    return int(seed)
