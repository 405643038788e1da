"""Adversarial training of time-independent policies (MLP, product of policies) on demonstration
chunks, with one GMM discriminator per task space (paper, section 2.1.1, eqs. 6–7).

Each iteration draws random short chunks of the demonstrations, rolls the policy out from the
chunks' first states (optionally perturbed: "GAMP + noise"), refits each task space's q_samples
by stochastic EM and takes one optimizer step on −log D_q, where
    log q(τ) = Σ_p log q_p([y_p, ẏ_p]),   D_q = q_data / (q_data + q_samples),
so that a trajectory must look like the demonstrations in every task space at once.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from ..data.chunks import sample_chunks
from ..discriminators import BatchedGMM, NeuralDiscriminator, NeuralDiscriminatorConfig, generator_loss
from ..discriminators.gmm import point_monomials
from ..discriminators.loss import generator_loss_and_step_weights
from ..dynamics.policy_rollout import (NETWORK_PRECISIONS, CompiledRolloutPass, compiled_rollout_supports,
                                      rollout_compiled)
from ..dynamics.rollout import rollout_policy
from ..taskspaces.affine import add_affine_features_adjoint, affine_features, affine_terms, is_affine
from ..taskspaces.maps import IdentityMap, task_space_states
from .loop import TrainingLoop, adam


FEATURES = ("state", "state_control")


@dataclass
class ChunkedConfig:
    """Settings of ChunkedAdversarialTrainer."""

    n_chunks: int = 32               # rollouts per iteration
    chunk_length: int = 40           # steps per chunk
    position_noise_std: float = 0.0  # perturbation of the chunks' initial positions ("GAMP + noise")
    velocity_noise_std: float = 0.0  # ... and velocities
    force_noise_std: float = 0.0     # the dynamics' force noise σ_f during rollouts
    n_components: int = 10           # K of every q_data and q_samples GMM
    q_data_iterations: int = 50      # EM steps of the q_data fits
    memory: float = 0.5              # stochastic EM of q_samples: weight of the previous statistics
    q_samples_em_steps: int = 1      # EM steps of q_samples per policy step (the paper: 10) ...
    q_samples_points: int | None = None  # ... on this many of the samples' states (the paper: 1,000; None: all)
    reinit_every: int = 50           # k-means re-initialization of q_samples every this many steps
    q_reg: float = 1e-3              # covariance floor: this fraction of each feature's demo variance
    learning_rate: float = 1e-3
    grad_clip: float = 10.0
    seed: int = 0
    # The compiled rollout and adjoint where the policy allows it, and the discriminator's side
    # (features, log-densities, loss and their gradient) compiled where every map is affine.
    compiled: bool = True
    # The compiled rollout's layers: float32 errs ~1e-7 relative in the gradient, far below its
    # sampling noise, at ~3/4 of float64's iteration time; "float64" matches the torch graph to rounding.
    network_precision: str = "float32"
    # Each task space's discriminator features (eqs. 5–7): "state" [y_p, ẏ_p]; "state_control" adds
    # the command in that space, J_p u. Under velocity control they are [y_p, J_p u] either way.
    features: str = "state"

    def __post_init__(self):
        if self.q_samples_points is not None and self.q_samples_points < self.n_components:
            raise ValueError(f"q_samples_points: expected ≥ n_components ({self.n_components}) or None, got "
                             f"{self.q_samples_points}")
        for name in ("n_chunks", "n_components", "q_data_iterations", "reinit_every", "q_samples_em_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected ≥ 1, got {getattr(self, name)}")
        if self.chunk_length < 2:
            raise ValueError(f"chunk_length: expected ≥ 2, got {self.chunk_length}")
        for name in ("position_noise_std", "velocity_noise_std", "force_noise_std", "grad_clip"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name}: expected a finite number ≥ 0, got {getattr(self, name)}")
        if not 0.0 <= self.memory < 1.0:
            raise ValueError(f"memory: expected 0 ≤ memory < 1, got {self.memory}")
        for name in ("learning_rate", "q_reg"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {getattr(self, name)}")
        if self.features not in FEATURES:
            raise ValueError(f"features: expected one of {FEATURES}, got {self.features!r}")
        if self.network_precision not in NETWORK_PRECISIONS:
            raise ValueError(f"network_precision: expected one of {NETWORK_PRECISIONS}, got {self.network_precision!r}")
        if self.n_chunks * self.chunk_length < self.n_components:
            raise ValueError("n_chunks · chunk_length: fewer sample points than n_components")

    def to_dict(self) -> dict:
        return asdict(self)


def _as_tensor(x):
    return None if x is None else torch.tensor(np.asarray(x), dtype=torch.float64)


def rollout_noise(n_steps: int, n_samples: int, control_dim: int, noise_scale: float = 1.0,
                  generator: torch.Generator | None = None, force_noise_std: float = 0.0):
    """The reparametrized rollouts' noise: the policy's eps (T, N, d_u) (times noise_scale), the
    force noise's eta (T, N, d_u) and its std per sample sigma (N,), torch float64."""
    shape = (n_steps, n_samples, control_dim)
    eps = noise_scale * torch.randn(shape, generator=generator, dtype=torch.float64)
    # The force noise is drawn only where it acts: torch's float64 normals are slow.
    eta = (torch.randn(shape, generator=generator, dtype=torch.float64) if force_noise_std > 0
           else torch.zeros(shape, dtype=torch.float64))
    return eps, eta, torch.full((n_samples,), float(force_noise_std), dtype=torch.float64)


def rollout_time_independent(policy, dynamics, initial_state, n_steps: int, context=None,
                             noise_scale: float = 1.0, generator: torch.Generator | None = None,
                             force_noise_std: float = 0.0, compiled: bool = True,
                             network_precision: str = "float64"):
    """Reparametrized rollout of a time-independent policy: states (T, N, n) and commands
    (T, N, d_u) from initial_state (N, n), context (N, c) or None; noise_scale 0 rolls out the
    policy's mean. Differentiable (wrap in torch.no_grad() to evaluate). compiled: the compiled
    rollout and adjoint (dynamics.policy_rollout) for the policies it supports (the same values
    and gradients as the per-step torch graph, to rounding), else the torch graph;
    network_precision: the compiled rollout's layers (rollout_compiled)."""
    N = np.shape(initial_state)[0]
    eps, eta, sigma = rollout_noise(n_steps, N, dynamics.control_dim, noise_scale, generator, force_noise_std)
    # A copy: contexts often arrive as read-only broadcast views.
    ctx = _as_tensor(context)
    if compiled and compiled_rollout_supports(policy, dynamics):
        return rollout_compiled(policy, dynamics, initial_state, eps, sigma, eta, ctx, network_precision)
    return rollout_policy(lambda t, x, e: policy.sample(x, e, ctx), dynamics,
                          torch.as_tensor(initial_state, dtype=torch.float64), eps, sigma, eta)


class ChunkedAdversarialTrainer(TrainingLoop):
    """GAMP for a time-independent policy with sample(state (N, n), noise (N, d_u), context) and
    parameters(), e.g. MLPGaussianPolicy or ProductOfPolicies.

    discriminator_maps: the task spaces of the discriminator (default: the identity, one GMM
    over [x, ẋ]); each gets its own q_data (fitted once on all demo steps, mapped with each
    demo's context) and q_samples. On first-order dynamics (state x, command u = ẋ: the simple
    integrator of velocity control) each space's features are [y_p, J_p u], the state and the
    command in task space (eq. 7).
    """

    progress_label = "GAMP (chunks)"

    def __init__(self, policy, dynamics, demos, discriminator_maps=None,
                 config: ChunkedConfig | None = None):
        self.config = config or ChunkedConfig()
        if demos.state_dim != dynamics.state_dim:
            raise ValueError(f"demos.state: width {demos.state_dim} does not match the dynamics' "
                             f"state dimension {dynamics.state_dim}")
        if self.config.chunk_length > demos.n_steps:
            raise ValueError(f"chunk_length: expected ≤ n_steps = {demos.n_steps}, got "
                             f"{self.config.chunk_length}")
        self.policy, self.dynamics, self.demos = policy, dynamics, demos
        self.velocity_control = dynamics.state_dim == dynamics.control_dim
        self.maps = list(discriminator_maps) if discriminator_maps else [IdentityMap(dynamics.dim)]
        self.feature_layout = "velocity" if self.velocity_control else self.config.features
        self.compiled_features = self.config.compiled and all(is_affine(m) for m in self.maps)
        self.optimizer = adam(policy.parameters(), self.config.learning_rate)
        self.rng = np.random.default_rng(self.config.seed)
        self.noise_rng = torch.Generator().manual_seed(self.config.seed)
        self._rollout_pass = None  # (policy, its CompiledRolloutPass): built once, reused every step
        self.iteration = 0
        self.history: dict[str, list] = {"loss": [], "seconds": []}
        self.q_samples: list[BatchedGMM] | None = None
        self.neural = None
        self.fit_q_data()

    def enable_neural_discriminator(self, config=None):
        """From now on the loss is −log D_q − log D_φ (eq. 8), D_φ a classifier of chunks (all
        task spaces' features over the chunk), trained on the iteration's demonstration chunks
        against its rollouts; the policy's learning rate is scaled by config.policy_lr_scale."""
        config = config or NeuralDiscriminatorConfig()
        demo = self.features(torch.as_tensor(self.demos.state), _as_tensor(self.demos.step_context()),
                             torch.as_tensor(self.demos.control))
        self.neural = NeuralDiscriminator(torch.cat(demo, -1), parameter_dim=0,
                                          config=replace(config, use_parameters=False, seed=self.config.seed))
        self.scale_learning_rate(config.policy_lr_scale)
        return self.neural

    def features(self, state, context=None, commands=None) -> list[torch.Tensor]:
        """[y_p, ẏ_p] (..., D_p) for each discriminator space, with J_p u appended for
        config.features = "state_control"; [y_p, J_p u] under velocity control."""
        if self.velocity_control:
            x, u = torch.as_tensor(state, dtype=torch.float64), torch.as_tensor(commands, dtype=torch.float64)
            return [torch.cat([m(x, context), (m.jacobian(x, context) @ u.unsqueeze(-1)).squeeze(-1)], -1)
                    for m in self.maps]
        spaces = task_space_states(self.maps, state, context)
        if self.config.features == "state":
            return [z for z, _ in spaces]
        u = torch.as_tensor(commands, dtype=torch.float64).unsqueeze(-1)
        return [torch.cat([z, (J @ u).squeeze(-1)], -1) for z, J in spaces]

    def fit_q_data(self) -> list[BatchedGMM]:
        cfg = self.config
        generator = torch.Generator().manual_seed(cfg.seed)
        self.q_data, self.q_regs = [], []
        for z in self.features(torch.as_tensor(self.demos.state), _as_tensor(self.demos.step_context()),
                               torch.as_tensor(self.demos.control)):
            points = z.reshape(-1, z.shape[-1]).numpy()
            var = points.var(0)
            # A feature the demos never vary (e.g. an axis held still) still gets a floor.
            reg = cfg.q_reg * np.maximum(var, 1e-9 * var.max() + 1e-12)
            self.q_regs.append(reg)
            self.q_data.append(BatchedGMM.fit(points, cfg.n_components, cfg.q_data_iterations,
                                              reg=reg, generator=generator))
        return self.q_data

    def initial_noise_std(self) -> np.ndarray:
        d = self.dynamics.dim
        if self.velocity_control:
            return np.full(d, self.config.position_noise_std)
        return np.r_[np.full(d, self.config.position_noise_std), np.full(d, self.config.velocity_noise_std)]

    def rollout(self, initial_state, n_steps: int, context=None, noise_scale: float = 1.0):
        return rollout_time_independent(self.policy, self.dynamics, initial_state, n_steps, context,
                                        noise_scale, self.noise_rng, self.config.force_noise_std,
                                        self.config.compiled, self.config.network_precision)

    def train_discriminator(self, z_samples) -> list[BatchedGMM]:
        """Stochastic EM of each q_samples on the new samples' features (detached); k-means
        re-initialization at the first and every `reinit_every`-th iteration."""
        cfg = self.config
        points = [np.asarray(z.detach() if isinstance(z, torch.Tensor) else z).reshape(-1, z.shape[-1])
                  for z in z_samples]
        if cfg.q_samples_points is not None and cfg.q_samples_points < len(points[0]):
            pick = self.rng.choice(len(points[0]), cfg.q_samples_points, replace=False)
            points = [x[pick] for x in points]
        if self.q_samples is None:
            self.q_samples = [BatchedGMM.fit(x, cfg.n_components, iterations=5, reg=reg,
                                             generator=self.noise_rng)
                              for x, reg in zip(points, self.q_regs)]
            return self.q_samples
        for model, x in zip(self.q_samples, points):
            if self.iteration % cfg.reinit_every == 0:
                model.reinitialize(x, generator=self.noise_rng)
            model.stochastic_update(x, cfg.memory, iterations=cfg.q_samples_em_steps)
        return self.q_samples

    def log_densities(self, z, models) -> torch.Tensor:
        """Σ_p log q_p(z_p) over the task spaces, for features z_p (..., D_p); the mixtures'
        torch graph with compiled=False (the reference of the compiled step)."""
        total = 0.0
        for zp, model in zip(z, models):
            flat = zp.reshape(1, -1, zp.shape[-1])
            total = total + model.log_prob(flat, compiled=self.config.compiled)[0].reshape(zp.shape[:-1])
        return total

    def step(self) -> float:
        cfg = self.config
        chunks = sample_chunks(self.demos, cfg.n_chunks, cfg.chunk_length, self.rng,
                               self.initial_noise_std())
        if self.compiled_features:
            X, U, pull_back = self._rollout_numpy(chunks)
            if not np.isfinite(X).all():
                return self.reject_step("the rollouts diverged to non-finite states")
            Js, offsets = affine_terms(self.maps, chunks.context, cfg.n_chunks)
            z = [affine_features(X, U, J, offset, self.feature_layout) for J, offset in zip(Js, offsets)]
        else:
            states, commands = self.rollout(chunks.initial_state, cfg.chunk_length, chunks.context)
            if not torch.isfinite(states).all():
                return self.reject_step("the rollouts diverged to non-finite states")
            context = None if chunks.context is None else torch.as_tensor(chunks.context).expand(
                (cfg.chunk_length,) + chunks.context.shape)
            z = self.features(states, context, commands)  # each (T, N, D_p)
        try:
            self.train_discriminator(z)
        except np.linalg.LinAlgError:  # samples so spread (or collapsed) that no GMM fits them
            self.q_samples = None
            return self.reject_step("the samples' covariance is degenerate (the rollouts blew up or collapsed)")
        if self.compiled_features:
            return self._descend_compiled(chunks, X, U, pull_back, z, Js, offsets)
        loss = generator_loss(self.log_densities(z, self.q_data), self.log_densities(z, self.q_samples),
                              "mean", time_axis=0)
        if self.neural is not None:
            real = self.features(torch.as_tensor(chunks.state).transpose(0, 1), context,
                                 torch.as_tensor(chunks.control).transpose(0, 1))
            try:
                neural_loss = self._neural_loss(torch.cat(real, -1).transpose(0, 1), torch.cat(z, -1).transpose(0, 1))
            except FloatingPointError as exc:
                return self.reject_step(str(exc))
            loss = loss + neural_loss
        return self.descend(loss, list(self.policy.parameters()), cfg.grad_clip)

    def _neural_loss(self, real, samples):
        """One training step of D_φ on the demo chunks `real` against `samples` (N, T, D), then
        −mean log D_φ(samples), differentiable in samples (eq. 8's second factor)."""
        self.neural.train_step(real, samples)
        return -self.neural.log_d(samples).mean()

    def _rollout_numpy(self, chunks):
        """The chunks' rollouts as numpy states and commands, and pull_back(dL/dstates,
        dL/dcommands), which sets the policy's gradients from them: the compiled rollout and its
        adjoint called directly where they run this policy, else through the torch graph."""
        cfg = self.config
        rollout = self._compiled_rollout_pass()
        if rollout is not None:
            eps, eta, sigma = rollout_noise(cfg.chunk_length, cfg.n_chunks, self.dynamics.control_dim, 1.0,
                                            self.noise_rng, cfg.force_noise_std)
            context = None if chunks.context is None else np.ascontiguousarray(chunks.context, float)
            X, U = rollout.forward(np.ascontiguousarray(chunks.initial_state, float), eps.numpy(), eta.numpy(),
                                   sigma.numpy(), context)

            def pull_back(grad_states, grad_commands):
                for parameter, grad in zip(rollout.parameters, rollout.backward(grad_states, grad_commands)):
                    grad = torch.from_numpy(grad)
                    parameter.grad = grad if parameter.grad is None else parameter.grad + grad
            return X, U, pull_back
        states, commands = self.rollout(chunks.initial_state, cfg.chunk_length, chunks.context)
        return (states.detach().numpy(), commands.detach().numpy(),
                lambda grad_states, grad_commands: torch.autograd.backward(
                    (states, commands), (torch.from_numpy(grad_states), torch.from_numpy(grad_commands))))

    def _compiled_rollout_pass(self):
        """The policy's CompiledRolloutPass (None where the compiled rollout does not run it), built
        once per policy: its normalizations are views of the policy's buffers, and its weights
        are read at every forward."""
        if self._rollout_pass is None or self._rollout_pass[0] is not self.policy:
            rollout = (CompiledRolloutPass(self.policy, self.dynamics, self.config.network_precision)
                       if compiled_rollout_supports(self.policy, self.dynamics) else None)
            self._rollout_pass = (self.policy, rollout)
        return self._rollout_pass[1]

    def _descend_compiled(self, chunks, X, U, pull_back, z, Js, offsets) -> float:
        """The rest of step() with the discriminator's side outside autograd: the mixtures'
        log-densities with their gradients (one compiled pass per space and mixture, the points'
        monomials shared), the loss's closed form, the features' adjoint; then pull_back from
        dloss/d(states, commands) into the policy. The same loss and gradient as the torch graph
        of the other branch, to rounding."""
        T, N = X.shape[:2]
        log_data, log_samples, gradients = np.zeros((T, N)), np.zeros((T, N)), []
        for zp, data_model, samples_model in zip(z, self.q_data, self.q_samples):
            points = zp.reshape(1, T * N, zp.shape[-1])
            monomials = point_monomials(points)
            a, grad_a = data_model.log_prob_and_gradient(points, monomials)
            b, grad_b = samples_model.log_prob_and_gradient(points, monomials)
            log_data += a.reshape(T, N)
            log_samples += b.reshape(T, N)
            gradients.append((grad_a.reshape(zp.shape), grad_b.reshape(zp.shape)))
        loss, w_data, w_samples = generator_loss_and_step_weights(log_data, log_samples, "mean", time_axis=0)
        grad_z = [w_data[..., None] * grad_a + w_samples[..., None] * grad_b for grad_a, grad_b in gradients]
        if self.neural is not None:
            demo_states, demo_commands = chunks.state.transpose(1, 0, 2), chunks.control.transpose(1, 0, 2)
            real = np.concatenate([affine_features(demo_states, demo_commands, J, offset, self.feature_layout)
                                   for J, offset in zip(Js, offsets)], -1)
            leaves = [torch.from_numpy(zp).requires_grad_() for zp in z]
            try:
                neural_loss = self._neural_loss(torch.from_numpy(real).transpose(0, 1),
                                                torch.cat(leaves, -1).transpose(0, 1))
            except FloatingPointError as exc:
                return self.reject_step(str(exc))
            loss += float(neural_loss.detach())
            grad_z = [g + leaf_grad.numpy() for g, leaf_grad in zip(grad_z, torch.autograd.grad(neural_loss, leaves))]
        grad_states, grad_commands = np.zeros(X.shape), np.zeros(U.shape)
        for g, J in zip(grad_z, Js):
            add_affine_features_adjoint(g, J, self.feature_layout, grad_states, grad_commands)
        return self.descend(loss, list(self.policy.parameters()), self.config.grad_clip,
                            backward=lambda: pull_back(grad_states, grad_commands))
