"""Factorized Gaussian per time step over [ξ_t, u_t]: the close-to-optimal discriminator's model
(paper eq. 5), for q_data (fit once on the demos) and q_samples (refit with memory)."""

from __future__ import annotations

import numba
import numpy as np
import torch

from ..gaussian import LOG_2PI


# Kernels take samples in the (time, coordinate, group, sample) layout: the innermost loops
# run over independent samples and vectorize.

@numba.njit(cache=True)
def _log_prob_kernel(z, mean, precision, const, lo, hi, out, y):
    """out[t,g,m] = const − ½ (z − μ)ᵀ P (z − μ) and y = P (z − μ) for z (T, D, G, M); the model
    (T, G_model, ·) has G_model = G, or 1 to broadcast over the groups. P is block-diagonal:
    row d is nonzero in the columns lo[d] … hi[d] − 1 only (its block)."""
    T, D, G, M = z.shape
    diff = np.empty((D, M))
    quad = np.empty(M)
    for t in range(T):
        for g in range(G):
            gm = g if mean.shape[1] > 1 else 0
            for d in range(D):
                mu = mean[t, gm, d]
                for m in range(M):
                    diff[d, m] = z[t, d, g, m] - mu
            quad[:] = 0.0
            for d in range(D):
                for m in range(M):
                    y[t, d, g, m] = 0.0
                for e in range(lo[d], hi[d]):
                    c = precision[t, gm, d, e]
                    for m in range(M):
                        y[t, d, g, m] += c * diff[e, m]
                for m in range(M):
                    quad[m] += y[t, d, g, m] * diff[d, m]
            for m in range(M):
                out[t, g, m] = const[t, gm] - 0.5 * quad[m]


@numba.njit(cache=True, fastmath=True)
def _moments_kernel(z, lo, mean, cov):
    """Mean (T, G, D) and biased covariance (T, G, D, D) over the sample axis of z (T, D, G, M),
    the covariance within each block only (row d: columns lo[d] … d and their mirror; cov comes
    zeroed)."""
    T, D, G, M = z.shape
    for t in range(T):
        for g in range(G):
            for d in range(D):
                acc = 0.0
                for m in range(M):
                    acc += z[t, d, g, m]
                mean[t, g, d] = acc / M
            for d in range(D):
                for e in range(lo[d], d + 1):
                    acc = 0.0
                    md, me = mean[t, g, d], mean[t, g, e]
                    for m in range(M):
                        acc += (z[t, d, g, m] - md) * (z[t, e, g, m] - me)
                    cov[t, g, d, e] = acc / M
                    cov[t, g, e, d] = acc / M


@numba.njit(cache=True)
def _precision_kernel(cov, precision, half_logdet):
    """For each (D, D) block of cov (B, D, D): Cholesky Σ = L Lᵀ, then P = L⁻ᵀ L⁻¹ and
    ½ log|Σ| = Σ log L_ii. Blocks are processed together (batch innermost) so the scalar
    recurrences vectorize across blocks. Returns False if a block is not positive definite."""
    nb, D, _ = cov.shape
    L = np.zeros((D, D, nb))
    Linv = np.zeros((D, D, nb))
    for i in range(D):
        for j in range(i + 1):
            for b in range(nb):
                acc = cov[b, i, j]
                for k in range(j):
                    acc -= L[i, k, b] * L[j, k, b]
                if i == j:
                    if not acc > 0.0:
                        return False
                    L[i, i, b] = np.sqrt(acc)
                else:
                    L[i, j, b] = acc / L[j, j, b]
    for b in range(nb):
        half_logdet[b] = 0.0
    for i in range(D):
        for b in range(nb):
            half_logdet[b] += np.log(L[i, i, b])
            Linv[i, i, b] = 1.0 / L[i, i, b]
        for j in range(i):
            for b in range(nb):
                acc = 0.0
                for k in range(j, i):
                    acc -= L[i, k, b] * Linv[k, j, b]
                Linv[i, j, b] = acc / L[i, i, b]
    for i in range(D):
        for j in range(i + 1):
            for b in range(nb):
                acc = 0.0
                for k in range(i, D):
                    acc += Linv[k, i, b] * Linv[k, j, b]
                precision[b, i, j] = acc
                precision[b, j, i] = acc
    return True


class _StepLogProb(torch.autograd.Function):
    """log N(z; μ_t,g, P_t,g⁻¹) for z (T, D, G, M) → (T, G, M); differentiable in z only (the
    model is a fitted constant). Backward is the closed form ∂/∂z = −P (z − μ)."""

    @staticmethod
    def forward(ctx, z, model):
        z_np = np.ascontiguousarray(z.detach().numpy(), dtype=np.float64)
        T, D, G, M = z_np.shape
        out = np.empty((T, G, M))
        y = np.empty_like(z_np)
        _log_prob_kernel(z_np, model._mean, model._precision, model._const, *model._spans, out, y)
        ctx.y = y
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad):
        return -grad.unsqueeze(1) * torch.from_numpy(ctx.y), None


@numba.njit(cache=True)
def _weighted_score_kernel(scale, w1, y1, w2, y2, grad):
    """grad = −scale (w1 y1 + w2 y2) with scores y = P (z − μ) (T, D, G, M), weights (T, G, M)."""
    T, D, G, M = y1.shape
    for t in range(T):
        for d in range(D):
            for g in range(G):
                for m in range(M):
                    grad[t, d, g, m] = -scale * (w1[t, g, m] * y1[t, d, g, m] + w2[t, g, m] * y2[t, d, g, m])


class _FusedGeneratorLoss(torch.autograd.Function):
    """generator_loss(q_data.log_prob_steps(z), q_samples.log_prob_steps(z)) in one Function:
    the loss's weights on each step's log-densities come in closed form
    (generator_loss_and_step_weights), and ∂/∂z = −(w_data P_data (z − μ_data) + w_samples P_s (z − μ_s))
    is assembled in one compiled pass from the scores the forward pass computed anyway."""

    @staticmethod
    def forward(ctx, z, q_data, q_samples, time_reduction):
        from .loss import generator_loss_and_step_weights
        z_np = np.ascontiguousarray(z.detach().numpy(), dtype=np.float64)
        T, D, G, M = z_np.shape
        outs, scores = [], []
        for model in (q_data, q_samples):
            out, y = np.empty((T, G, M)), np.empty_like(z_np)
            _log_prob_kernel(z_np, model._mean, model._precision, model._const, *model._spans, out, y)
            outs.append(out)
            scores.append(y)
        loss, w_data, w_samples = generator_loss_and_step_weights(outs[0], outs[1], time_reduction)
        ctx.parts = (w_data, scores[0], w_samples, scores[1])
        return torch.tensor(loss, dtype=torch.float64)

    @staticmethod
    def backward(ctx, grad):
        w_data, y_data, w_samples, y_samples = ctx.parts
        g = np.empty_like(y_data)
        _weighted_score_kernel(float(grad), w_data, y_data, w_samples, y_samples, g)
        return torch.from_numpy(g), None, None, None


def fused_generator_loss(z_tm, q_data: "TimeGaussian", q_samples: "TimeGaussian",
                         time_reduction: str = "mean"):
    """The generator loss of Algorithm 1 for samples z (T, D, G, M) (torch, differentiable in z):
    q_data broadcast over the G groups, q_samples with G models. Equals
    generator_loss(q_data.log_prob_steps(z), q_samples.log_prob_steps(z)) at lower cost."""
    return _FusedGeneratorLoss.apply(z_tm, q_data, q_samples, time_reduction)


class TimeGaussian:
    """q(τ) = Π_t N(z_t; μ_t, Σ_t), z_t = [ξ_t, u_t]; optionally a batch of G such models (one per
    dynamics parameter set θ_f^(j) for q_samples).

    Samples come batch-major, z (N, T, D) for one model or (G, M, T, D) for G models; an
    unbatched model evaluates any (G, M, T, D) by broadcasting. Covariances are regularized by
    diag(reg), which also keeps them positive definite with fewer samples than dimensions; `reg`
    is a scalar or a (D,) vector (see `relative_reg`). Stored time-major for the loss, with
    precisions precomputed at each fit so that evaluation under autograd is a matrix product.
    """

    def __init__(self, mean, cov, reg=1e-6, blocks=None):
        """mean (T, D) and cov (T, D, D) for one model, or (G, T, D) and (G, T, D, D); blocks:
        widths of independent feature groups (block-diagonal covariances), or None."""
        mean, cov = np.asarray(mean, np.float64), np.asarray(cov, np.float64)
        self.batched = mean.ndim == 3
        if not self.batched:
            mean, cov = mean[None], cov[None]
        self.reg = np.asarray(reg, np.float64)
        self.blocks = _check_blocks(blocks, mean.shape[-1])
        self._set(mean.swapaxes(0, 1), cov.swapaxes(0, 1))

    # Fitting ------------------------------------------------------------------------------
    @classmethod
    def fit(cls, z, reg=1e-6, shrinkage: float = 0.0, blocks=None) -> "TimeGaussian":
        """Closed-form maximum likelihood (regularized): z (N, T, D) → one model,
        (G, M, T, D) → G models.

        shrinkage λ ∈ [0, 1] blends each covariance with its diagonal, (1 − λ) S + λ diag(S):
        with few samples (13 demonstrations in 4–6 dimensions) the ML covariance's smallest
        eigenvalues are far too small, and a generator matched to it is under-dispersed.
        """
        if not 0.0 <= shrinkage <= 1.0:
            raise ValueError(f"shrinkage: expected 0 ≤ shrinkage ≤ 1, got {shrinkage}")
        z_tm, batched = _time_major(z)
        model = cls.__new__(cls)
        model.batched, model.reg = batched, np.asarray(reg, np.float64)
        model.blocks = _check_blocks(blocks, z_tm.shape[1])
        mean, cov = _moments(z_tm, model.blocks)
        if shrinkage > 0.0:
            diag = np.einsum("...ii->...i", cov)
            cov = (1.0 - shrinkage) * cov
            np.einsum("...ii->...i", cov)[...] += shrinkage * diag
        model._set(mean, cov + model._reg_matrix(z_tm.shape[1]))
        return model

    def update(self, z, memory: float) -> "TimeGaussian":
        """Stochastic ML with memory: match the moments of the mixture
        memory · (old model) + (1 − memory) · (ML fit on the new samples z). In place; returns self."""
        if not 0.0 <= memory < 1.0:
            raise ValueError(f"memory: expected 0 ≤ memory < 1, got {memory}")
        z_tm, _ = _time_major(z)
        if (z_tm.shape[2] != self._mean.shape[1] or z_tm.shape[0] != self._mean.shape[0]
                or z_tm.shape[1] != self.dim):
            raise ValueError(f"z: expected {self._mean.shape[1]} groups of {self._mean.shape[0]} "
                             f"steps of {self.dim} features, got shape {tuple(z.shape)}")
        new_mean, new_cov = _moments(z_tm, self.blocks)
        new_cov = new_cov + self._reg_matrix(z_tm.shape[1])
        if memory == 0.0:
            self._set(new_mean, new_cov)
            return self
        a = 1.0 - memory
        mean = memory * self._mean + a * new_mean
        d_old, d_new = self._mean - mean, new_mean - mean
        outer = lambda v: v[..., :, None] * v[..., None, :]
        cov = memory * (self._cov + outer(d_old)) + a * (new_cov + outer(d_new))
        self._set(mean, cov)
        return self

    def _set(self, mean_tm, cov_tm):
        """Store time-major (T, G, ·) moments and precompute precisions and normalizers, block by
        block (a block-diagonal covariance's factorization costs Σ d_b³, not D³)."""
        self._mean = np.ascontiguousarray(mean_tm)
        self._cov = np.ascontiguousarray(cov_tm)
        if self.blocks is not None:
            self._cov = self._cov * _block_mask(self.blocks)
        T, G, D, _ = self._cov.shape
        self._spans = _block_spans(self.blocks, D)
        self._precision = np.zeros_like(self._cov)
        half_logdet = np.zeros((T, G))
        edges = _block_edges(self.blocks, D)
        for a, b in zip(edges[:-1], edges[1:]):
            block = np.ascontiguousarray(self._cov[..., a:b, a:b]).reshape(T * G, b - a, b - a)
            precision, block_logdet = np.empty_like(block), np.empty(T * G)
            if not _precision_kernel(block, precision, block_logdet):
                raise np.linalg.LinAlgError("cov: a covariance is not positive definite; raise reg")
            self._precision[..., a:b, a:b] = precision.reshape(T, G, b - a, b - a)
            half_logdet += block_logdet.reshape(T, G)
        self._const = -half_logdet - 0.5 * self._mean.shape[-1] * LOG_2PI

    def _reg_matrix(self, dim: int):
        return np.diag(np.broadcast_to(self.reg, (dim,)))

    # Evaluation ---------------------------------------------------------------------------
    def log_prob_steps_time_major(self, z_tm):
        """Per-step log-densities of z (T, D, G, M) → (T, G, M); differentiable in z (torch)."""
        return _StepLogProb.apply(z_tm, self)

    def log_prob_steps(self, z):
        """Per-step log-densities: z (N, T, D) → (N, T), or (G, M, T, D) → (G, M, T)
        (torch, differentiable in z)."""
        z_tm, batched = _time_major(torch.as_tensor(z, dtype=torch.float64), check=False)
        out = self.log_prob_steps_time_major(z_tm).permute(1, 2, 0)
        return out if batched else out[0]

    def log_prob(self, z):
        """log q(τ) = Σ_t log N(z_t): (N, T, D) → (N,), or (G, M, T, D) → (G, M)."""
        return self.log_prob_steps(z).sum(-1)

    # Views --------------------------------------------------------------------------------
    @property
    def mean(self) -> np.ndarray:
        """(T, D) or, batched, (G, T, D)."""
        m = self._mean.swapaxes(0, 1)
        return m if self.batched else m[0]

    @property
    def cov(self) -> np.ndarray:
        """(T, D, D) or, batched, (G, T, D, D)."""
        c = self._cov.swapaxes(0, 1)
        return c if self.batched else c[0]

    @property
    def n_steps(self) -> int:
        return self._mean.shape[0]

    @property
    def dim(self) -> int:
        """The width D of the features it models."""
        return self._mean.shape[2]

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "cov": self.cov.copy(), "reg": self.reg.copy(),
                "blocks": None if self.blocks is None else np.array(self.blocks)}

    @classmethod
    def from_state_dict(cls, data) -> "TimeGaussian":
        blocks = data.get("blocks")
        return cls(np.asarray(data["mean"]), np.asarray(data["cov"]), np.asarray(data["reg"]),
                   None if blocks is None else tuple(int(b) for b in np.asarray(blocks)))


def _check_blocks(blocks, dim: int):
    if blocks is None:
        return None
    blocks = tuple(int(b) for b in blocks)
    if any(b < 1 for b in blocks) or sum(blocks) != dim:
        raise ValueError(f"blocks: expected positive widths summing to the feature width {dim}, got {blocks}")
    return blocks


def _block_edges(blocks, dim: int) -> np.ndarray:
    """The blocks' boundaries 0 = e_0 < e_1 < … < e_B = D (one block: [0, D])."""
    return np.cumsum((0,) + (blocks or (dim,)))


def _block_spans(blocks, dim: int):
    """(lo, hi) (D,) int arrays: coordinate d's block is lo[d] … hi[d] − 1 (one block: all)."""
    edges = _block_edges(blocks, dim)
    ids = np.repeat(np.arange(len(edges) - 1), np.diff(edges))
    return edges[ids].astype(np.int64), edges[ids + 1].astype(np.int64)


def _block_mask(blocks) -> np.ndarray:
    ids = np.repeat(np.arange(len(blocks)), blocks)
    return (ids[:, None] == ids[None, :]).astype(np.float64)


def relative_reg(z, fraction: float):
    """Per-coordinate floor: `fraction` × the time-averaged variance of each coordinate of z
    (N, T, D). Unit-free, so positions (m), velocities (m/s) and forces (N) get comparable floors.
    Coordinates the demos (numerically) never vary, e.g. the height of a planar letter, would
    get a zero floor: they take 1e-3 of the largest coordinate's variance instead."""
    z = np.asarray(z, float)
    var = z.var(axis=0).mean(axis=0)
    degenerate = var <= 1e-12 * var.max()
    return fraction * np.where(degenerate, 1e-3 * var.max(), var)


def trajectory_features(state, control):
    """z_t = [ξ_t, u_t] (torch or numpy, any batch shape)."""
    if isinstance(state, torch.Tensor) or isinstance(control, torch.Tensor):
        return torch.cat([torch.as_tensor(state), torch.as_tensor(control)], dim=-1)
    return np.concatenate([state, control], axis=-1)


def _time_major(z, check: bool = True):
    """Batch-major z (N, T, D) or (G, M, T, D) → (T, D, G, M) view, and whether batched.
    With check, the samples are detached to numpy (fits use no gradient)."""
    if isinstance(z, torch.Tensor) and check:
        z = z.detach().numpy()
    if not isinstance(z, torch.Tensor):
        z = np.asarray(z, np.float64)
    if z.ndim == 3:
        z, batched = z[None], False
    elif z.ndim == 4:
        batched = True
    else:
        raise ValueError(f"z: expected shape (n_samples, n_steps, dim) or (groups, n_samples, "
                         f"n_steps, dim), got {tuple(z.shape)}")
    if check and z.shape[1] < 2:
        raise ValueError(f"z: need at least 2 samples to fit a Gaussian, got {z.shape[1]}")
    if isinstance(z, torch.Tensor):
        return z.permute(2, 3, 0, 1), batched
    return z.transpose(2, 3, 0, 1), batched


def _moments(z_tm, blocks=None):
    """Mean (T, G, D) and biased covariance (T, G, D, D) over the sample axis of (T, D, G, M)
    (with blocks: within each block, zero between blocks)."""
    z_tm = np.ascontiguousarray(z_tm, dtype=np.float64)
    T, D, G, M = z_tm.shape
    mean, cov = np.empty((T, G, D)), np.zeros((T, G, D, D))
    _moments_kernel(z_tm, _block_spans(blocks, D)[0], mean, cov)
    # Any NaN or inf sample propagates into its step's mean: one cheap check on the moments.
    if not np.isfinite(mean).all():
        raise ValueError("z: non-finite values (a rollout diverged?)")
    return mean, cov
