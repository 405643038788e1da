"""Full-covariance Gaussian mixture by EM (k-means init, log-space responsibilities) and Gaussian
mixture regression."""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.special import logsumexp

from ..gaussian import LOG_2PI


def gaussian_log_density(x, mean, cov) -> np.ndarray:
    """log N(x_n; mean_k, cov_k) for x (N, D), mean (K, D), cov (K, D, D) → (N, K)."""
    out = np.empty((x.shape[0], mean.shape[0]))
    for k in range(mean.shape[0]):
        chol = np.linalg.cholesky(cov[k])
        z = scipy.linalg.solve_triangular(chol, (x - mean[k]).T, lower=True)
        out[:, k] = -0.5 * (z ** 2).sum(0) - np.log(np.diag(chol)).sum() - 0.5 * x.shape[1] * LOG_2PI
    return out


class GaussianMixture:
    """K full-covariance components: priors (K,), means (K, D), covs (K, D, D)."""

    def __init__(self, priors, means, covs):
        self.priors, self.means, self.covs = (np.asarray(a, float) for a in (priors, means, covs))

    @classmethod
    def fit(cls, x, n_components: int, reg: float = 1e-6, iterations: int = 100, tol: float = 1e-6,
            seed: int = 0, n_init: int = 3) -> "GaussianMixture":
        """EM from k-means initializations (the discriminators' BatchedGMM, one batch), n_init
        restarts keeping the highest likelihood (EM's local optima differ by initialization);
        reg·I (or a (D,) vector) is added to each covariance."""
        fits = [cls._fit_once(x, n_components, reg, iterations, tol, seed + i) for i in range(n_init)]
        return max(fits, key=lambda m: m.log_likelihoods[-1])

    @classmethod
    def _fit_once(cls, x, n_components, reg, iterations, tol, seed) -> "GaussianMixture":
        import torch
        from ..discriminators.gmm import BatchedGMM
        x = np.asarray(x, float)
        if x.ndim != 2 or len(x) < n_components:
            raise ValueError(f"x: expected (N ≥ {n_components}, D) points, got shape {x.shape}")
        gmm = BatchedGMM.fit(x, n_components, iterations=0, reg=reg,
                             generator=torch.Generator().manual_seed(seed))
        log_likelihoods = []
        for _ in range(iterations):
            ll = float(gmm.em_step(x)[0]) * len(x)  # total log-likelihood before the step
            log_likelihoods.append(ll)
            if len(log_likelihoods) > 1 and abs(ll - log_likelihoods[-2]) < tol * abs(ll):
                break
        model = cls(np.exp(gmm.log_weights[0]), gmm.means[0], gmm.covs[0])
        model.log_likelihoods = log_likelihoods
        return model

    def log_prob(self, x) -> np.ndarray:
        return logsumexp(gaussian_log_density(np.asarray(x, float), self.means, self.covs)
                         + np.log(self.priors), axis=1)

    def condition(self, index_in, x_in):
        """Gaussian mixture regression: p(x_out | x_in) for each row of x_in (N, |in|), moment-
        matched to one Gaussian: means (N, |out|), covs (N, |out|, |out|)."""
        i = np.asarray(index_in)
        o = np.setdiff1d(np.arange(self.means.shape[1]), i)
        x_in = np.atleast_2d(np.asarray(x_in, float))
        mu_i, mu_o = self.means[:, i], self.means[:, o]
        S_ii = self.covs[:, i][:, :, i]
        S_oi = self.covs[:, o][:, :, i]
        S_oo = self.covs[:, o][:, :, o]
        log_h = gaussian_log_density(x_in, mu_i, S_ii) + np.log(self.priors)
        h = np.exp(log_h - logsumexp(log_h, axis=1, keepdims=True))  # (N, K)
        gain = np.stack([scipy.linalg.solve(S_ii[k], S_oi[k].T, assume_a="pos").T
                         for k in range(len(self.priors))])  # (K, |o|, |i|)
        cond_mean = mu_o[None] + np.einsum("koi,nki->nko", gain, x_in[:, None] - mu_i[None])
        cond_cov = S_oo - np.einsum("koi,kpi->kop", gain, S_oi)
        mean = np.einsum("nk,nko->no", h, cond_mean)
        diff = cond_mean - mean[:, None]
        cov = np.einsum("nk,kop->nop", h, cond_cov) + np.einsum("nk,nko,nkp->nop", h, diff, diff)
        return mean, cov


def _m_step(x, resp, reg):
    nk = resp.sum(0) + 1e-12
    means = resp.T @ x / nk[:, None]
    covs = np.empty((len(nk), x.shape[1], x.shape[1]))
    for k in range(len(nk)):
        c = x - means[k]
        covs[k] = (resp[:, k, None] * c).T @ c / nk[k] + np.diag(np.broadcast_to(reg, (x.shape[1],)))
    return nk / nk.sum(), means, covs
