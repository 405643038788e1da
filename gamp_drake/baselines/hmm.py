"""Left-right hidden Markov model with full-covariance Gaussian emissions (Baum–Welch in log
space)."""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from .gmm import _m_step, gaussian_log_density


def forward_backward(log_init, trans, log_emission):
    """Forward–backward in log space, batched over sequences: log_emission (N, T, K) →
    log α, log β (N, T, K) and the log-likelihood of each sequence (N,).

    Each step's log-sum-exp over predecessor states is max-shifted and done as a product with
    the transition matrix: log α_t = m + log(exp(log α_{t−1} − m) A) + log e_t.
    """
    log_emission = np.asarray(log_emission, float)
    squeeze = log_emission.ndim == 2
    if squeeze:
        log_emission = log_emission[None]
    N, T, K = log_emission.shape
    log_alpha, log_beta = np.empty((N, T, K)), np.zeros((N, T, K))
    log_alpha[:, 0] = log_init + log_emission[:, 0]
    with np.errstate(divide="ignore"):
        for t in range(1, T):
            m = log_alpha[:, t - 1].max(axis=1, keepdims=True)
            log_alpha[:, t] = m + np.log(np.exp(log_alpha[:, t - 1] - m) @ trans) + log_emission[:, t]
        for t in range(T - 2, -1, -1):
            b = log_emission[:, t + 1] + log_beta[:, t + 1]
            m = b.max(axis=1, keepdims=True)
            log_beta[:, t] = m + np.log(np.exp(b - m) @ trans.T)
    ll = logsumexp(log_alpha[:, -1], axis=1)
    if squeeze:
        return log_alpha[0], log_beta[0], float(ll[0])
    return log_alpha, log_beta, ll


class LeftRightHMM:
    """K states visited in order: transitions i → i or i → i+1, start in state 0."""

    def __init__(self, trans, means, covs):
        self.trans, self.means, self.covs = (np.asarray(a, float) for a in (trans, means, covs))
        self.init = np.eye(len(self.means))[0]

    @classmethod
    def fit(cls, sequences, n_states: int, reg: float = 1e-6, iterations: int = 50,
            tol: float = 1e-6) -> "LeftRightHMM":
        """Baum–Welch on sequences (N, T, D), initialized by cutting time into n_states equal
        segments."""
        x = np.asarray(sequences, float)
        N, T, D = x.shape
        segment = np.minimum((np.arange(T) * n_states) // T, n_states - 1)
        resp = np.eye(n_states)[np.tile(segment, N)]
        _, means, covs = _m_step(x.reshape(-1, D), resp, reg)
        stay = 1.0 - n_states / T
        trans = np.diag(np.full(n_states, stay)) + np.diag(np.full(n_states - 1, 1 - stay), 1)
        trans[-1, -1] = 1.0
        model = cls(trans, means, covs)
        model.log_likelihoods = []
        allowed = trans > 0
        log_init = np.log(np.maximum(model.init, 1e-300))
        for _ in range(iterations):
            log_e = gaussian_log_density(x.reshape(-1, D), model.means, model.covs).reshape(N, T, -1)
            la, lb, lls = forward_backward(log_init, model.trans, log_e)
            ll = float(lls.sum())
            gamma = np.exp(la + lb - lls[:, None, None])
            # Expected transition counts Σ_{n,t} exp(log α_t(i) + log A_ij + log e_{t+1}(j)
            # + log β_{t+1}(j) − log L_n), with each (n, t) term max-shifted before exponentiating.
            a = la[:, :-1]
            b = log_e[:, 1:] + lb[:, 1:]
            ma, mb = a.max(-1, keepdims=True), b.max(-1, keepdims=True)
            w = np.exp(ma[..., 0] + mb[..., 0] - lls[:, None])
            xi_sum = model.trans * np.einsum("nti,ntj,nt->ij", np.exp(a - ma), np.exp(b - mb), w)
            model.log_likelihoods.append(ll)
            trans = np.where(allowed, xi_sum, 0.0)
            model.trans = trans / np.maximum(trans.sum(1, keepdims=True), 1e-300)
            _, model.means, model.covs = _m_step(x.reshape(-1, D), gamma.reshape(-1, n_states), reg)
            if len(model.log_likelihoods) > 1 and abs(ll - model.log_likelihoods[-2]) < tol * abs(ll):
                break
        return model

    def log_likelihood(self, seq) -> float:
        log_e = gaussian_log_density(np.asarray(seq, float), self.means, self.covs)
        return forward_backward(np.log(np.maximum(self.init, 1e-300)), self.trans, log_e)[2]

    def state_sequence(self, n_steps: int) -> np.ndarray:
        """The most likely state at each step over the horizon before any observation:
        argmax_i P(s_t = i), with P(s_t) = P(s_1) Aᵗ⁻¹."""
        p, states = self.init.copy(), np.empty(n_steps, int)
        for t in range(n_steps):
            states[t] = p.argmax()
            p = p @ self.trans
        return states
