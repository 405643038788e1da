"""The time-dependent feedback Gaussian policy of the paper's eq. (15)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..dynamics.double_integrator import PositionVelocityDimensions
from .basis import NormalizedGaussianBasis, phase_of_steps


#: The largest trajectory latent accepted (its factor has n_basis · d · n_latent weights).
MAX_LATENT = 64


def check_latent_size(value, name: str = "n_latent") -> int:
    """A trajectory latent's size: an integer in [0, MAX_LATENT]."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= MAX_LATENT:
        raise ValueError(f"{name}: expected an integer in [0, {MAX_LATENT}], got {value!r}")
    return int(value)


#: How a trajectory latent starts: zero (eq. 15) or the demos' leading variations (initialize_latent).
LATENT_INITS = ("demos", "zero")


def check_latent_init(value, n_latent: int) -> str:
    """A latent's start: one of LATENT_INITS; "demos" needs a latent (n_latent > 0)."""
    if value not in LATENT_INITS:
        raise ValueError(f"latent_init: expected one of {LATENT_INITS}, got {value!r}")
    if value == "demos" and not n_latent:
        raise ValueError(f"latent_init: 'demos' starts a trajectory latent (an eq.-15 policy with n_latent > 0); "
                         f"got n_latent={n_latent!r}")
    return value


def latent_size(policy) -> int:
    """The trajectory latent's size of a policy, a FrozenPolicy or a snapshot (0: none)."""
    return int(getattr(policy, "latent_dim", getattr(policy, "n_latent", 0)))


class TimeFeedbackPolicy(PositionVelocityDimensions, nn.Module):
    """π(u | ξ, t) = N(u; −K_p(t) x − K_v(t) ẋ + d(t), Σ(t)) for state ξ = [x, ẋ] (eq. 15).

    Parametrization (all terms linear in normalized Gaussian basis functions of the phase
    s = t / duration, duration being the time of the last step (phase 1)):
      K_p(t) = diag(kp_max · sigmoid(Φ(s) W_kp)), K_v(t) = diag(kv_max · sigmoid(Φ(s) W_kv)):
        diagonal, positive, and bounded so that the discrete closed loop stays stable at dt;
      d(t) = K_p(t) x*(t) + K_v(t) v*(t) + f(t), with x*, v*, f = Φ(s) W: a target state and a
        feed-forward force, so that changing a gain does not move the mean motion;
      Σ(t) = S(t) S(t)ᵀ with S lower triangular: diagonal exp(Φ(s) W_logstd), strictly lower
        entries Φ(s) W_offdiag (full_noise=True; zero and fixed otherwise). A full Σ lets the noise
        act along the path, the way timing variations of the demonstrations do.

    With n_latent > 0 the command also gets P(t) w, w ~ N(0, I) drawn once per trajectory and
    P(t) = Φ(s) W_latent (d × n_latent): a force correlated over the whole movement. White noise
    redrawn every step through a stable loop cannot produce the demonstrations' whole-trajectory
    variations (their position-velocity covariance at each step); the latent can. W_latent starts
    at zero, so the policy starts as eq. 15 (or at the demos' leading whole-trajectory variations:
    initialize_latent). The noise input is then [ε_t; w] (d + n_latent) and
    linear_gaussian's S is [S(t) | P(t)] (d × (d + n_latent)).
    """

    def __init__(self, dim: int, duration: float, n_basis: int = 30, kp_max: float = 1000.0,
                 kv_max: float = 100.0, width_factor: float = 1.0, full_noise: bool = True,
                 n_latent: int = 0):
        super().__init__()
        self.dim, self.duration = int(dim), float(duration)
        self.n_latent = check_latent_size(n_latent)
        self.kp_max, self.kv_max = float(kp_max), float(kv_max)
        self.basis = NormalizedGaussianBasis(n_basis, width_factor)
        # One tensor for the six weight sets (one matmul per evaluation), rows named by TERMS.
        self.weights = nn.Parameter(torch.zeros(len(self.TERMS), n_basis, dim, dtype=torch.float64))
        self.full_noise = bool(full_noise)
        self._lower = torch.tril_indices(dim, dim, offset=-1)
        if self.full_noise:
            self.noise_offdiag = nn.Parameter(torch.zeros(n_basis, self._lower.shape[1], dtype=torch.float64))
        if self.n_latent:
            self.latent_weights = nn.Parameter(torch.zeros(n_basis, dim * self.n_latent, dtype=torch.float64))

    TERMS = ("kp", "kv", "target_pos", "target_vel", "feedforward", "log_std")

    @classmethod
    def from_demonstrations(cls, demos, n_basis: int = 30, kp_init: float = 100.0,
                            kv_init: float | None = None, std_init: float | None = None,
                            latent_init: str = "zero", **kwargs) -> "TimeFeedbackPolicy":
        """Initialize from demonstrations: x*, v*, f fit (least squares on the basis) the mean
        demonstrated position, velocity and control, so that the mean command reproduces the mean
        demo; moderate constant gains (kv defaults to critical damping 2√kp at unit mass); Σ from
        the demos' control spread (std_init overrides). latent_init: "zero" starts a trajectory
        latent at eq. 15, "demos" at the demos' leading variations (initialize_latent)."""
        check_latent_init(latent_init, kwargs.get("n_latent", 0))
        dim = demos.state_dim // 2
        policy = cls(dim, demos.time_span, n_basis=n_basis, **kwargs)
        phase = phase_of_steps(demos.n_steps)
        mean_pos = demos.positions.mean(0)
        mean_vel = demos.velocities.mean(0)
        mean_u = demos.control.mean(0)
        kv_init = 2.0 * np.sqrt(kp_init) if kv_init is None else kv_init
        if std_init is None:
            std_init = float(demos.control.std(0).mean())
        with torch.no_grad():
            for term, target in (("target_pos", mean_pos), ("target_vel", mean_vel),
                                 ("feedforward", mean_u)):
                policy.weight(term).copy_(torch.as_tensor(policy.basis.fit(phase, target)))
            policy.weight("kp").fill_(_logit(kp_init / policy.kp_max))
            policy.weight("kv").fill_(_logit(kv_init / policy.kv_max))
            policy.weight("log_std").fill_(np.log(std_init))
        if latent_init == "demos":
            policy.initialize_latent(demos)
        return policy

    def initialize_latent(self, demos) -> np.ndarray:
        """Set P(t) to the demos' leading whole-trajectory variations under the current gains:
        demo i's deviation from the mean motion is held by the force δf_i(t) = δu_i(t) + K_p(t)
        δx_i(t) + K_v(t) δẋ_i(t); the principal components of the δf_i over the demos, each scaled
        to its std, fitted on the basis, are P's columns, so that w ~ N(0, I) draws forces with
        the demos' leading covariance. Returns the stds of all components, largest first."""
        if not self.n_latent:
            raise ValueError("n_latent: this policy has no trajectory latent to initialize")
        if demos.state_dim != 2 * self.dim or demos.control_dim != self.dim:
            raise ValueError(f"demos: expected states of width {2 * self.dim} and controls of width {self.dim}, "
                             f"got {demos.state_dim} and {demos.control_dim}")
        phase = self.step_phase(demos.n_steps)
        with torch.no_grad():
            kp, kv, *_ = (x.numpy() for x in self.terms(phase))
        deviation = lambda a: a - a.mean(0)
        forces = (deviation(demos.control) + kp * deviation(demos.positions)
                  + kv * deviation(demos.velocities))  # (n, T, d)
        n, T, d = forces.shape
        _, stds, components = np.linalg.svd(forces.reshape(n, T * d), full_matrices=False)
        stds = stds / np.sqrt(n)
        W = np.zeros((self.basis.n_basis, d, self.n_latent))
        for j in range(min(self.n_latent, len(stds))):
            W[:, :, j] = self.basis.fit(phase, stds[j] * components[j].reshape(T, d))
        with torch.no_grad():
            self.latent_weights.copy_(torch.as_tensor(W.reshape(self.basis.n_basis, d * self.n_latent)))
        return stds

    def weight(self, term: str) -> torch.Tensor:
        """The (n_basis, d) weights of one term (a view into `weights`)."""
        return self.weights[self.TERMS.index(term)]

    def phase(self, times) -> np.ndarray:
        return np.clip(np.asarray(times, float) / self.duration, 0.0, 1.0)

    def step_phase(self, n_steps: int) -> np.ndarray:
        return phase_of_steps(n_steps)

    def basis_matrix(self, phase) -> torch.Tensor:
        """Φ (len(phase), n_basis); evaluate once and pass it for repeated calls at fixed phases."""
        return self.basis.torch(phase)

    def terms(self, phase=None, basis=None):
        """Per-phase terms as torch tensors: kp, kv, x*, v*, f, std, each (len(phase), d).
        Give the phases, or their precomputed basis matrix."""
        if basis is None:
            basis = self.basis_matrix(phase)
        values = basis @ self.weights  # (6, T, d)
        kp = self.kp_max * torch.sigmoid(values[0])
        kv = self.kv_max * torch.sigmoid(values[1])
        return kp, kv, values[2], values[3], values[4], torch.exp(values[5])

    def latent_factor(self, basis) -> torch.Tensor:
        """P (T, d, n_latent): the trajectory latent's force at each phase."""
        return (basis @ self.latent_weights).reshape(basis.shape[0], self.dim, self.n_latent)

    def noise_factor(self, std, basis):
        """S (T, d, d): lower-triangular factor of Σ(t)."""
        S = torch.diag_embed(std)
        if self.full_noise and self.dim > 1:
            lower = torch.zeros_like(S)
            lower[:, self._lower[0], self._lower[1]] = basis @ self.noise_offdiag
            S = S + lower
        return S

    def linear_gaussian(self, phase=None, basis=None):
        """The policy as u = −K ξ + k + S ε: K (T, d, 2d), k (T, d), S (T, d, d + n_latent)
        (with a latent, ε = [ε_t; w] and S = [S(t) | P(t)])."""
        if basis is None:
            basis = self.basis_matrix(phase)
        kp, kv, xs, vs, ff, std = self.terms(basis=basis)
        K = torch.cat([torch.diag_embed(kp), torch.diag_embed(kv)], dim=-1)
        k = kp * xs + kv * vs + ff
        S = self.noise_factor(std, basis)
        if self.n_latent:
            S = torch.cat([S, self.latent_factor(basis)], dim=-1)
        return K, k, S

    def mean(self, state, phase):
        """Mean command for states (..., T, 2d) at the T phases."""
        K, k, _ = self.linear_gaussian(phase)
        return k - torch.einsum("tij,...tj->...ti", K, torch.as_tensor(state, dtype=k.dtype))

    def log_prob(self, state, control, phase):
        """log π(u_t | ξ_t, t) for (..., T, ·) arrays → (..., T), at the latent's mean w = 0 (given
        the state history w is not independent of the step, so it has no per-step density:
        behaviour cloning fits the per-step terms and leaves the latent at zero)."""
        from ..gaussian import cholesky_log_prob
        K, k, S = self.linear_gaussian(phase)
        state = torch.as_tensor(state, dtype=k.dtype)
        mean = k - torch.einsum("tij,...tj->...ti", K, state)
        return cholesky_log_prob(torch.as_tensor(control, dtype=k.dtype), mean, S[..., :self.dim])

    def snapshot(self, period: float, duration: float | None = None):
        """Numpy table of (K, k, S) at the update times j · period (Drake systems)."""
        from .linear_gaussian import LinearGaussianSnapshot
        duration = self.duration if duration is None else float(duration)
        with torch.no_grad():
            K, k, S = self.linear_gaussian(self.phase(LinearGaussianSnapshot.update_times(period, duration)))
        return LinearGaussianSnapshot(K.numpy(), k.numpy(), S.numpy(), period)

    def config(self) -> dict:
        config = {"kind": "TimeFeedbackPolicy", "dim": self.dim, "duration": self.duration,
                  "n_basis": self.basis.n_basis, "kp_max": self.kp_max, "kv_max": self.kv_max,
                  "width_factor": self.basis.width_factor, "full_noise": self.full_noise}
        if self.n_latent:  # absent otherwise: such a file stays readable by versions without latents
            config["n_latent"] = self.n_latent
        return config

    @classmethod
    def from_config(cls, config: dict) -> "TimeFeedbackPolicy":
        config = dict(config)
        config.pop("kind", None)
        return cls(**config)

    def gains_summary(self, n_steps: int) -> dict:
        with torch.no_grad():
            basis = self.basis_matrix(self.step_phase(n_steps))
            kp, kv, *_ , std = self.terms(basis=basis)
            summary = {"kp_mean": float(kp.mean()), "kv_mean": float(kv.mean()), "std_mean": float(std.mean())}
            if self.n_latent:  # the latent force's std per axis, averaged over steps and axes
                summary["latent_std_mean"] = float(self.latent_factor(basis).square().sum(-1).sqrt().mean())
        return summary


def _logit(p: float) -> float:
    p = float(np.clip(p, 1e-6, 1 - 1e-6))
    return float(np.log(p / (1 - p)))
