"""Compiled reparametrized rollouts of time-independent Gaussian policies (an MLP Gaussian
policy, or a product of MLP experts over affine task spaces) through linear dynamics, with a
hand-written adjoint.

The torch path (`rollout_policy`) builds a graph of ~60 small ops per step; here a step is one
compiled pass: the experts' layers as matrix products over all samples (BLAS), the per-sample
Gaussian algebra (eqs. 3–4: Λ = Σ_p A_pᵀ Σ_p⁻¹ A_p + λI, μ = Λ⁻¹ Σ_p A_pᵀ Σ_p⁻¹ μ_p, u = μ + L⁻ᵀ ε;
or u = μ + S ε for one MLP) in loops, and the linear step. The adjoint runs the steps backwards,
recomputing the per-sample algebra from the stored network outputs, and returns the gradients of
every weight and bias. Matrix exponentials of the symmetric covariance parameters go through a
Jacobi eigendecomposition (exact for 2 × 2 in one rotation) and their adjoint through the
divided differences of exp on the eigenvalues.

Layout: the algebra's arrays (T, N, ·), float64; the layers' (G, T, N, ·) per group of experts
of one shape, in the network's dtype (one batched product per layer and step).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

# ---------------------------------------------------------------------------------------------
# Small symmetric-matrix algebra (d ≤ ~6), on preallocated scratch.


@numba.njit(cache=True)
def _jacobi_eigh(A, Q, lam, W):
    """Eigenvalues lam and eigenvectors Q (columns) of the symmetric A (d, d) by cyclic Jacobi
    rotations; W is scratch (d, d). A is not modified."""
    d = A.shape[0]
    if d == 2:  # one rotation is exact: skip the sweeps' loops and convergence test
        a, b, c = A[0, 0], A[0, 1], A[1, 1]
        t = 0.0
        if b != 0.0:
            theta = (c - a) / (2.0 * b)
            t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
        cs = 1.0 / math.sqrt(t * t + 1.0)
        sn = t * cs
        Q[0, 0], Q[0, 1], Q[1, 0], Q[1, 1] = cs, sn, -sn, cs
        lam[0], lam[1] = a - t * b, c + t * b
        return
    for i in range(d):
        for j in range(d):
            W[i, j] = A[i, j]
            Q[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(50):
        off = 0.0
        scale = 0.0
        for i in range(d):
            scale += W[i, i] * W[i, i]
            for j in range(i + 1, d):
                off += W[i, j] * W[i, j]
        if off <= 1e-32 * (scale + 1e-300):
            break
        for p in range(d):
            for q in range(p + 1, d):
                apq = W[p, q]
                if apq == 0.0:
                    continue
                theta = (W[q, q] - W[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(d):  # W ← Jᵀ W J
                    wkp, wkq = W[k, p], W[k, q]
                    W[k, p] = c * wkp - s * wkq
                    W[k, q] = s * wkp + c * wkq
                for k in range(d):
                    wpk, wqk = W[p, k], W[q, k]
                    W[p, k] = c * wpk - s * wqk
                    W[q, k] = s * wpk + c * wqk
                for k in range(d):
                    qkp, qkq = Q[k, p], Q[k, q]
                    Q[k, p] = c * qkp - s * qkq
                    Q[k, q] = s * qkp + c * qkq
    for i in range(d):
        lam[i] = W[i, i]


@numba.njit(cache=True)
def _expm_from_eigh(Q, lam, scale, out):
    """out = Q diag(exp(scale · λ)) Qᵀ."""
    d = Q.shape[0]
    for i in range(d):
        for j in range(d):
            out[i, j] = 0.0
    for k in range(d):  # Σ_k e^{s λ_k} q_k q_kᵀ: one exponential per eigenvalue
        e = math.exp(scale * lam[k])
        for i in range(d):
            for j in range(i + 1):
                out[i, j] += Q[i, k] * e * Q[j, k]
    for i in range(d):
        for j in range(i):
            out[j, i] = out[i, j]


@numba.njit(cache=True)
def _expm_adjoint(Q, lam, scale, Kbar, Fbar, W):
    """For K = expm(scale · F) with F = Q diag(λ) Qᵀ: Fbar = scale · Q ((Qᵀ K̄ Q) ∘ G) Qᵀ with
    G_ij = (e^{s λ_i} − e^{s λ_j}) / (s λ_i − s λ_j) (e^{s λ_i} on ties), K̄ symmetrized.
    Kbar is overwritten (scratch of the d³ products)."""
    d = Q.shape[0]
    for a in range(d):  # Fbar = sym(K̄) Q
        for j in range(d):
            acc = 0.0
            for b in range(d):
                acc += (Kbar[a, b] + Kbar[b, a]) * Q[b, j]
            Fbar[a, j] = 0.5 * acc
    for i in range(d):  # W = Qᵀ Fbar
        for j in range(d):
            acc = 0.0
            for a in range(d):
                acc += Q[a, i] * Fbar[a, j]
            W[i, j] = acc
    for i in range(d):  # G is symmetric: each pair once
        for j in range(i + 1):
            li, lj = scale * lam[i], scale * lam[j]
            delta = li - lj
            if delta == 0.0:
                g = math.exp(lj)
            else:
                g = math.exp(lj) * math.expm1(delta) / delta
            W[i, j] *= g
            if j < i:
                W[j, i] *= g
    for i in range(d):  # Kbar = W Qᵀ, then Fbar = scale · Q Kbar
        for b in range(d):
            acc = 0.0
            for j in range(d):
                acc += W[i, j] * Q[b, j]
            Kbar[i, b] = acc
    for a in range(d):
        for b in range(d):
            acc = 0.0
            for i in range(d):
                acc += Q[a, i] * Kbar[i, b]
            Fbar[a, b] = scale * acc


@numba.njit(cache=True)
def _cholesky(A, L):
    """Lower Cholesky factor L of the symmetric positive definite A; False if not."""
    d = A.shape[0]
    for j in range(d):
        acc = A[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            return False
        L[j, j] = math.sqrt(acc)
        for i in range(j + 1, d):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    return True


@numba.njit(cache=True)
def _solve_lower(L, b, out):
    """out = L⁻¹ b."""
    d = L.shape[0]
    for i in range(d):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * out[k]
        out[i] = acc / L[i, i]


@numba.njit(cache=True)
def _solve_upper_t(L, b, out):
    """out = L⁻ᵀ b."""
    d = L.shape[0]
    for i in range(d - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, d):
            acc -= L[k, i] * out[k]
        out[i] = acc / L[i, i]


@numba.njit(cache=True)
def _cholesky_adjoint(L, Lbar, Abar, W, V):
    """Ā (symmetric) of A = L Lᵀ from L̄ (lower part used): Ā = ½ sym(L⁻ᵀ Φ(Lᵀ L̄) L⁻¹), Φ the
    lower triangle with a halved diagonal. W, V scratch (d, d)."""
    d = L.shape[0]
    for i in range(d):  # W = Φ(Lᵀ tril(L̄))
        for j in range(d):
            if j > i:
                W[i, j] = 0.0
                continue
            acc = 0.0
            for k in range(i, d):
                acc += L[k, i] * Lbar[k, j]
            W[i, j] = 0.5 * acc if i == j else acc
    # V = L⁻ᵀ W (column by column), then Ā' = V L⁻¹ = (L⁻ᵀ Vᵀ)ᵀ (row by row) into W.
    for j in range(d):
        _solve_upper_t(L, W[:, j], V[:, j])
    for i in range(d):
        _solve_upper_t(L, V[i, :], W[i, :])
    for i in range(d):
        for j in range(d):
            Abar[i, j] = 0.5 * (W[i, j] + W[j, i])


@numba.njit(cache=True)
def _linear_step(A, B, x, u, sigma, eta, out):
    """out = A x + B (u + σ η): the linear dynamics' step under a command and its force noise."""
    for j in range(A.shape[0]):
        acc = 0.0
        for k in range(A.shape[1]):
            acc += A[j, k] * x[k]
        for a in range(B.shape[1]):
            acc += B[j, a] * (u[a] + sigma * eta[a])
        out[j] = acc


@numba.njit(cache=True)
def _costate(A, B, gx, gu, lam_next, last, lam, ubar):
    """λ_t = ∂L/∂ξ_t + Aᵀ λ_{t+1} and ū_t = ∂L/∂u_t + Bᵀ λ_{t+1} (no λ_{t+1} at the last step),
    before the policy's own part of λ_t."""
    n, du = B.shape
    for j in range(n):
        acc = gx[j]
        if not last:
            for k in range(n):
                acc += A[k, j] * lam_next[k]
        lam[j] = acc
    for a in range(du):
        acc = gu[a]
        if not last:
            for j in range(n):
                acc += B[j, a] * lam_next[j]
        ubar[a] = acc


@numba.njit(cache=True)
def _product_sample_adjoint(L, v, mean, ubar, a_vec, rbar, Lbar, Lambar, Wu, Vu):
    """For u = Λ⁻¹ r + L⁻ᵀ ε (Λ = L Lᵀ, mean = Λ⁻¹ r, v = L⁻ᵀ ε): r̄ = Λ⁻¹ ū and Λ̄ = −sym(r̄ μᵀ) +
    the Cholesky adjoint of L̄ = −v (L⁻¹ ū)ᵀ, into rbar and Lambar (a_vec, Lbar, Wu, Vu scratch)."""
    du = L.shape[0]
    _solve_lower(L, ubar, a_vec)
    _solve_upper_t(L, a_vec, rbar)
    for a in range(du):
        for b in range(du):
            Lbar[a, b] = -v[a] * a_vec[b] if b <= a else 0.0
    _cholesky_adjoint(L, Lbar, Lambar, Wu, Vu)
    for a in range(du):
        for b in range(du):
            Lambar[a, b] -= 0.5 * (rbar[a] * mean[b] + mean[a] * rbar[b])


# ---------------------------------------------------------------------------------------------
# Per-sample Gaussian algebra.


@numba.njit(cache=True)
def _entries_matrix(out_row, d, rows, cols, E):
    """The symmetric (expm) or lower-triangular (cholesky) matrix of the head's entries."""
    for i in range(d):
        for j in range(d):
            E[i, j] = 0.0
    for k in range(rows.shape[0]):
        E[rows[k], cols[k]] = out_row[d + k]
        E[cols[k], rows[k]] = out_row[d + k]


@numba.njit(cache=True)
def _expert_precision(out_row, d, rows, cols, expm, oscale, P, E, Q, lam, W, T, Tinv):
    """Precision P = Σ_p⁻¹ of one expert: D⁻¹ expm(−E) D⁻¹, or (S Sᵀ)⁻¹ with S = D T
    (T lower, exp'd diagonal). Leaves the eigendecomposition of E (expm) or T and T⁻¹
    (cholesky) for the adjoint."""
    _entries_matrix(out_row, d, rows, cols, E)
    if expm:
        _jacobi_eigh(E, Q, lam, W)
        _expm_from_eigh(Q, lam, -1.0, P)
        for i in range(d):
            for j in range(d):
                P[i, j] /= oscale[i] * oscale[j]
    else:
        for i in range(d):
            for j in range(d):
                T[i, j] = 0.0 if j > i else (math.exp(E[i, i]) if i == j else E[i, j])
        # T⁻¹ by forward substitution, then P = D⁻¹ T⁻ᵀ T⁻¹ D⁻¹.
        for j in range(d):
            for i in range(d):
                acc = 1.0 if i == j else 0.0
                for k in range(i):
                    acc -= T[i, k] * Tinv[k, j]
                Tinv[i, j] = acc / T[i, i]
        for i in range(d):
            for j in range(d):
                acc = 0.0
                for k in range(d):
                    acc += Tinv[k, i] * Tinv[k, j]
                P[i, j] = acc / (oscale[i] * oscale[j])


@numba.njit(cache=True)
def _expert_precision_adjoint(Pbar, d, expm, oscale, Q, lam, W, T, P, Ebar, out_bar_row, rows, cols, V):
    """dL/d(head entries) of one expert from P̄ (written into out_bar_row[d:]); P its precision."""
    if expm:
        for i in range(d):
            for j in range(d):
                V[i, j] = Pbar[i, j] / (oscale[i] * oscale[j])
        _expm_adjoint(Q, lam, -1.0, V, Ebar, W)
        for k in range(rows.shape[0]):
            r, c = rows[k], cols[k]
            out_bar_row[d + k] = Ebar[r, c] if r == c else Ebar[r, c] + Ebar[c, r]
    else:
        # P = D⁻¹ M D⁻¹ with M = T⁻ᵀ T⁻¹ = (T Tᵀ)⁻¹: M̄ = D⁻¹ P̄ D⁻¹, (T Tᵀ)‾ = −M M̄ M,
        # T̄ = 2 sym((T Tᵀ)‾) T.
        for i in range(d):
            for j in range(d):
                V[i, j] = 0.5 * (Pbar[i, j] + Pbar[j, i]) / (oscale[i] * oscale[j])
        for i in range(d):  # W = M V, with M = D P D
            for j in range(d):
                acc = 0.0
                for k in range(d):
                    acc += P[i, k] * oscale[i] * oscale[k] * V[k, j]
                W[i, j] = acc
        for i in range(d):  # Ebar = −W M  (the Σ̄ of Σ = T Tᵀ)
            for j in range(d):
                acc = 0.0
                for k in range(d):
                    acc += W[i, k] * P[k, j] * oscale[k] * oscale[j]
                Ebar[i, j] = -acc
        for k in range(rows.shape[0]):
            r, c = rows[k], cols[k]
            acc = 0.0
            for a in range(d):
                acc += (Ebar[r, a] + Ebar[a, r]) * T[a, c]
            out_bar_row[d + k] = acc * T[r, c] if r == c else acc


@numba.njit(cache=True)
def _mlp_factor(out_row, d, rows, cols, expm, oscale, S, E, Q, lam, W, K):
    """S = D C: C = chol(expm(E)) (expm) or T with exp'd diagonal (cholesky); Σ = S Sᵀ."""
    _entries_matrix(out_row, d, rows, cols, E)
    if expm:
        _jacobi_eigh(E, Q, lam, W)
        _expm_from_eigh(Q, lam, 1.0, K)
        _cholesky(K, S)
    else:
        for i in range(d):
            for j in range(d):
                S[i, j] = 0.0 if j > i else (math.exp(E[i, i]) if i == j else E[i, j])
    for i in range(d):
        for j in range(d):
            S[i, j] *= oscale[i]


# ---------------------------------------------------------------------------------------------
# The rollout.


@numba.njit(cache=True)
def _inputs(kind, p, X_t, Js, offsets, context, dims, in_mean, in_scale, Zin):
    """The network input of expert p (normalized): [J x + o, J ẋ] (product), J x + o (product
    under velocity control, ξ = x) or [ξ, c] (MLP)."""
    N, n = X_t.shape
    m, s = in_mean[p], in_scale[p]
    if kind == 2:
        dp = dims[p]
        J, o = Js[p], offsets[p]
        for i in range(N):
            for a in range(dp):
                y = o[i, a]
                for j in range(n):
                    y += J[i, a, j] * X_t[i, j]
                Zin[i, a] = (y - m[a]) / s[a]
        return
    if kind == 0:
        c = context.shape[1]
        for i in range(N):
            for j in range(n):
                Zin[i, j] = (X_t[i, j] - m[j]) / s[j]
            for j in range(c):
                Zin[i, n + j] = (context[i, j] - m[n + j]) / s[n + j]
        return
    d = n // 2
    dp = dims[p]
    J, o = Js[p], offsets[p]
    for i in range(N):
        for a in range(dp):
            y = o[i, a]
            yd = 0.0
            for j in range(d):
                y += J[i, a, j] * X_t[i, j]
                yd += J[i, a, j] * X_t[i, d + j]
            Zin[i, a] = (y - m[a]) / s[a]
            Zin[i, dp + a] = (yd - m[dp + a]) / s[dp + a]


@numba.njit(cache=True)
def _inputs_all(kind, t, X, Js, offsets, context, dims, in_mean, in_scale, Zins):
    """Every expert's input at step t into Zins[p][t] (one call per step, not one per expert)."""
    for p in range(len(Zins)):
        _inputs(kind, p, X[t], Js, offsets, context, dims, in_mean, in_scale, Zins[p][t])


@numba.njit(cache=True)
def _expert_scratch(dims):
    """The largest expert width and the per-expert scratch of a factorization that the adjoint
    does not read (_sample_factors keeps the rest): E and T⁻¹, (P, dmax, dmax)."""
    P = len(dims)
    dmax = 1
    for p in range(P):
        dmax = max(dmax, dims[p])
    return dmax, np.empty((P, dmax, dmax)), np.empty((P, dmax, dmax))


def _sample_factors(T, N, dims, du):
    """Storage of each sample's factorization, per step, that the forward leaves for the adjoint
    (which would otherwise refactorize): the experts' precisions P_p, eigenvectors and eigenvalues
    of expm's E_p (or cholesky's T_p), L (a product's chol(Λ); one MLP's noise factor S), and a
    product's mean and v = L⁻ᵀ ε."""
    P, dmax = len(dims), max(1, int(max(dims)))
    return (np.empty((T, N, P, dmax, dmax)), np.empty((T, N, P, dmax, dmax)), np.empty((T, N, P, dmax)),
            np.empty((T, N, P, dmax, dmax)), np.empty((T, N, du, du)), np.empty((T, N, du)), np.empty((T, N, du)))


@numba.njit(cache=True)
def _fused_product(t, i, out_scale, dims, expm_flags, rows, cols, Js, control_scale, prior_precision, eps, Outs,
                   Ps, Es, Qs, lams, Ts, Tis, W, PA, Lam, L, r, mean, v, tmp):
    """Sample i at step t of a product: each expert's precision P_p into Ps[p] (its
    factorization into Es, Qs, lams or Ts, Tis, for the adjoint), Λ = Σ A_pᵀ P_p A_p + λI,
    r = Σ A_pᵀ P_p μ_p, L = chol(Λ), mean = Λ⁻¹ r, v = L⁻ᵀ ε. False if Λ is not positive definite."""
    du = Lam.shape[0]
    for a in range(du):
        r[a] = 0.0
        for b in range(du):
            Lam[a, b] = prior_precision if a == b else 0.0
    for p in range(len(dims)):
        dp = dims[p]
        out_row = Outs[p][t, i]
        Pp = Ps[p, :dp, :dp]
        _expert_precision(out_row, dp, rows[p], cols[p], expm_flags[p], out_scale[p], Pp, Es[p, :dp, :dp],
                          Qs[p, :dp, :dp], lams[p, :dp], W[:dp, :dp], Ts[p, :dp, :dp], Tis[p, :dp, :dp])
        J = Js[p][i]
        for a in range(dp):  # PA = P_p A_p, A_p = scale · J_p
            for b in range(du):
                acc = 0.0
                for k in range(dp):
                    acc += Pp[a, k] * J[k, b]
                PA[a, b] = control_scale * acc
        for a in range(du):
            for b in range(du):
                acc = 0.0
                for k in range(dp):
                    acc += control_scale * J[k, a] * PA[k, b]
                Lam[a, b] += acc
            acc = 0.0
            for k in range(dp):
                acc += PA[k, a] * out_scale[p][k] * out_row[k]
            r[a] += acc
    if not _cholesky(Lam, L):
        return False
    _solve_lower(L, r, tmp)
    _solve_upper_t(L, tmp, mean)
    for a in range(du):
        tmp[a] = eps[t, i, a]
    _solve_upper_t(L, tmp, v)
    return True


@numba.njit(cache=True)
def _step_forward(t, kind, out_scale, dims, expm_flags, rows, cols, Js, control_scale, prior_precision,
                  A, B, eps, eta, sigma, X, U, Outs, factors):
    """From the experts' head outputs at step t: U[t] (the policy's sample with ε_t) and
    X[t+1] = A X[t] + B (U[t] + σ η_t). Each sample's factorization goes into factors
    (_sample_factors) for the adjoint. False if a precision is not positive definite."""
    T, N, du = eps.shape
    dmax, Es, Tis = _expert_scratch(dims)
    W, K = np.empty((dmax, dmax)), np.empty((dmax, dmax))
    Lam = np.empty((du, du))
    r, tmp = np.empty(du), np.empty(du)
    PA = np.empty((dmax, du))
    FP, FQ, Flam, FT, FL, Fmean, Fv = factors
    for i in range(N):
        if kind == 0:
            out_row = Outs[0][t, i]
            L = FL[t, i]
            _mlp_factor(out_row, du, rows[0], cols[0], expm_flags[0], out_scale[0], L, Es[0, :du, :du],
                        FQ[t, i, 0, :du, :du], Flam[t, i, 0, :du], W[:du, :du], K[:du, :du])
            for a in range(du):
                acc = out_scale[0][a] * out_row[a]
                for b in range(a + 1):
                    acc += L[a, b] * eps[t, i, b]
                U[t, i, a] = acc
            continue
        if not _fused_product(t, i, out_scale, dims, expm_flags, rows, cols, Js, control_scale, prior_precision,
                              eps, Outs, FP[t, i], Es, FQ[t, i], Flam[t, i], FT[t, i], Tis, W, PA, Lam, FL[t, i],
                              r, Fmean[t, i], Fv[t, i], tmp):
            return False
        for a in range(du):
            U[t, i, a] = Fmean[t, i, a] + Fv[t, i, a]
    if t + 1 < T:
        for i in range(N):
            _linear_step(A, B, X[t, i], U[t, i], sigma[i], eta[t, i], X[t + 1, i])
    return True


@numba.njit(cache=True)
def _step_backward(t, kind, out_scale, dims, expm_flags, rows, cols, Js, control_scale, prior_precision,
                   A, B, eps, GX, GU, lam_next, Outs, factors, out_bars, lam_t):
    """The adjoint of step t's algebra: dL/d(head outputs) of each expert into out_bars[p][t] (N, m_p),
    from ū_t = dL/dU[t] + Bᵀ λ_{t+1}; lam_t = dL/dX[t] + Aᵀ λ_{t+1} (the networks' part is added
    by _add_input_adjoint)."""
    T, N, du = eps.shape
    P = len(dims)
    dmax = factors[0].shape[-1]
    W, V, K = np.empty((dmax, dmax)), np.empty((dmax, dmax)), np.empty((dmax, dmax))
    Pbar, Ebar = np.empty((dmax, dmax)), np.empty((dmax, dmax))
    Lbar = np.empty((du, du))
    Lambar, Wu, Vu = np.empty((du, du)), np.empty((du, du)), np.empty((du, du))
    rbar, a_vec, ubar = np.empty(du), np.empty(du), np.empty(du)
    Ar, PAr = np.empty(dmax), np.empty(dmax)
    FP, FQ, Flam, FT, FL, Fmean, Fv = factors
    last = t + 1 >= T
    for i in range(N):
        _costate(A, B, GX[t, i], GU[t, i], lam_next[i], last, lam_t[i], ubar)
        if kind == 0:  # the factor S = L of Σ and expm's eigendecomposition, as the forward left them
            out_row = Outs[0][t, i]
            ob = out_bars[0][t, i]
            L, Q, lam_ = FL[t, i], FQ[t, i, 0, :du, :du], Flam[t, i, 0, :du]
            for a in range(du):
                ob[a] = out_scale[0][a] * ubar[a]
                for b in range(du):  # C̄ = D S̄ with S̄ = ū εᵀ (lower)
                    Lbar[a, b] = out_scale[0][a] * ubar[a] * eps[t, i, b] if b <= a else 0.0
            if expm_flags[0]:
                for a in range(du):  # C = D⁻¹ S
                    for b in range(du):
                        Wu[a, b] = L[a, b] / out_scale[0][a]
                _cholesky_adjoint(Wu, Lbar, Lambar, Vu, K[:du, :du])
                _expm_adjoint(Q, lam_, 1.0, Lambar, Ebar[:du, :du], W[:du, :du])
                for k in range(rows[0].shape[0]):
                    rr, cc = rows[0][k], cols[0][k]
                    ob[du + k] = Ebar[rr, cc] if rr == cc else Ebar[rr, cc] + Ebar[cc, rr]
            else:
                for k in range(rows[0].shape[0]):
                    rr, cc = rows[0][k], cols[0][k]
                    ob[du + k] = Lbar[rr, cc] * L[rr, cc] / out_scale[0][rr] if rr == cc else Lbar[rr, cc]
            continue
        # The product: each expert's precision and the fused Gaussian, as the forward left them.
        _product_sample_adjoint(FL[t, i], Fv[t, i], Fmean[t, i], ubar, a_vec, rbar, Lbar, Lambar, Wu, Vu)
        for p in range(P):
            dp = dims[p]
            out_row = Outs[p][t, i]
            ob = out_bars[p][t, i]
            J = Js[p][i]
            for a in range(dp):  # A r̄ and P A r̄ (A = scale · J)
                acc = 0.0
                for b in range(du):
                    acc += control_scale * J[a, b] * rbar[b]
                Ar[a] = acc
            for a in range(dp):
                acc = 0.0
                for k in range(dp):
                    acc += FP[t, i, p, a, k] * Ar[k]
                PAr[a] = acc
                ob[a] = out_scale[p][a] * PAr[a]
            for a in range(dp):  # P̄ = A Λ̄ Aᵀ + sym((A r̄) μ_pᵀ)
                for b in range(dp):
                    acc = 0.0
                    for k in range(du):
                        for l in range(du):
                            acc += J[a, k] * Lambar[k, l] * J[b, l]
                    mu_a = out_scale[p][a] * out_row[a]
                    mu_b = out_scale[p][b] * out_row[b]
                    Pbar[a, b] = control_scale * control_scale * acc + 0.5 * (Ar[a] * mu_b + mu_a * Ar[b])
            _expert_precision_adjoint(Pbar[:dp, :dp], dp, expm_flags[p], out_scale[p], FQ[t, i, p, :dp, :dp],
                                      Flam[t, i, p, :dp], W[:dp, :dp], FT[t, i, p, :dp, :dp], FP[t, i, p, :dp, :dp],
                                      Ebar[:dp, :dp], ob, rows[p], cols[p], V[:dp, :dp])


@numba.njit(cache=True)
def _add_input_adjoint(kind, p, dims, in_scale, Js, zbar, lam_t):
    """lam_t += dL/dX[t] through expert p's (normalized) input, from dL/d(input) zbar (N, in_p)."""
    N, n = lam_t.shape
    s = in_scale[p]
    if kind == 0:
        for i in range(N):
            for j in range(n):
                lam_t[i, j] += zbar[i, j] / s[j]
        return
    if kind == 2:
        dp = dims[p]
        J = Js[p]
        for i in range(N):
            for a in range(dp):
                gy = zbar[i, a] / s[a]
                for j in range(n):
                    lam_t[i, j] += J[i, a, j] * gy
        return
    d = n // 2
    dp = dims[p]
    J = Js[p]
    for i in range(N):
        for a in range(dp):
            gy = zbar[i, a] / s[a]
            gyd = zbar[i, dp + a] / s[dp + a]
            for j in range(d):
                lam_t[i, j] += J[i, a, j] * gy
                lam_t[i, d + j] += J[i, a, j] * gyd


@numba.njit(cache=True)
def _input_adjoints_all(kind, dims, in_scale, Js, zbars, lam_t):
    """lam_t += dL/dX[t] through every expert's input, from zbars[p] (N, in_p)."""
    for p in range(len(zbars)):
        _add_input_adjoint(kind, p, dims, in_scale, Js, zbars[p], lam_t)


# ---------------------------------------------------------------------------------------------
# The torch side.


def _affine_map_types():
    from ..taskspaces.maps import FixedFrameMap, IdentityMap, ObjectFrameMap
    return (IdentityMap, FixedFrameMap, ObjectFrameMap)


def _experts_of(policy):
    """(kind, experts) of a policy the compiled rollout runs, or None. kind: 0 an MLP policy,
    1 a product over [x, ẋ] (acceleration or force control), 2 a product under velocity control."""
    from ..policies import MLPGaussianPolicy, ProductOfPolicies
    if isinstance(policy, MLPGaussianPolicy):
        return 0, [policy]
    if isinstance(policy, ProductOfPolicies) and all(isinstance(e, MLPGaussianPolicy) for e in policy.experts) \
            and all(type(m) in _affine_map_types() for m in policy.task_maps):
        return (2 if policy.control == "velocity" else 1), list(policy.experts)
    return None


def compiled_rollout_supports(policy, dynamics) -> bool:
    """Whether rollout_compiled runs this policy on these dynamics: an MLPGaussianPolicy, or a
    ProductOfPolicies of MLP experts over identity, fixed-frame and object-frame maps; dynamics
    with constant A, B (double or simple integrator)."""
    return _experts_of(policy) is not None and hasattr(dynamics, "A") and hasattr(dynamics, "B")


class _PolicyArrays:
    """The policy's normalizations and covariance layout as numpy, its layers stacked per group
    of experts (`layers`, copied at each call), and its parameters in a fixed order for the
    gradients."""

    def __init__(self, policy, network_precision: str = "float64"):
        self.kind, experts = _experts_of(policy)
        self.network_dtype = np.dtype(network_precision)
        self.parameters, self._linears = [], []
        for expert in experts:
            linears = [m for m in expert.body if isinstance(m, torch.nn.Linear)] + [expert.head]
            self._linears.append(linears)
            for layer in linears:
                self.parameters += [layer.weight, layer.bias]
        self.in_mean = tuple(e.input_mean.numpy() for e in experts)
        self.in_scale = tuple(e.input_scale.numpy() for e in experts)
        self.out_scale = tuple(e.output_scale.numpy() for e in experts)
        self.dims = np.array([e.control_dim for e in experts], dtype=np.int64)
        self.expm = np.array([e.covariance == "expm" for e in experts])
        self.rows = tuple(np.ascontiguousarray(e._tril[0].numpy()) for e in experts)
        self.cols = tuple(np.ascontiguousarray(e._tril[1].numpy()) for e in experts)
        self.widths = [(e.input_mean.shape[0], e.control_dim + e._tril.shape[1]) for e in experts]
        self.hidden = [tuple(e.hidden) for e in experts]
        # float32: experts of the same layer shapes run as one batched product per layer (one call,
        # not one per expert). float64 keeps one product per expert, where batched products measured
        # slower (docs/design.md). Members in expert order.
        shapes = [(w, h) for w, h in zip(self.widths, self.hidden)]
        if self.network_dtype == np.float64:
            self.groups = [[p] for p in range(len(shapes))]
        else:
            self.groups = [[p for p, s in enumerate(shapes) if s == shape] for shape in dict.fromkeys(shapes)]
        if self.kind in (1, 2):
            self.maps = policy.task_maps
            self.control_scale = 1.0 / policy.mass if policy.control == "force" else 1.0
            self.prior_precision = float(policy.prior_precision)
        else:
            self.maps, self.control_scale, self.prior_precision = None, 1.0, 0.0
        self.context_dim = policy.context_dim

    def layers(self):
        """Per group of experts (`groups`), [(W (G, out, in), Wᵀ (G, in, out) contiguous, b (G, 1, out))]
        of its layers stacked over the members, as torch tensors of network_dtype."""
        dtype = getattr(torch, self.network_dtype.name)
        out = []
        for members in self.groups:
            entries = []
            for l in range(len(self._linears[members[0]])):
                W = torch.stack([self._linears[p][l].weight.detach() for p in members]).to(dtype)
                b = torch.stack([self._linears[p][l].bias.detach() for p in members]).to(dtype)
                entries.append((W, W.transpose(1, 2).contiguous(), b.unsqueeze(1)))
            out.append(entries)
        return out

    def affine_maps(self, context, N: int, d: int):
        """Per-sample (J_p (N, d_p, d), offset_p (N, d_p)) of the product's affine maps."""
        if self.kind == 0:
            return (np.zeros((N, 1, 1)),), (np.zeros((N, 1)),)
        ctx = None if context is None else torch.as_tensor(context, dtype=torch.float64).expand(N, -1)
        zero = torch.zeros((N, d), dtype=torch.float64)
        Js = tuple(np.ascontiguousarray(m.jacobian(zero, ctx).numpy()) for m in self.maps)
        offsets = tuple(np.ascontiguousarray(m(zero, ctx).numpy()) for m in self.maps)
        return Js, offsets


@numba.njit(cache=True)
def _times_tanh_derivative(delta, h, t):
    """delta[:, t] *= 1 − h[:, t]² (tanh' at the layer's output h), in place; (G, T, N, M) C-contiguous
    arrays (a strided (G, N, M) view would not vectorize)."""
    G, _, N, M = delta.shape
    for g in range(G):
        for i in range(N):
            for j in range(M):
                delta[g, t, i, j] *= 1.0 - h[g, t, i, j] * h[g, t, i, j]


def _steps(array):
    """Torch views of array[:, t] (G, T, …) for every step, made in one call: the layers run
    through torch's BLAS (MKL: faster than numpy's at these sizes) on the numba kernels' numpy
    arrays, and a per-step torch.from_numpy costs as much as a small product's overhead. Each
    member's (T, …) block stays contiguous for the kernels; the step views are strided batches."""
    return torch.from_numpy(array).unbind(1)


class _CompiledRollout(torch.autograd.Function):
    """One call for the whole rollout: per step, each group of experts' layers as one batched
    BLAS product over all samples and torch's vectorized tanh (numba's scalar tanh costs 10× more),
    and the compiled per-sample algebra; backwards, the compiled adjoint of that algebra and the
    layers' products."""

    @staticmethod
    def forward(ctx, arrays, dynamics, xi0, eps, eta, sigma, context, *parameters):
        T, N, du = eps.shape
        n = dynamics.A.shape[0]
        A, B = np.ascontiguousarray(dynamics.A, float), np.ascontiguousarray(dynamics.B, float)
        dtype = arrays.network_dtype
        layers = arrays.layers()  # per group: [(W, Wᵀ, b)]
        Js, offsets = arrays.affine_maps(context, N, n if arrays.kind == 2 else n // 2)
        c = (np.ascontiguousarray(np.broadcast_to(np.asarray(context, float), (N, arrays.context_dim)))
             if arrays.kind == 0 and context is not None else np.zeros((N, 0)))
        groups = arrays.groups
        # Per group (G members, one shape): inputs, hidden outputs and heads as (G, T, N, ·); the
        # heads in float64 for the algebra (written through a network_dtype buffer otherwise).
        width = lambda g: arrays.widths[groups[g][0]]
        Zin = [np.empty((len(ps), T, N, width(g)[0]), dtype) for g, ps in enumerate(groups)]
        H = [[np.empty((len(ps), T, N, h), dtype) for h in arrays.hidden[ps[0]]] for ps in groups]
        Out = [np.empty((len(ps), T, N, width(g)[1])) for g, ps in enumerate(groups)]
        same_dtype = dtype == np.float64
        heads = [None if same_dtype else torch.empty((len(ps), N, width(g)[1]), dtype=getattr(torch, dtype.name))
                 for g, ps in enumerate(groups)]
        # (group, index in the group) of each expert, in expert order
        member = [gj for _, gj in sorted((p, (g, j)) for g, ps in enumerate(groups) for j, p in enumerate(ps))]
        Outs = tuple(Out[g][j] for g, j in member)  # per expert (T, N, m)
        Zins = tuple(Zin[g][j] for g, j in member)
        in_steps = [_steps(a) for a in Zin]
        H_steps = [[_steps(a) for a in Hg] for Hg in H]
        out_steps = [_steps(a) for a in Out]
        X, U = np.empty((T, N, n)), np.empty((T, N, du))
        X[0] = xi0
        factors = _sample_factors(T, N, arrays.dims, du)
        ok = True
        for t in range(T):
            _inputs_all(arrays.kind, t, X, Js, offsets, c, arrays.dims, arrays.in_mean, arrays.in_scale, Zins)
            for g, group in enumerate(layers):
                h = in_steps[g][t]
                for l, (_, WT, bias) in enumerate(group[:-1]):
                    out = H_steps[g][l][t]
                    torch.baddbmm(bias, h, WT, out=out)
                    out.tanh_()
                    h = out
                _, WT, bias = group[-1]
                if same_dtype:
                    torch.baddbmm(bias, h, WT, out=out_steps[g][t])
                else:
                    out_steps[g][t].copy_(torch.baddbmm(bias, h, WT, out=heads[g]))
            if not _step_forward(t, arrays.kind, arrays.out_scale, arrays.dims, arrays.expm, arrays.rows, arrays.cols,
                                 Js, arrays.control_scale, arrays.prior_precision, A, B, eps, eta, sigma, X, U, Outs,
                                 factors):
                ok = False
                break
        if not ok:  # a non-finite network: the trainer rejects the step
            X[:], U[:] = np.nan, np.nan
        ctx.saved = (arrays, layers, A, B, Js, eps, H, Outs, Zin, factors, member)
        return torch.from_numpy(X), torch.from_numpy(U)

    @staticmethod
    def backward(ctx, grad_states, grad_commands):
        arrays, layers, A, B, Js, eps, H, Outs, Zin, factors, member = ctx.saved
        T, N, du = eps.shape
        n = A.shape[0]
        GX = np.ascontiguousarray(grad_states.numpy()) if grad_states is not None else np.zeros((T, N, n))
        GU = np.ascontiguousarray(grad_commands.numpy()) if grad_commands is not None else np.zeros((T, N, du))
        # dL/d(pre-activation) of every layer at every step, kept for one weight-gradient product
        # per layer over all steps and samples at the end (one large GEMM instead of T small ones).
        dtype = arrays.network_dtype
        deltas = [[np.empty((W.shape[0], T, N, W.shape[1]), dtype) for W, _, _ in group] for group in layers]
        delta_steps = [[_steps(a) for a in group] for group in deltas]
        # The algebra's adjoint writes each expert's head gradient straight into its deltas.
        head_deltas = tuple(deltas[g][-1][j] for g, j in member)
        zbars = [np.empty((group[0][0].shape[0], N, group[0][0].shape[2]), dtype) for group in layers]
        zbars_t = [torch.from_numpy(z) for z in zbars]
        expert_zbars = tuple(zbars[g][j] for g, j in member)
        lam_next, lam_t = np.zeros((N, n)), np.empty((N, n))
        for t in range(T - 1, -1, -1):
            _step_backward(t, arrays.kind, arrays.out_scale, arrays.dims, arrays.expm, arrays.rows, arrays.cols, Js,
                           arrays.control_scale, arrays.prior_precision, A, B, eps, GX, GU, lam_next, Outs,
                           factors, head_deltas, lam_t)
            for g, group in enumerate(layers):
                for l in range(len(group) - 1, 0, -1):  # into the layer below, times tanh' there
                    torch.bmm(delta_steps[g][l][t], group[l][0], out=delta_steps[g][l - 1][t])
                    _times_tanh_derivative(deltas[g][l - 1], H[g][l - 1], t)
                torch.bmm(delta_steps[g][0][t], group[0][0], out=zbars_t[g])
            _input_adjoints_all(arrays.kind, arrays.dims, arrays.in_scale, Js, expert_zbars, lam_t)
            lam_next, lam_t = lam_t, lam_next
        grads = {}
        for g, group in enumerate(layers):
            for l in range(len(group)):
                below = Zin[g] if l == 0 else H[g][l - 1]
                for j, p in enumerate(arrays.groups[g]):  # per member: 2-D products take δᵀ as a transposed view
                    delta_t = torch.from_numpy(deltas[g][l][j].reshape(T * N, -1)).T
                    grad_W = delta_t @ torch.from_numpy(below[j].reshape(T * N, -1))
                    grad_b = torch.mv(delta_t, torch.ones(T * N, dtype=delta_t.dtype))  # one BLAS pass, like grad_W
                    grads[p, l] = (grad_W.to(torch.float64), grad_b.to(torch.float64))
        flat = []
        for p in range(len(arrays.widths)):  # the parameters' order: per expert, per layer, weight then bias
            for l in range(len(layers[member[p][0]])):
                flat += list(grads[p, l])
        return (None,) * 7 + tuple(flat)


NETWORK_PRECISIONS = ("float64", "float32")


def rollout_compiled(policy, dynamics, xi0, policy_noise, force_noise_std, force_noise, context=None,
                     network_precision: str = "float64"):
    """The compiled twin of rollout_policy for the policies compiled_rollout_supports: states
    (T, N, n) and commands (T, N, d_u) from xi0 (N, n), noise (T, N, d_u), force_noise_std
    (N,), context (N, c), (c,) or None; differentiable in the policy's weights and biases.
    network_precision: the floating-point type of the experts' layers, forwards and backwards
    ("float32" halves the cost of their matrix products and tanh, the weights' and biases'
    gradients included, which are cast to float64 at the end; the Gaussian algebra, the dynamics
    and the costates stay float64)."""
    if network_precision not in NETWORK_PRECISIONS:
        raise ValueError(f"network_precision: expected one of {NETWORK_PRECISIONS}, got {network_precision!r}")
    arrays = _PolicyArrays(policy, network_precision)
    to_numpy = lambda x: np.ascontiguousarray(torch.as_tensor(x, dtype=torch.float64).detach().numpy())
    ctx = None if context is None else to_numpy(context)
    return _CompiledRollout.apply(arrays, dynamics, to_numpy(xi0), to_numpy(policy_noise), to_numpy(force_noise),
                                  to_numpy(force_noise_std), ctx, *arrays.parameters)
