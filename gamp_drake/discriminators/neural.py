"""The learned classifier D(τ) that multiplies the close-to-optimal discriminator (paper, §2.2,
eq. 8): D = D_q · D_φ, so the generator loss gains −log D_φ(τ). The factorized Gaussians of D_q
drop the dependence between steps; a temporal convolution over whole trajectories (or chunks) of
features sees it. It is fed the dynamics parameters θ_f with the samples (§3): the data side gets
the same θ_f draws in the same proportions, so θ_f alone tells nothing apart."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

#: The classifier runs in float32 (its convolutions are ~10× faster there than in float64); the
#: features are cast on the way in and the gradient flows back to the float64 rollouts.
DTYPE = torch.float32


@dataclass
class NeuralDiscriminatorConfig:
    """Settings of the learned classifier and of its schedule (the paper's: D_q alone first, then
    D_q · D_φ with a smaller policy learning rate)."""

    channels: int = 16                 # width of the two temporal convolutions
    kernel: int = 5                    # their kernel (steps), stride 2
    hidden: int = 32                   # the head's hidden layer
    learning_rate: float = 1e-3        # Adam on the classifier
    steps_per_iteration: int = 2       # classifier steps per policy step
    use_parameters: bool = True        # feed θ_f (§3)
    start_fraction: float = 0.6        # the share of the budget trained with D_q alone
    policy_lr_scale: float = 0.3       # the policy's learning rate once D_φ joins
    seed: int = 0

    def __post_init__(self):
        for name in ("channels", "kernel", "hidden", "steps_per_iteration"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an integer ≥ 1, got {value!r}")
        for name in ("learning_rate", "policy_lr_scale"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {getattr(self, name)}")
        if not 0.0 <= self.start_fraction < 1.0:
            raise ValueError(f"start_fraction: expected 0 ≤ start_fraction < 1, got {self.start_fraction}")

    def to_dict(self) -> dict:
        return asdict(self)


class TrajectoryClassifier(nn.Module):
    """logit f_φ(τ, θ_f): two strided temporal convolutions (tanh) over the features (N, T, D),
    their mean over time, θ_f appended, a tanh layer and a linear output."""

    def __init__(self, feature_dim: int, parameter_dim: int, config: NeuralDiscriminatorConfig):
        super().__init__()
        c, k = config.channels, config.kernel
        self.convolutions = nn.Sequential(
            nn.Conv1d(feature_dim, c, k, stride=2, padding=k // 2, dtype=DTYPE), nn.Tanh(),
            nn.Conv1d(c, c, k, stride=2, padding=k // 2, dtype=DTYPE), nn.Tanh())
        self.head = nn.Sequential(nn.Linear(c + parameter_dim, config.hidden, dtype=DTYPE), nn.Tanh(),
                                  nn.Linear(config.hidden, 1, dtype=DTYPE))
        self.parameter_dim = parameter_dim

    def forward(self, z, theta=None):
        h = self.convolutions(z.transpose(1, 2)).mean(-1)
        if self.parameter_dim:
            h = torch.cat([h, theta], -1)
        return self.head(h).squeeze(-1)


class NeuralDiscriminator:
    """D_φ with its optimizer and a fixed feature normalization (the data's per-feature mean and
    std). train_step fits it to tell data (label 1) from samples (0); log_d(z, θ) = log D_φ,
    differentiable in z (the generator's term)."""

    def __init__(self, data_features, parameter_dim: int, config: NeuralDiscriminatorConfig | None = None):
        self.config = config or NeuralDiscriminatorConfig()
        z = torch.as_tensor(np.asarray(data_features), dtype=torch.float64)
        flat = z.reshape(-1, z.shape[-1])
        self.mean, self.scale = flat.mean(0), flat.std(0).clamp_min(1e-9)
        dim = parameter_dim if self.config.use_parameters else 0
        with torch.random.fork_rng():  # seeded weights, the caller's random stream untouched
            torch.manual_seed(self.config.seed)
            self.network = TrajectoryClassifier(z.shape[-1], dim, self.config)
        # fused: one pass per tensor, the same values to rounding
        self.optimizer = torch.optim.Adam(self.network.parameters(), lr=self.config.learning_rate, fused=True)
        self.history: list[float] = []

    def _logits(self, z, theta):
        z = ((torch.as_tensor(z, dtype=torch.float64) - self.mean) / self.scale).to(DTYPE)
        if self.network.parameter_dim:
            theta = torch.as_tensor(theta, dtype=torch.float64).reshape(len(z), -1).to(DTYPE)
        return self.network(z, theta if self.network.parameter_dim else None).to(torch.float64)

    def train_step(self, data, samples, theta_data=None, theta_samples=None) -> float:
        """steps_per_iteration Adam steps on the balanced cross-entropy; data (B, T, D), samples
        (N, T, D) (detached here). Returns the last loss."""
        data, samples = torch.as_tensor(data).detach(), torch.as_tensor(samples).detach()
        softplus = nn.functional.softplus
        for _ in range(self.config.steps_per_iteration):
            self.optimizer.zero_grad()
            loss = softplus(-self._logits(data, theta_data)).mean() + softplus(self._logits(samples, theta_samples)).mean()
            if not torch.isfinite(loss):
                raise FloatingPointError("neural discriminator: non-finite loss")
            loss.backward()
            self.optimizer.step()
        self.history.append(float(loss.detach()))
        return self.history[-1]

    def log_d(self, z, theta=None):
        """log D_φ(z) per trajectory (N,), differentiable in z."""
        return -nn.functional.softplus(-self._logits(z, theta))


def parameter_features(params) -> np.ndarray:
    """θ_f of DynamicsParameters as classifier inputs: (force noise std, initial-position noise
    std) per set, the force noise averaged over axes."""
    rows = []
    for p in params:
        rows.append([float(np.mean(np.atleast_1d(p.force_noise_std))), float(p.init_position_noise_std)])
    return np.asarray(rows, float)
