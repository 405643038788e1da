"""Batched Gaussian mixture models in torch for the close-to-optimal discriminator: EM with k-means
initialization and log-space responsibilities, stochastic EM for q_samples, re-initialization."""

from __future__ import annotations

import numba
import numpy as np
import torch

from ..dynamics import native
from ..dynamics.native import exp_in_place, gemm
from ..gaussian import LOG_2PI
from .time_gaussian import _precision_kernel


# Reassociation (vectorized sums) but not the no-NaN/no-inf assumptions, and numpy's division (1/0 is
# inf): an overflowing quadratic form must come out non-finite, for the trainers to reject the step.
_FAST = native.FINITE_SAFE
_FAR_GAP = -36.0  # components this many nats below a point's best carry < 3e-16 of its mass: dropped


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _point_features(x):
    """The monomials of points x (N, D) up to degree two, points innermost, (1 + D + D(D+1)/2, N):
    rows 1, x_i (the points themselves), then x_i x_j for j ≤ i. A Gaussian's log-density and a
    mixture's sufficient statistics are both linear in them, so that each becomes one matrix
    product over all points and components; every kernel below reads the points from them."""
    N, D = x.shape
    phi = np.empty((1 + D + D * (D + 1) // 2, N))
    phi[0] = 1.0
    for i in range(D):
        for n in range(N):
            phi[1 + i, n] = x[n, i]
    row = 1 + D
    for i in range(D):
        for j in range(i + 1):
            for n in range(N):
                phi[row, n] = phi[1 + i, n] * phi[1 + j, n]
            row += 1
    return phi


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _shifted_log_densities(gemm_addresses, phi, log_w, precision, precision_mean, const, logp, top):
    """For points of monomials phi (_point_features) of one mixture: logp (K, N) ←
    log w_k + log N(x; μ_k, Σ_k) − top, at least _FAR_GAP − 1, top (N) the best component's.
    log w_k + c_k + xᵀ P_k μ_k − ½ xᵀ P_k x is linear in them: one product (K, F) × (F, N)."""
    K, D = precision_mean.shape
    N = phi.shape[1]
    coef = np.empty((K, phi.shape[0]))
    for k in range(K):
        coef[k, 0] = log_w[k] + const[k]
        row = 1 + D
        for i in range(D):
            coef[k, 1 + i] = precision_mean[k, i]
            for j in range(i):  # P symmetric: the lower triangle twice
                coef[k, row] = -0.5 * (precision[k, i, j] + precision[k, j, i])
                row += 1
            coef[k, row] = -0.5 * precision[k, i, i]
            row += 1
    gemm(gemm_addresses, coef, phi, logp, False, False, 0.0)
    top[:] = logp[0]
    for k in range(1, K):
        for n in range(N):
            top[n] = max(top[n], logp[k, n])
    for k in range(K):
        for n in range(N):
            # Floored just below _drop_far_components' cut (zeroed anyway): the exponentials stay
            # normal numbers, as subnormal results cost microcode assists on some CPUs.
            logp[k, n] = max(logp[k, n] - top[n], _FAR_GAP - 1.0)


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _drop_far_components(r, total):
    """r (K, N) ← 0 where a component is more than _FAR_GAP nats below the best (< 3e-16 of the
    mass); total (N) ← Σ_k r."""
    K, N = r.shape
    cut = np.exp(_FAR_GAP)
    total[:] = 0.0
    for k in range(K):
        for n in range(N):
            r[k, n] = r[k, n] if r[k, n] > cut else 0.0
            total[n] += r[k, n]


@numba.njit(cache=True, error_model="numpy")
def _responsibilities_kernel(gemm_addresses, phi, log_w, precision, precision_mean, const, r, top, total):
    """Unnormalized responsibilities r (K, N) = exp(log w_k p_k(x) − top), top (N) and Σ_k r (N) of
    one mixture for points of monomials phi (F, N). The exponentials through native.exp_in_place
    (numba's exp is scalar and cost most of an E-step)."""
    _shifted_log_densities(gemm_addresses, phi, log_w, precision, precision_mean, const, r, top)
    exp_in_place(r)
    _drop_far_components(r, total)


def _responsibilities(model, b: int, phi):
    """_responsibilities_kernel for mixture b of model: (r, top, total)."""
    K, N = model.log_weights.shape[1], phi.shape[1]
    r, top, total = np.empty((K, N)), np.empty(N), np.empty(N)
    _responsibilities_kernel(native.ROUTINES.gemms, phi, model.log_weights[b], model._precision[b],
                             model._precision_mean[b], model._const[b], r, top, total)
    return r, top, total


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _statistics_kernel(gemm_addresses, phi, r, top, total, s0, s1, s2, with_log_likelihood=True):
    """From the unnormalized responsibilities r (K, N) of points of monomials phi (F, N): s0 = Σ r / N,
    s1 = Σ r x / N, s2 = Σ r x xᵀ / N (r normalized per point, in place), all three as one product
    of r with phi; returns the mean log-likelihood (nan unless with_log_likelihood: EM's inner
    steps skip its N logarithms)."""
    K, N = r.shape
    D = s1.shape[1]
    acc = 0.0 if with_log_likelihood else np.nan
    scale = np.empty(N)
    for n in range(N):
        scale[n] = 1.0 / (total[n] * N)
    if with_log_likelihood:
        for n in range(N):
            acc += top[n] + np.log(total[n])
    for k in range(K):
        for n in range(N):
            r[k, n] *= scale[n]  # now r_nk / N
    sums = np.empty((K, phi.shape[0]))
    gemm(gemm_addresses, r, phi, sums, False, True, 0.0)
    for k in range(K):
        s0[k] = sums[k, 0]
        row = 1 + D
        for i in range(D):
            s1[k, i] = sums[k, 1 + i]
            for j in range(i + 1):
                s2[k, i, j] = sums[k, row]
                s2[k, j, i] = sums[k, row]
                row += 1
    return acc / N


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _log_prob_kernel(gemm_addresses, phi, r, top, total, precision, precision_mean, out, grad):
    """log q(x) = top + log Σ_k r_k into out (N,) and its gradient Σ_k r_k (P_k μ_k − P_k x) / Σ_k r_k
    into grad (N, D), from the unnormalized responsibilities r (K, N) of points of monomials phi: the
    responsibility-weighted P_k μ_k and P_k of every point in one product (N, K) × (K, D + D²), then
    one D × D product per point."""
    K, N = r.shape
    D = precision_mean.shape[1]
    coef = np.empty((K, D + D * D))
    for k in range(K):
        for i in range(D):
            coef[k, i] = precision_mean[k, i]
            for j in range(D):
                coef[k, D + i * D + j] = precision[k, i, j]
    mixed = np.empty((N, D + D * D))
    gemm(gemm_addresses, r, coef, mixed, True, False, 0.0)
    for n in range(N):
        out[n] = top[n] + np.log(total[n])
        inv = 1.0 / total[n]
        for i in range(D):
            g = mixed[n, i]
            for j in range(D):
                g -= mixed[n, D + i * D + j] * phi[1 + j, n]
            grad[n, i] = g * inv


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _m_step_kernel(s0, s1, s2, reg, log_weights, means, covs):
    """The M-step from Σr, Σr x, Σr x xᵀ (B, K, ·) (normalized per point): weights, means and
    covariances (symmetrized, + diag(reg)) into log_weights (B, K), means (B, K, D), covs (B, K, D, D)."""
    B, K, D = s1.shape
    for b in range(B):
        total = 0.0
        for k in range(K):
            total += max(s0[b, k], 1e-12)
        for k in range(K):
            n = max(s0[b, k], 1e-12)
            log_weights[b, k] = np.log(n / total)
            for i in range(D):
                means[b, k, i] = s1[b, k, i] / n
            for i in range(D):
                for j in range(D):
                    covs[b, k, i, j] = (0.5 * (s2[b, k, i, j] + s2[b, k, j, i]) / n - means[b, k, i] * means[b, k, j]
                                        + (reg[i] if i == j else 0.0))


@numba.njit(cache=True, fastmath=_FAST, error_model="numpy")
def _density_terms_kernel(precision, means, half_logdet, precision_mean, const):
    """P_k μ_k into precision_mean (B, K, D) and c_k = −½ μ_kᵀ P_k μ_k − ½ log|Σ_k| − (D/2) log 2π
    into const (B, K)."""
    B, K, D = means.shape
    for b in range(B):
        for k in range(K):
            quad = 0.0
            for i in range(D):
                acc = 0.0
                for j in range(D):
                    acc += precision[b, k, i, j] * means[b, k, j]
                precision_mean[b, k, i] = acc
                quad += means[b, k, i] * acc
            const[b, k] = -0.5 * quad - half_logdet[b, k] - 0.5 * D * LOG_2PI


@numba.njit(cache=True, error_model="numpy")
def _em_kernel(gemm_addresses, phi, iterations, memory, previous, s0, s1, s2, reg, log_w, means, covs,
               precision, precision_mean, const, log_likelihood):
    """`iterations` EM steps of one mixture on points of monomials phi, in place on its parameters
    (log_w (K,), means (K, D), covs (K, D, D)) and the terms its densities read (precision,
    precision_mean, const). Stochastic EM once `previous`: a step's statistics are blended as
    memory · (s0, s1, s2) + (1 − memory) · (new) and kept in s0, s1, s2 for the next. The mean
    log-likelihood before the last step goes into log_likelihood[0]. False (the parameters half
    updated) if a covariance was not positive definite."""
    K, D = means.shape
    N = phi.shape[1]
    r, top, total = np.empty((K, N)), np.empty(N), np.empty(N)
    n0, n1, n2 = np.empty(K), np.empty((K, D)), np.empty((K, D, D))
    half_logdet = np.empty(K)
    for step in range(iterations):
        _responsibilities_kernel(gemm_addresses, phi, log_w, precision, precision_mean, const, r, top,
                                 total)
        log_likelihood[0] = _statistics_kernel(gemm_addresses, phi, r, top, total, n0, n1, n2, step == iterations - 1)
        keep = memory if previous else 0.0
        if keep > 0.0:
            s0[:] = keep * s0 + (1.0 - keep) * n0
            s1[:] = keep * s1 + (1.0 - keep) * n1
            s2[:] = keep * s2 + (1.0 - keep) * n2
        else:
            s0[:], s1[:], s2[:] = n0, n1, n2
        previous = True
        _m_step_kernel(s0.reshape(1, K), s1.reshape(1, K, D), s2.reshape(1, K, D, D), reg, log_w.reshape(1, K),
                       means.reshape(1, K, D), covs.reshape(1, K, D, D))
        if not _precision_kernel(covs, precision, half_logdet):
            return False
        _density_terms_kernel(precision.reshape(1, K, D, D), means.reshape(1, K, D), half_logdet.reshape(1, K),
                              precision_mean.reshape(1, K, D), const.reshape(1, K))
    return True


class _CompiledLogProb(torch.autograd.Function):
    """log q(x) (B, N) in one compiled pass; its gradient in x comes out of the same pass."""

    @staticmethod
    def forward(ctx, x, model):
        out, ctx.grad = model.log_prob_and_gradient(x.detach().numpy())
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad_out):
        return grad_out.unsqueeze(-1) * torch.from_numpy(ctx.grad), None


class BatchedGMM:
    """B independent mixtures of K full-covariance Gaussians in D dimensions:
    log_weights (B, K), means (B, K, D), covs (B, K, D, D) (numpy). Covariances get reg · I
    (scalar or (D,)) at every M-step. A mixture's EM steps run as one compiled call; log_prob is
    torch and differentiable in x (the generator's gradient)."""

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
        self._precision_mean, self._const = np.empty((B, K, D)), np.empty((B, K))
        _density_terms_kernel(self._precision, self.means, half_logdet, self._precision_mean, self._const)

    # Construction --------------------------------------------------------------------------
    @classmethod
    def fit(cls, x, n_components: int, iterations: int = 20, reg=1e-6,
            generator: torch.Generator | None = None) -> "BatchedGMM":
        """k-means initialization, then `iterations` EM steps on x (B, N, D) (or (N, D))."""
        x = _batched(x)
        model = cls.__new__(cls)
        model.reg = np.asarray(reg, float)
        model._init_by_kmeans(x, int(n_components), generator)
        model._run_em(point_monomials(x), iterations)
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
        return self._statistics(point_monomials(_batched(x)))

    def _statistics(self, monomials):
        """statistics() of each mixture's points, given as their monomials (point_monomials)."""
        B, (K, D) = len(monomials), self.means.shape[1:]
        s0, s1, s2 = np.empty((B, K)), np.empty((B, K, D)), np.empty((B, K, D, D))
        ll = np.empty(B)
        for b, phi in enumerate(monomials):
            r, top, total = _responsibilities(self, b, phi)
            ll[b] = _statistics_kernel(native.ROUTINES.gemms, phi, r, top, total, s0[b], s1[b], s2[b])
        return (s0, s1, s2), ll

    def em_step(self, x) -> np.ndarray:
        """One EM step on x (B, N, D); returns the mean log-likelihood before the step (B,)."""
        return self._run_em(point_monomials(_batched(x)), 1)

    def _run_em(self, monomials, iterations: int, memory: float = 0.0, stochastic: bool = False) -> np.ndarray:
        """`iterations` EM steps of every mixture on its points' monomials, each mixture's in one
        compiled call (_em_kernel); stochastic: blended with and kept in the model's statistics.
        Returns the mean log-likelihood before the last step (B,); the model is unchanged if a
        covariance comes out not positive definite (LinAlgError)."""
        B, K, D = self.means.shape
        if iterations <= 0:  # nothing to do: no statistics to keep either
            return np.full(B, np.nan)
        reg = np.ascontiguousarray(np.broadcast_to(self.reg, (D,)), dtype=float)
        params = [a.copy() for a in (self.log_weights, self.means, self.covs, self._precision, self._precision_mean,
                                     self._const)]
        previous = stochastic and self._stats is not None
        stats = ([np.array(a, dtype=float) for a in self._stats] if previous
                 else [np.empty((B, K)), np.empty((B, K, D)), np.empty((B, K, D, D))])
        ll = np.empty(B)
        routines = native.ROUTINES
        for b, phi in enumerate(monomials):
            if not _em_kernel(routines.gemms, phi, int(iterations), float(memory), previous, stats[0][b],
                              stats[1][b], stats[2][b], reg, *(a[b] for a in params), ll[b:b + 1]):
                raise np.linalg.LinAlgError("covs: a component covariance is not positive definite; raise reg")
        self.log_weights, self.means, self.covs, self._precision, self._precision_mean, self._const = params
        if stochastic:
            self._stats = tuple(stats)
        return ll

    def stochastic_update(self, x, memory: float, iterations: int = 1) -> "BatchedGMM":
        """Stochastic EM: the E-step on new samples x, and an M-step on sufficient statistics
        blended as memory · (previous) + (1 − memory) · (new)."""
        if not 0.0 <= memory < 1.0:
            raise ValueError(f"memory: expected 0 ≤ memory < 1, got {memory}")
        self._run_em(point_monomials(_batched(x)), iterations, memory, stochastic=True)
        return self

    def _from_statistics(self, s0, s1, s2):
        """Weights, means and covariances from Σr, Σr x, Σr x xᵀ (normalized per point)."""
        B, K, D = s1.shape
        log_weights, means, covs = np.empty((B, K)), np.empty((B, K, D)), np.empty((B, K, D, D))
        reg = np.ascontiguousarray(np.broadcast_to(self.reg, (D,)), dtype=float)
        _m_step_kernel(np.ascontiguousarray(s0), np.ascontiguousarray(s1), np.ascontiguousarray(s2), reg,
                       log_weights, means, covs)
        return log_weights, means, covs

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

    def log_prob_and_gradient(self, x, monomials=None):
        """log q(x) (B, N) and its gradient in x (B, N, D), numpy, for points x (B, N, D) in one
        compiled pass per mixture; monomials: x's, from point_monomials(x) (shared by the
        mixtures that score the same points)."""
        x = np.asarray(x, dtype=np.float64)
        B, _, D = self.means.shape
        if x.ndim != 3 or x.shape[0] != B or x.shape[2] != D:
            raise ValueError(f"x: expected ({B}, N, {D}) points for this mixture, got {tuple(x.shape)}")
        monomials = point_monomials(x) if monomials is None else monomials
        if len(monomials) != B or any(phi.shape != (1 + D + D * (D + 1) // 2, x.shape[1]) for phi in monomials):
            raise ValueError("monomials: expected point_monomials(x)")
        out, grad = np.empty(x.shape[:2]), np.empty(x.shape)
        for b, phi in enumerate(monomials):
            r, top, total = _responsibilities(self, b, phi)
            _log_prob_kernel(native.ROUTINES.gemms, phi, r, top, total, self._precision[b], self._precision_mean[b],
                             out[b], grad[b])
        return out, grad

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
    """Batched Lloyd's k-means with k-means++ seeding on x (B, N, D) (torch or numpy): centres
    (B, K, D) and one-hot assignments (B, N, K), torch float64; Lloyd iterations stop when no
    assignment changes. Each batch runs in one compiled call (_kmeans_kernel) on k uniform
    draws from `generator`."""
    x = np.ascontiguousarray(x.detach().numpy() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
    B, N, D = x.shape
    if N < k:
        raise ValueError(f"x: need at least {k} points for {k} components, got {N}")
    uniforms = torch.rand((B, k), generator=generator, dtype=torch.float64).numpy()
    centres, assign = np.empty((B, k, D)), np.empty((B, N), dtype=np.int64)
    for b in range(B):
        _kmeans_kernel(x[b], uniforms[b], int(iterations), centres[b], assign[b])
    onehot = np.zeros((B, N, k))
    np.put_along_axis(onehot, assign[..., None], 1.0, axis=-1)
    return torch.from_numpy(centres), torch.from_numpy(onehot)


@numba.njit(cache=True, error_model="numpy")
def _nearest(x, centres, n_centres, assign, distance):
    """assign (N) ← the nearest of the first n_centres centres, distance (N) ← its squared distance."""
    N, D = x.shape
    for n in range(N):
        best, arg = np.inf, 0
        for c in range(n_centres):
            d2 = 0.0
            for i in range(D):
                diff = x[n, i] - centres[c, i]
                d2 += diff * diff
            if d2 < best:
                best, arg = d2, c
        assign[n], distance[n] = arg, best


@numba.njit(cache=True, error_model="numpy")
def _kmeans_kernel(x, uniforms, iterations, centres, assign):
    """k-means++ seeding of centres (K, D) on points x (N, D), the c-th centre drawn with
    probability ∝ squared distance to the nearest earlier one by inverse CDF at uniforms[c]
    (uniformly where every point sits on a centre), then Lloyd iterations until no assignment
    changes (an emptied cluster keeps its centre); assign (N) ← the last assignment."""
    N, D = x.shape
    K = centres.shape[0]
    distance, cumulative = np.empty(N), np.empty(N)
    centres[0] = x[min(int(uniforms[0] * N), N - 1)]
    for c in range(1, K):
        _nearest(x, centres, c, assign, distance)
        total = 0.0
        for n in range(N):
            total += distance[n]
            cumulative[n] = total
        pick = min(int(uniforms[c] * N), N - 1)
        if total > 0.0:
            pick = min(np.searchsorted(cumulative, uniforms[c] * total, side="right"), N - 1)
        centres[c] = x[pick]
    previous = np.full(N, -1, dtype=np.int64)
    sums, counts = np.empty((K, D)), np.empty(K)
    if iterations == 0:
        _nearest(x, centres, K, assign, distance)
    for _ in range(iterations):
        _nearest(x, centres, K, assign, distance)
        if np.array_equal(previous, assign):
            break
        previous[:] = assign
        sums[:], counts[:] = 0.0, 0.0
        for n in range(N):
            counts[assign[n]] += 1.0
            for i in range(D):
                sums[assign[n], i] += x[n, i]
        for c in range(K):
            if counts[c] > 0:
                for i in range(D):
                    centres[c, i] = sums[c, i] / counts[c]


def point_monomials(x) -> list[np.ndarray]:
    """Each mixture's points of x (B, N, D) as their monomials (F, N) (_point_features): what the
    kernels read, computed once per set of points for all the EM steps and mixtures on them."""
    return [_point_features(np.ascontiguousarray(xb, dtype=np.float64)) for xb in x]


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
