"""MLP Gaussian policy: a state-dependent mean and full covariance (paper, section 2.1.1)."""

from __future__ import annotations

import numba
import numpy as np
import torch
from torch import nn


class MLPGaussianPolicy(nn.Module):
    """π(u | ξ, c) = N(μ(x), Σ(x)) with x = [ξ, c] (c: optional context, e.g. an object's
    position and vectorized rotation for "MLP adaptation").

    An MLP with `hidden` tanh layers (default 2 × 150) outputs the mean (d_u) and a symmetric
    matrix A (d_u(d_u+1)/2 entries); the covariance is Σ = expm(A) (covariance="expm", the
    paper's choice: symmetric positive definite for any A) or S Sᵀ with S lower triangular with
    exp'd diagonal (covariance="cholesky").
    """

    def __init__(self, state_dim: int, control_dim: int, context_dim: int = 0,
                 hidden=(150, 150), covariance: str = "expm", init_log_std: float = 0.0):
        super().__init__()
        if covariance not in ("expm", "cholesky"):
            raise ValueError(f"covariance: expected 'expm' or 'cholesky', got {covariance!r}")
        self.state_dim, self.control_dim, self.context_dim = state_dim, control_dim, context_dim
        self.covariance = covariance
        self.hidden = tuple(hidden)
        layers, width = [], state_dim + context_dim
        for h in self.hidden:
            layers += [nn.Linear(width, h, dtype=torch.float64), nn.Tanh()]
            width = h
        self.body = nn.Sequential(*layers)
        self._tril = torch.tril_indices(control_dim, control_dim)
        rows, cols = self._tril
        self._diagonal_entries = rows == cols
        self._lower_scatter = torch.zeros(rows.shape[0], control_dim * control_dim, dtype=torch.float64)
        self._lower_scatter[torch.arange(rows.shape[0]), rows * control_dim + cols] = 1.0
        self._symmetric_scatter = self._lower_scatter.clone()
        self._symmetric_scatter[torch.arange(rows.shape[0]), cols * control_dim + rows] = 1.0
        self.head = nn.Linear(width, control_dim + self._tril.shape[1], dtype=torch.float64)
        with torch.no_grad():
            self.head.weight.mul_(0.01)
            self.head.bias.zero_()
            diag = self._tril[0] == self._tril[1]
            # expm(2 log σ I) = σ² I and exp(log σ) on the Cholesky diagonal: both give std σ.
            self.head.bias[control_dim:][diag] = (2.0 if covariance == "expm" else 1.0) * init_log_std
        # Fixed affine normalization of inputs and outputs (identity until set_normalization):
        # the network sees (x − input_mean) / input_scale; mean and covariance factor are
        # scaled by output_scale, so unit-scale network outputs span the commands' range.
        self.register_buffer("input_mean", torch.zeros(state_dim + context_dim, dtype=torch.float64))
        self.register_buffer("input_scale", torch.ones(state_dim + context_dim, dtype=torch.float64))
        self.register_buffer("output_scale", torch.ones(control_dim, dtype=torch.float64))

    def set_normalization(self, inputs, outputs, floor: float = 1e-6) -> "MLPGaussianPolicy":
        """Standardize by data: inputs (..., state_dim + context_dim) ([ξ, c] as the policy sees
        them), outputs (..., d_u) (the commands). Scales are standard deviations (≥ floor)."""
        x = torch.as_tensor(inputs, dtype=torch.float64).reshape(-1, self.input_mean.shape[0])
        u = torch.as_tensor(outputs, dtype=torch.float64).reshape(-1, self.control_dim)
        with torch.no_grad():
            self.input_mean.copy_(x.mean(0))
            self.input_scale.copy_(x.std(0).clamp_min(floor))
            self.output_scale.copy_(u.std(0).clamp_min(floor))
        return self

    def normalize_to_demonstrations(self, demos) -> "MLPGaussianPolicy":
        """set_normalization from the demos' [ξ_t, c] and u_t."""
        x = demos.state
        if self.context_dim:
            if demos.context is None:
                raise ValueError("demos.context: this policy takes a context; the demos have none")
            x = np.concatenate([x, demos.step_context()], -1)
        return self.set_normalization(x, demos.control)

    def _outputs(self, state, context):
        x = torch.as_tensor(state, dtype=torch.float64)
        if self.context_dim:
            x = torch.cat([x, torch.as_tensor(context, dtype=torch.float64).expand(x.shape[:-1] + (self.context_dim,))], -1)
        out = self.head(self.body((x - self.input_mean) / self.input_scale))
        du = self.control_dim
        return self.output_scale * out[..., :du], out[..., du:], out.shape[:-1] + (du, du)

    def forward(self, state, context=None):
        """Mean (..., d_u) and lower-triangular factor S (..., d_u, d_u) of Σ = S Sᵀ."""
        mean, entries, shape = self._outputs(state, context)
        if self.covariance == "expm":
            if self.control_dim == 2:
                chol = _expm_cholesky_2x2(entries[..., 0], entries[..., 1], entries[..., 2])
            else:
                A = self._scatter(entries, self._symmetric_scatter, symmetric=True).reshape(shape)
                chol = torch.linalg.cholesky(torch.linalg.matrix_exp(A))
        else:
            entries = torch.where(self._diagonal_entries, torch.exp(entries), entries)
            chol = self._scatter(entries, self._lower_scatter, symmetric=False).reshape(shape)
        # diag(s) S is the Cholesky factor of diag(s) Σ diag(s).
        return mean, self.output_scale.unsqueeze(-1) * chol

    def precision_factor(self, state, context=None):
        """Mean and a square root R of the precision (Rᵀ R = Σ⁻¹), what a product of experts
        needs. With Σ = D expm(A) D (D = diag(output_scale)), R = expm(−A/2) D⁻¹: a matrix
        exponential and no factorization or triangular solve."""
        if self.covariance != "expm":
            mean, S = self(state, context)
            eye = torch.eye(self.control_dim, dtype=torch.float64).expand(S.shape)
            return mean, torch.linalg.solve_triangular(S, eye, upper=False)
        mean, entries, shape = self._outputs(state, context)
        if self.control_dim == 2:
            p11, p12, p22 = _symmetric_expm_2x2(-0.5 * entries[..., 0], -0.5 * entries[..., 1],
                                                -0.5 * entries[..., 2])
            root = torch.stack([p11, p12, p12, p22], -1).reshape(shape)
        else:
            A = self._scatter(entries, self._symmetric_scatter, symmetric=True).reshape(shape)
            root = torch.linalg.matrix_exp(-0.5 * A)
        return mean, root / self.output_scale

    def _scatter(self, entries, scatter, symmetric: bool):
        """Lower-triangle entries (..., m) → flattened (..., d²) matrix. Small d: one product
        with a fixed 0/1 matrix (fewest ops); larger d: indexing (the product costs O(d⁴))."""
        du = self.control_dim
        if du <= 4:
            return entries @ scatter
        rows, cols = self._tril
        flat = entries.new_zeros(entries.shape[:-1] + (du * du,))
        flat = flat.index_copy(-1, rows * du + cols, entries)
        if symmetric:
            off = rows != cols
            flat = flat.index_copy(-1, (cols * du + rows)[off], entries[..., off])
        return flat

    def log_prob(self, state, control, context=None):
        from ..gaussian import cholesky_log_prob
        mean, S = self(state, context)
        return cholesky_log_prob(torch.as_tensor(control, dtype=torch.float64), mean, S)

    def sample(self, state, noise, context=None):
        mean, S = self(state, context)
        return mean + (S @ torch.as_tensor(noise, dtype=torch.float64).unsqueeze(-1)).squeeze(-1)

    def snapshot(self, period: float | None = None, duration: float | None = None) -> "MLPSnapshot":
        """Numpy copy for Drake systems (time-independent: period and duration are unused)."""
        return MLPSnapshot(self)

    def config(self) -> dict:
        return {"kind": "MLPGaussianPolicy", "state_dim": self.state_dim, "control_dim": self.control_dim,
                "context_dim": self.context_dim, "hidden": list(self.hidden), "covariance": self.covariance}

    @classmethod
    def from_config(cls, config: dict) -> "MLPGaussianPolicy":
        args = dict(config)
        args.pop("kind", None)
        args["hidden"] = tuple(args["hidden"])
        return cls(**args)


def _symmetric_expm_2x2(a, b, c):
    """expm([[a, b], [b, c]]) entries (11, 12, 22) in closed form: with m = (a + c)/2,
    δ = (a − c)/2, r = √(δ² + b²): e^m [cosh r I + (sinh r / r)(A − m I)]. Elementwise, so it
    costs a fraction of torch.linalg.matrix_exp on batches of 2 × 2 matrices; r is kept > 0 (the
    ratio is smooth there and r's gradient bounded)."""
    m, delta = 0.5 * (a + c), 0.5 * (a - c)
    r = torch.sqrt(delta * delta + b * b + 1e-30)
    em, ratio = torch.exp(m), torch.sinh(r) / r
    ch = torch.cosh(r)
    return em * (ch + ratio * delta), em * ratio * b, em * (ch - ratio * delta)


def _expm_cholesky_2x2(a, b, c):
    """Cholesky factor of expm([[a, b], [b, c]]): l11 = √s11, l21 = s12 / l11 and, since
    det expm(A) = e^{a + c}, l22 = e^{(a + c)/2} / l11 (no cancellation)."""
    s11, s12, _ = _symmetric_expm_2x2(a, b, c)
    l11 = torch.sqrt(s11)
    zero = torch.zeros_like(l11)
    return torch.stack([l11, zero, s12 / l11, torch.exp(0.5 * (a + c)) / l11], -1).reshape(a.shape + (2, 2))


@numba.njit(cache=True)
def _mlp_gaussian(weights, biases, x, du, rows, cols, expm, input_mean, input_scale, output_scale):
    """Mean μ(x) and Cholesky factor S(x) of Σ for the snapshot's tanh MLP (Σ = expm(A) by the
    eigendecomposition of the symmetric A, or the log-Cholesky factor), as in the torch policy."""
    h = (x - input_mean) / input_scale
    for i in range(len(weights) - 1):
        h = np.tanh(weights[i] @ h + biases[i])
    out = weights[-1] @ h + biases[-1]
    M = np.zeros((du, du))
    for i in range(rows.shape[0]):
        M[rows[i], cols[i]] = out[du + i]
    if expm:
        A = M + M.T - np.diag(np.diag(M))
        vals, vecs = np.linalg.eigh(A)
        S = np.linalg.cholesky((vecs * np.exp(vals)) @ vecs.T)
    else:
        S = M - np.diag(np.diag(M)) + np.diag(np.exp(np.diag(M)))
    return output_scale * out[:du], output_scale.reshape(-1, 1) * S


@numba.njit(cache=True)
def _mlp_sample(weights, biases, x, noise, rows, cols, expm, input_mean, input_scale, output_scale):
    """u = μ(x) + S(x) ε."""
    mean, S = _mlp_gaussian(weights, biases, x, noise.shape[0], rows, cols, expm, input_mean,
                            input_scale, output_scale)
    return mean + S @ noise


class MLPSnapshot:
    """Numpy copy of an MLPGaussianPolicy for per-step evaluation inside Drake systems (a torch
    call costs ~100 µs there), evaluated by one compiled function."""

    def __init__(self, policy: MLPGaussianPolicy):
        linears = [m for m in policy.body if isinstance(m, nn.Linear)] + [policy.head]
        # Homogeneous tuples unbox faster than typed lists at each call.
        self.weights = tuple(np.ascontiguousarray(m.weight.detach().numpy()) for m in linears)
        self.biases = tuple(np.ascontiguousarray(m.bias.detach().numpy()) for m in linears)
        self.control_dim, self.covariance = policy.control_dim, policy.covariance
        self.context_dim = policy.context_dim
        self.rows, self.cols = (np.ascontiguousarray(i.numpy()) for i in policy._tril)
        self.state_dim = policy.state_dim
        self._expm = policy.covariance == "expm"
        self.input_mean, self.input_scale, self.output_scale = (
            b.detach().numpy().copy() for b in (policy.input_mean, policy.input_scale, policy.output_scale))

    def gaussian(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Mean and Cholesky factor of Σ at the network input x ([ξ, c])."""
        return _mlp_gaussian(self.weights, self.biases, np.asarray(x, float), self.control_dim, self.rows,
                             self.cols, self._expm, self.input_mean, self.input_scale, self.output_scale)

    def __call__(self, time, state, noise, context=None) -> np.ndarray:
        x = np.asarray(state, float)
        if self.context_dim:
            x = np.concatenate([x, np.asarray(context, float)])
        return _mlp_sample(self.weights, self.biases, x, np.asarray(noise, float), self.rows,
                           self.cols, self._expm, self.input_mean, self.input_scale, self.output_scale)
