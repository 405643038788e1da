"""Batched Gaussian mixture models in torch for the close-to-optimal discriminator: EM with k-means
initialization and log-space responsibilities, stochastic EM for q_samples, re-initialization."""

from __future__ import annotations

import numba
import numpy as np
import torch

from ..gaussian import LOG_2PI
from .time_gaussian import _precision_kernel


# Reassociation (vectorized sums) but not the no-NaN/no-inf assumptions, and numpy's division (1/0 is
# inf): an overflowing quadratic form must come out non-finite, for the trainers to reject the step.
_FAST = {"contract", "reassoc", "arcp", "nsz"}


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _unnormalized_responsibilities(xb, log_w, precision, precision_mean, const, logp, top, total):
    """For points xb (D, N) (points innermost: the loops vectorize) of one mixture: logp (K, N) ←
    exp(log p_k(x) − top), top (N) the best component's log-density, total (N) = Σ_k of logp."""
    D, N = xb.shape
    K = log_w.shape[0]
    for k in range(K):
        c = log_w[k] + const[k]
        for n in range(N):
            logp[k, n] = c
        for i in range(D):  # xᵀ P μ − ½ xᵀ P x over the lower triangle (P symmetric)
            pm = precision_mean[k, i]
            h = 0.5 * precision[k, i, i]
            for n in range(N):
                logp[k, n] += (pm - h * xb[i, n]) * xb[i, n]
            for j in range(i):
                h = 0.5 * (precision[k, i, j] + precision[k, j, i])
                for n in range(N):
                    logp[k, n] -= h * xb[i, n] * xb[j, n]
    top[:] = logp[0]
    for k in range(1, K):
        for n in range(N):
            top[n] = max(top[n], logp[k, n])
    total[:] = 0.0
    for k in range(K):
        for n in range(N):
            # Components 36 nats below the best carry < 3e-16 of the mass: skipping their exp
            # (most of the K per point once EM has separated the components) saves about half
            # of the E-step.
            gap = logp[k, n] - top[n]
            r = np.exp(gap) if gap > -36.0 else 0.0
            logp[k, n] = r
            total[n] += r


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _statistics_kernel(x, log_w, precision, precision_mean, const, s0, s1, s2):
    """E-step and sufficient statistics over x (B, N, D): responsibilities in log space
    (max-shifted), s0 = Σ r / N, s1 = Σ r x / N, s2 = Σ r x xᵀ / N; returns the mean
    log-likelihood of each batch (B,)."""
    B, N, D = x.shape
    K = log_w.shape[1]
    ll = np.zeros(B)
    logp = np.empty((K, N))
    top = np.empty(N)
    total = np.empty(N)
    for b in range(B):
        xb = x[b].T.copy()  # (D, N): points innermost
        _unnormalized_responsibilities(xb, log_w[b], precision[b], precision_mean[b], const[b], logp, top, total)
        acc = 0.0
        for n in range(N):
            acc += top[n] + np.log(total[n])
            total[n] = 1.0 / (total[n] * N)
        ll[b] = acc / N
        for k in range(K):
            r0 = 0.0
            for n in range(N):
                logp[k, n] *= total[n]  # now r_nk / N
                r0 += logp[k, n]
            s0[b, k] = r0
            for i in range(D):
                r1 = 0.0
                for n in range(N):
                    r1 += logp[k, n] * xb[i, n]
                s1[b, k, i] = r1
                for j in range(i + 1):
                    r2 = 0.0
                    for n in range(N):
                        r2 += logp[k, n] * xb[i, n] * xb[j, n]
                    s2[b, k, i, j] = r2
                    s2[b, k, j, i] = r2
    return ll


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _log_prob_kernel(x, log_w, precision, precision_mean, const, out, grad):
    """log q(x) = logsumexp_k [log w_k + c_k + xᵀ P_k μ_k − ½ xᵀ P_k x] into out (B, N), and its
    gradient Σ_k r_k (P_k μ_k − P_k x) (r: the responsibilities) into grad (B, N, D)."""
    B, N, D = x.shape
    K = log_w.shape[1]
    logp = np.empty((K, N))
    top = np.empty(N)
    total = np.empty(N)
    g = np.empty((D, N))
    Px = np.empty(N)
    for b in range(B):
        xb = x[b].T.copy()  # (D, N): points innermost
        _unnormalized_responsibilities(xb, log_w[b], precision[b], precision_mean[b], const[b], logp, top, total)
        for n in range(N):
            out[b, n] = top[n] + np.log(total[n])
            total[n] = 1.0 / total[n]
        g[:] = 0.0
        for k in range(K):
            for i in range(D):
                pm = precision_mean[b, k, i]
                for n in range(N):
                    Px[n] = pm
                for j in range(D):
                    pij = precision[b, k, i, j]
                    for n in range(N):
                        Px[n] -= pij * xb[j, n]
                for n in range(N):
                    g[i, n] += logp[k, n] * Px[n]
        for n in range(N):
            for i in range(D):
                grad[b, n, i] = g[i, n] * total[n]


class _CompiledLogProb(torch.autograd.Function):
    """log q(x) (B, N) in one compiled pass; its gradient in x comes out of the same pass."""

    @staticmethod
    def forward(ctx, x, model):
        B, _, D = model.means.shape
        if x.ndim != 3 or x.shape[0] != B or x.shape[2] != D:
            raise ValueError(f"x: expected ({B}, N, {D}) points for this mixture, got {tuple(x.shape)}")
        xs = np.ascontiguousarray(x.detach().numpy())
        out, grad = np.empty(xs.shape[:2]), np.empty(xs.shape)
        _log_prob_kernel(xs, model.log_weights, model._precision, model._precision_mean, model._const, out, grad)
        ctx.grad = grad
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad_out):
        return grad_out.unsqueeze(-1) * torch.from_numpy(ctx.grad), None


class BatchedGMM:
    """B independent mixtures of K full-covariance Gaussians in D dimensions:
    log_weights (B, K), means (B, K, D), covs (B, K, D, D) (numpy). Covariances get reg · I
    (scalar or (D,)) at every M-step. EM runs as one compiled pass per step; log_prob is torch
    and differentiable in x (the generator's gradient)."""

    def __init__(self, log_weights, means, covs, reg=1e-6):
        self.reg = np.asarray(reg, float)
        self._stats = None
        self._set(np.asarray(log_weights, float), np.asarray(means, float), np.asarray(covs, float))

    def _set(self, log_weights, means, covs):
        """Store the parameters and precompute what the densities need: precisions P_k and
        c_k = −½ μ_kᵀ P_k μ_k − ½ log|Σ_k| − (D/2) log 2π, so that
        log N(x; μ_k, Σ_k) = −½ xᵀ P_k x + xᵀ P_k μ_k + c_k."""
        self.log_weights = np.ascontiguousarray(log_weights)
        self.means = np.ascontiguousarray(means)
        self.covs = np.ascontiguousarray(covs)
        B, K, D = self.means.shape
        self._precision = np.empty_like(self.covs)
        half_logdet = np.empty((B, K))
        if not _precision_kernel(self.covs.reshape(B * K, D, D), self._precision.reshape(B * K, D, D),
                                 half_logdet.reshape(B * K)):
            raise np.linalg.LinAlgError("covs: a component covariance is not positive definite; raise reg")
        self._precision_mean = np.einsum("bkij,bkj->bki", self._precision, self.means)
        self._const = (-0.5 * (self.means * self._precision_mean).sum(-1) - half_logdet
                       - 0.5 * D * LOG_2PI)

    # Construction --------------------------------------------------------------------------
    @classmethod
    def fit(cls, x, n_components: int, iterations: int = 20, reg=1e-6,
            generator: torch.Generator | None = None) -> "BatchedGMM":
        """k-means initialization, then `iterations` EM steps on x (B, N, D) (or (N, D))."""
        x = _batched(x)
        model = cls.__new__(cls)
        model.reg = np.asarray(reg, float)
        model._init_by_kmeans(x, int(n_components), generator)
        for _ in range(iterations):
            model.em_step(x)
        return model

    def reinitialize(self, x, generator: torch.Generator | None = None) -> "BatchedGMM":
        """Re-initialize by k-means on x (every N policy steps, against collapsed components)."""
        return self._init_by_kmeans(_batched(x), self.means.shape[1], generator)

    def _init_by_kmeans(self, x, n_components: int, generator) -> "BatchedGMM":
        _, resp = kmeans(torch.from_numpy(x), n_components, generator=generator)
        resp = resp.numpy() / x.shape[1]
        s0 = resp.sum(1)
        s1 = np.einsum("bnk,bni->bki", resp, x)
        s2 = np.einsum("bnk,bni,bnj->bkij", resp, x, x)
        self._stats = None
        self._set(*self._from_statistics(s0, s1, s2))
        return self

    # EM ------------------------------------------------------------------------------------
    def statistics(self, x):
        """Sufficient statistics of x (B, N, D) under the current model, and its mean
        log-likelihood (B,)."""
        x = _batched(x)
        B, N, D = x.shape
        K = self.means.shape[1]
        s0, s1, s2 = np.empty((B, K)), np.empty((B, K, D)), np.empty((B, K, D, D))
        ll = _statistics_kernel(x, self.log_weights, self._precision, self._precision_mean,
                                self._const, s0, s1, s2)
        return (s0, s1, s2), ll

    def em_step(self, x) -> np.ndarray:
        """One EM step on x (B, N, D); returns the mean log-likelihood before the step (B,)."""
        stats, ll = self.statistics(x)
        self._set(*self._from_statistics(*stats))
        return ll

    def stochastic_update(self, x, memory: float, iterations: int = 1) -> "BatchedGMM":
        """Stochastic EM: the E-step on new samples x, and an M-step on sufficient statistics
        blended as memory · (previous) + (1 − memory) · (new)."""
        if not 0.0 <= memory < 1.0:
            raise ValueError(f"memory: expected 0 ≤ memory < 1, got {memory}")
        for _ in range(iterations):
            stats, _ = self.statistics(x)
            if self._stats is not None and memory > 0:
                stats = tuple(memory * old + (1 - memory) * new for old, new in zip(self._stats, stats))
            self._stats = stats
            self._set(*self._from_statistics(*stats))
        return self

    def _from_statistics(self, s0, s1, s2):
        """Weights, means and covariances from Σr, Σr x, Σr x xᵀ (normalized per point)."""
        n = np.maximum(s0, 1e-12)
        means = s1 / n[..., None]
        covs = s2 / n[..., None, None] - means[..., :, None] * means[..., None, :]
        D = means.shape[-1]
        covs = 0.5 * (covs + np.swapaxes(covs, -1, -2)) + np.diag(np.broadcast_to(self.reg, (D,)))
        return np.log(n / n.sum(-1, keepdims=True)), means, covs

    # Densities -----------------------------------------------------------------------------
    def component_log_prob(self, x):
        """log N(x_n; μ_k, Σ_k) (B, N, K) for torch x (B, N, D); differentiable in x."""
        B, N, D = x.shape
        K = self._precision.shape[1]
        # xᵀ P_k x for all k through one (N, D) × (D, K·D) product: O(N K D) memory, where the
        # outer products x xᵀ would take O(N D²).
        P = torch.from_numpy(self._precision).permute(0, 2, 1, 3).reshape(B, D, K * D)
        quad = ((x @ P).reshape(B, N, K, D) * x.unsqueeze(2)).sum(-1)
        return (-0.5 * quad + x @ torch.from_numpy(self._precision_mean).transpose(1, 2)
                + torch.from_numpy(self._const).unsqueeze(1))

    def log_prob(self, x, compiled: bool = True):
        """log q(x) (B, N) (or (N,) for unbatched x), torch, differentiable in x: one compiled
        pass (value and gradient), or the torch graph of component_log_prob (compiled=False, the
        reference)."""
        x = torch.as_tensor(x, dtype=torch.float64)
        squeeze = x.ndim == 2
        if squeeze:
            x = x.unsqueeze(0)
        if compiled:
            out = _CompiledLogProb.apply(x, self)
        else:
            out = torch.logsumexp(self.component_log_prob(x) + torch.from_numpy(self.log_weights).unsqueeze(1), dim=-1)
        return out[0] if squeeze else out


def kmeans(x, k: int, iterations: int = 50, generator: torch.Generator | None = None):
    """Batched Lloyd's k-means with k-means++ seeding on x (B, N, D): centres (B, K, D) and
    one-hot assignments (B, N, K); Lloyd iterations stop when no assignment changes."""
    B, N, D = x.shape
    if N < k:
        raise ValueError(f"x: need at least {k} points for {k} components, got {N}")
    idx = torch.randint(N, (B,), generator=generator)
    centres = [x[torch.arange(B), idx]]
    for _ in range(1, k):
        d2 = torch.cdist(x, torch.stack(centres, 1)).min(-1).values ** 2  # (B, N)
        probs = d2 / d2.sum(-1, keepdim=True).clamp_min(1e-300)
        idx = torch.multinomial(probs, 1, generator=generator).squeeze(-1)
        centres.append(x[torch.arange(B), idx])
    centres = torch.stack(centres, 1)
    assign = None
    for _ in range(iterations):
        previous, assign = assign, torch.cdist(x, centres).argmin(-1)
        onehot = torch.nn.functional.one_hot(assign, k).to(x.dtype)
        if previous is not None and torch.equal(previous, assign):
            break
        counts = onehot.sum(1)
        sums = onehot.transpose(1, 2) @ x
        centres = torch.where(counts.unsqueeze(-1) > 0, sums / counts.clamp_min(1).unsqueeze(-1), centres)
    return centres, onehot


def _batched(x) -> np.ndarray:
    """(N, D) or (B, N, D) → contiguous float64 numpy (B, N, D), detached."""
    if isinstance(x, torch.Tensor):
        x = x.detach().numpy()
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3:
        raise ValueError(f"x: expected (N, D) or (B, N, D) points, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("x: non-finite values")
    return x
