"""Compiled reparametrized rollouts of time-independent Gaussian policies (an MLP Gaussian
policy, or a product of MLP experts over affine task spaces) through linear dynamics, with a
hand-written adjoint.

The torch path (`rollout_policy`) builds a graph of ~60 small ops per step; here the whole rollout
is one compiled call (and its adjoint another): per step the experts' layers as matrix products
over all samples (BLAS's gemm called from inside the kernel, dynamics.native), the Gaussian
algebra of every sample (eqs. 3–4: Λ = Σ_p A_pᵀ Σ_p⁻¹ A_p + λI, μ = Λ⁻¹ Σ_p A_pᵀ Σ_p⁻¹ μ_p,
u = μ + L⁻ᵀ ε; or u = μ + S ε for one MLP) in loops vectorized over the samples, and the linear
step. The adjoint runs the steps backwards from the factorizations the forward stored and
returns the gradients of every weight and bias. Matrix exponentials of the symmetric covariance parameters go through a
Jacobi eigendecomposition (exact for 2 × 2 in one rotation) and their adjoint through the
divided differences of exp on the eigenvalues.

Layout: the algebra's arrays float64 with the samples last, (·, N) per step; the layers' weights,
outputs and gradients packed in flat arrays of the network's dtype with a table of offsets, so that
the kernels compile once per dtype and number of experts, whatever the networks' shapes. The
per-sample helpers below (one sample's Cholesky factor, solves, costate) serve the kinematic
rollout, whose samples each run their own chain.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from . import native
from .native import bias_tanh, gemm

# ---------------------------------------------------------------------------------------------
# One sample's small symmetric-matrix algebra (d ≤ ~7), on preallocated scratch.


@numba.njit(cache=True, error_model="numpy")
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


@numba.njit(cache=True, error_model="numpy")
def _solve_lower(L, b, out):
    """out = L⁻¹ b."""
    d = L.shape[0]
    for i in range(d):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * out[k]
        out[i] = acc / L[i, i]


@numba.njit(cache=True, error_model="numpy")
def _solve_upper_t(L, b, out):
    """out = L⁻ᵀ b."""
    d = L.shape[0]
    for i in range(d - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, d):
            acc -= L[k, i] * out[k]
        out[i] = acc / L[i, i]


@numba.njit(cache=True, error_model="numpy")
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


@numba.njit(cache=True, error_model="numpy")
def _linear_step(A, B, x, u, sigma, eta, out):
    """out = A x + B (u + σ η): the linear dynamics' step under a command and its force noise."""
    for j in range(A.shape[0]):
        acc = 0.0
        for k in range(A.shape[1]):
            acc += A[j, k] * x[k]
        for a in range(B.shape[1]):
            acc += B[j, a] * (u[a] + sigma * eta[a])
        out[j] = acc


@numba.njit(cache=True, error_model="numpy")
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


@numba.njit(cache=True, error_model="numpy")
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
# The same algebra over all samples at once: arrays (d, d, N) and (d, N), the sample index last
# and innermost in every loop, so that the loops vectorize. One sample's 2 × 2 algebra is a chain
# of divisions, square roots and exponentials, each waiting on the one before; N of them side by
# side are not.

# fastmath without the finite-values flags, and numpy's division (x/0 is ±inf or NaN, not an
# exception, and the loops keep no test per division that would stop them vectorizing): a
# non-finite network must show as non-finite states, for the trainers to reject the step.
FAST = {"nsz", "contract", "reassoc"}


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _rotation_batch(W, p, q, c, s):
    """The Jacobi rotation (c, s) per sample that zeroes W[p, q] of the symmetric W (d, d, N)."""
    for i in range(W.shape[2]):
        apq = W[p, q, i]
        nonzero = apq != 0.0
        theta = (W[q, q, i] - W[p, p, i]) / (2.0 * (apq if nonzero else 1.0))
        t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
        t = t if nonzero else 0.0
        c[i] = 1.0 / math.sqrt(t * t + 1.0)
        s[i] = t * c[i]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _rotate_pair(x, y, c, s):
    """(x, y) ← (c x − s y, s x + c y) for two rows or columns x, y (d, N) of a batch of matrices."""
    for k in range(x.shape[0]):
        for i in range(x.shape[1]):
            xk, yk = x[k, i], y[k, i]
            x[k, i] = c[i] * xk - s[i] * yk
            y[k, i] = s[i] * xk + c[i] * yk


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _eigh_batch(A, Q, lam, W, c, s):
    """Eigenvalues lam (d, N) and eigenvectors Q (d, d, N) (columns) of the symmetric A (d, d, N)
    by cyclic Jacobi rotations, exact in one rotation for d = 2; W (d, d, N), c and s (N,)
    scratch. A is not modified."""
    d, N = A.shape[0], A.shape[2]
    for a in range(d):
        for b in range(d):
            for i in range(N):
                W[a, b, i] = A[a, b, i]
                Q[a, b, i] = 1.0 if a == b else 0.0
    for sweep in range(0 if d < 2 else 1 if d == 2 else 50):
        if d > 2:
            converged = True
            for i in range(N):
                off, scale = 0.0, 0.0
                for a in range(d):
                    scale += W[a, a, i] * W[a, a, i]
                    for b in range(a + 1, d):
                        off += W[a, b, i] * W[a, b, i]
                if off > 1e-32 * (scale + 1e-300):  # a NaN sample counts as converged: it stays NaN
                    converged = False
            if converged:
                break
        for p in range(d):
            for q in range(p + 1, d):
                _rotation_batch(W, p, q, c, s)
                _rotate_pair(W[:, p], W[:, q], c, s)  # W ← Jᵀ W J, Q ← Q J
                _rotate_pair(W[p], W[q], c, s)
                _rotate_pair(Q[:, p], Q[:, q], c, s)
    for a in range(d):
        for i in range(N):
            lam[a, i] = W[a, a, i]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _expm_from_eigh_batch(Q, lam, scale, out, e):
    """out = Q diag(exp(scale · λ)) Qᵀ per sample; e (N,) scratch."""
    d, N = lam.shape
    for a in range(d):
        for b in range(a + 1):
            for i in range(N):
                out[a, b, i] = 0.0
    for k in range(d):  # Σ_k e^{s λ_k} q_k q_kᵀ: one exponential per eigenvalue
        for i in range(N):
            e[i] = math.exp(scale * lam[k, i])
        for a in range(d):
            for b in range(a + 1):
                for i in range(N):
                    out[a, b, i] += Q[a, k, i] * e[i] * Q[b, k, i]
    for a in range(d):
        for b in range(a):
            for i in range(N):
                out[b, a, i] = out[a, b, i]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _matmul_batch(A, B, out, transpose_a=False, transpose_b=False):
    """out = op(A) op(B) per sample (op: the transpose where asked)."""
    rows, cols, N = out.shape
    inner = A.shape[0] if transpose_a else A.shape[1]
    for r in range(rows):
        for c in range(cols):
            for i in range(N):
                out[r, c, i] = 0.0
            for k in range(inner):
                # one loop per layout: a test inside the loop over samples would keep it scalar
                if transpose_a and transpose_b:
                    for i in range(N):
                        out[r, c, i] += A[k, r, i] * B[c, k, i]
                elif transpose_a:
                    for i in range(N):
                        out[r, c, i] += A[k, r, i] * B[k, c, i]
                elif transpose_b:
                    for i in range(N):
                        out[r, c, i] += A[r, k, i] * B[c, k, i]
                else:
                    for i in range(N):
                        out[r, c, i] += A[r, k, i] * B[k, c, i]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _expm_adjoint_batch(Q, lam, scale, Kbar, Fbar, W, g):
    """For K = expm(scale · F) with F = Q diag(λ) Qᵀ: Fbar = scale · Q ((Qᵀ sym(K̄) Q) ∘ G) Qᵀ with
    G_ij = (e^{s λ_i} − e^{s λ_j}) / (s λ_i − s λ_j) (e^{s λ_i} on ties), per sample. Kbar is
    overwritten; W (d, d, N) and g (N,) scratch."""
    d, N = lam.shape
    for a in range(d):
        for b in range(a + 1):
            for i in range(N):
                sym = 0.5 * (Kbar[a, b, i] + Kbar[b, a, i])
                Kbar[a, b, i] = sym
                Kbar[b, a, i] = sym
    _matmul_batch(Kbar, Q, Fbar)
    _matmul_batch(Q, Fbar, W, transpose_a=True)  # W = Qᵀ sym(K̄) Q
    for r in range(d):  # G is symmetric: each pair once
        for j in range(r + 1):
            for i in range(N):
                # e^{max} (1 − e^{−δ}) / δ with δ = |Δ| ≥ 0: no overflow beyond e^{max} itself
                lr, lj = scale * lam[r, i], scale * lam[j, i]
                delta = abs(lr - lj)
                tie = delta == 0.0
                g[i] = math.exp(max(lr, lj)) * (1.0 if tie else -math.expm1(-delta) / (delta if not tie else 1.0))
                W[r, j, i] *= g[i]
            if j < r:
                for i in range(N):
                    W[j, r, i] *= g[i]
    _matmul_batch(W, Q, Kbar, transpose_b=True)
    _matmul_batch(Q, Kbar, Fbar)
    for a in range(d):
        for b in range(d):
            for i in range(N):
                Fbar[a, b, i] *= scale


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _cholesky_batch(A, L):
    """Lower Cholesky factors L (d, d, N) of the symmetric positive definite A (d, d, N); False if
    one is not."""
    d, N = A.shape[0], A.shape[2]
    bad = 0
    for j in range(d):
        for r in range(j, d):  # A[r, j] − Σ_k L[r, k] L[j, k], the diagonal first
            for i in range(N):
                L[r, j, i] = A[r, j, i]
            for k in range(j):
                for i in range(N):
                    L[r, j, i] -= L[r, k, i] * L[j, k, i]
            if r == j:
                for i in range(N):
                    bad += 0 if L[j, j, i] > 0.0 else 1
                    L[j, j, i] = math.sqrt(L[j, j, i])
            else:
                for i in range(N):
                    L[r, j, i] /= L[j, j, i]
        for r in range(j):
            for i in range(N):
                L[r, j, i] = 0.0
    return bad == 0


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _solve_lower_batch(L, b, out):
    """out = L⁻¹ b per sample, b and out (d, N)."""
    d, N = b.shape
    for r in range(d):
        for i in range(N):
            out[r, i] = b[r, i]
        for k in range(r):
            for i in range(N):
                out[r, i] -= L[r, k, i] * out[k, i]
        for i in range(N):
            out[r, i] /= L[r, r, i]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _solve_upper_t_batch(L, b, out):
    """out = L⁻ᵀ b per sample, b and out (d, N)."""
    d, N = b.shape
    for r in range(d - 1, -1, -1):
        for i in range(N):
            out[r, i] = b[r, i]
        for k in range(r + 1, d):
            for i in range(N):
                out[r, i] -= L[k, r, i] * out[k, i]
        for i in range(N):
            out[r, i] /= L[r, r, i]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _cholesky_adjoint_batch(L, Lbar, Abar, W, V):
    """Ā (symmetric) of A = L Lᵀ from L̄ (lower part used), per sample: Ā = ½ sym(L⁻ᵀ Φ(Lᵀ L̄) L⁻¹),
    Φ the lower triangle with a halved diagonal. W, V scratch (d, d, N)."""
    d, N = L.shape[0], L.shape[2]
    for r in range(d):  # W = Φ(Lᵀ tril(L̄))
        for j in range(d):
            for i in range(N):
                W[r, j, i] = 0.0
            if j > r:
                continue
            for k in range(r, d):
                for i in range(N):
                    W[r, j, i] += L[k, r, i] * Lbar[k, j, i]
            if r == j:
                for i in range(N):
                    W[r, j, i] *= 0.5
    # V = L⁻ᵀ W (column by column), then Ā' = V L⁻¹ = (L⁻ᵀ Vᵀ)ᵀ (row by row) into W.
    for j in range(d):
        _solve_upper_t_batch(L, W[:, j], V[:, j])
    for r in range(d):
        _solve_upper_t_batch(L, V[r], W[r])
    for r in range(d):
        for j in range(d):
            for i in range(N):
                Abar[r, j, i] = 0.5 * (W[r, j, i] + W[j, r, i])


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _product_adjoint_batch(L, v, mean, ubar, a_vec, rbar, Lbar, Lambar, Wu, Vu):
    """_product_sample_adjoint for all samples: for u = Λ⁻¹ r + L⁻ᵀ ε, r̄ = Λ⁻¹ ū and Λ̄ = −sym(r̄ μᵀ) +
    the Cholesky adjoint of L̄ = −v (L⁻¹ ū)ᵀ into rbar (d, N) and Lambar (d, d, N)."""
    du, N = v.shape
    _solve_lower_batch(L, ubar, a_vec)
    _solve_upper_t_batch(L, a_vec, rbar)
    for a in range(du):
        for b in range(du):
            for i in range(N):
                Lbar[a, b, i] = -v[a, i] * a_vec[b, i] if b <= a else 0.0
    _cholesky_adjoint_batch(L, Lbar, Lambar, Wu, Vu)
    for a in range(du):
        for b in range(du):
            for i in range(N):
                Lambar[a, b, i] -= 0.5 * (rbar[a, i] * mean[b, i] + mean[a, i] * rbar[b, i])


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _entries_batch(O, d, rows, cols, E):
    """The symmetric (expm) or lower-triangular (cholesky) matrices (d, d, N) of the heads'
    entries O[d:] (m, N)."""
    N = O.shape[1]
    for a in range(d):
        for b in range(d):
            for i in range(N):
                E[a, b, i] = 0.0
    for k in range(rows.shape[0]):
        for i in range(N):
            E[rows[k], cols[k], i] = O[d + k, i]
            E[cols[k], rows[k], i] = O[d + k, i]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _triangular_factor_batch(E, T):
    """T = tril(E) with an exp'd diagonal (the cholesky parametrization's factor)."""
    d, N = E.shape[0], E.shape[2]
    for a in range(d):
        for b in range(d):
            for i in range(N):
                T[a, b, i] = 0.0 if b > a else (math.exp(E[a, a, i]) if a == b else E[a, b, i])


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _expert_precision_batch(O, d, rows, cols, expm, oscale, P, E, Q, lam, W, T, Tinv, c, s):
    """Precisions P = Σ⁻¹ (d, d, N) of one expert: D⁻¹ expm(−E) D⁻¹, or (S Sᵀ)⁻¹ with S = D T (T
    lower, exp'd diagonal). Leaves the eigendecomposition of E (expm) or T (cholesky) for the
    adjoint."""
    N = O.shape[1]
    _entries_batch(O, d, rows, cols, E)
    if expm:
        _eigh_batch(E, Q, lam, W, c, s)
        _expm_from_eigh_batch(Q, lam, -1.0, P, c)
    else:
        _triangular_factor_batch(E, T)
        for a in range(d):  # E, read into T, now holds the identity: T⁻¹ column by column
            for b in range(d):
                for i in range(N):
                    E[a, b, i] = 1.0 if a == b else 0.0
        for b in range(d):
            _solve_lower_batch(T, E[:, b], Tinv[:, b])
        _matmul_batch(Tinv, Tinv, P, transpose_a=True)  # T⁻ᵀ T⁻¹
    for a in range(d):
        for b in range(d):
            f = 1.0 / (oscale[a] * oscale[b])
            for i in range(N):
                P[a, b, i] *= f


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _expert_precision_adjoint_batch(Pbar, d, expm, oscale, Q, lam, T, P, ob, rows, cols, V, W, Ebar, g):
    """dL/d(head entries) of one expert from P̄ (d, d, N), into ob[d:] (m, N); P its precisions."""
    N = Pbar.shape[2]
    for a in range(d):
        for b in range(d):
            f = 1.0 / (oscale[a] * oscale[b])
            for i in range(N):
                V[a, b, i] = (Pbar[a, b, i] if expm else 0.5 * (Pbar[a, b, i] + Pbar[b, a, i])) * f
    if expm:
        _expm_adjoint_batch(Q, lam, -1.0, V, Ebar, W, g)
        for k in range(rows.shape[0]):
            r, c = rows[k], cols[k]
            for i in range(N):
                ob[d + k, i] = Ebar[r, c, i] if r == c else Ebar[r, c, i] + Ebar[c, r, i]
        return
    # P = D⁻¹ M D⁻¹ with M = T⁻ᵀ T⁻¹ = (T Tᵀ)⁻¹: M̄ = D⁻¹ P̄ D⁻¹ (V), (T Tᵀ)‾ = −M M̄ M with M = D P D,
    # T̄ = 2 sym((T Tᵀ)‾) T.
    for a in range(d):
        for b in range(d):
            for i in range(N):
                V[a, b, i] *= oscale[a]
    _matmul_batch(P, V, W)  # P D M̄
    for a in range(d):
        for b in range(d):
            for i in range(N):
                W[a, b, i] *= oscale[a] * oscale[b]  # D P D M̄ D
    _matmul_batch(W, P, Ebar)
    for a in range(d):
        for b in range(d):
            for i in range(N):
                Ebar[a, b, i] *= -oscale[b]  # −M M̄ M
    for k in range(rows.shape[0]):
        r, c = rows[k], cols[k]
        for i in range(N):
            g[i] = 0.0
        for a in range(d):
            for i in range(N):
                g[i] += (Ebar[r, a, i] + Ebar[a, r, i]) * T[a, c, i]
        for i in range(N):
            ob[d + k, i] = g[i] * T[r, c, i] if r == c else g[i]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _heads_batch(out_steps_p, t, O):
    """O (m, N) = expert p's head outputs at step t (T, N, m), transposed."""
    N, m = out_steps_p.shape[1], out_steps_p.shape[2]
    for i in range(N):
        for k in range(m):
            O[k, i] = out_steps_p[t, i, k]


# ---------------------------------------------------------------------------------------------
# The rollout.


@numba.njit(cache=True, error_model="numpy")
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


@numba.njit(cache=True, error_model="numpy")
def _inputs_all(kind, t, X, Js, offsets, context, dims, in_mean, in_scale, Zins):
    """Every expert's input at step t into Zins[p][t] (one call per step, not one per expert)."""
    for p in range(len(Zins)):
        _inputs(kind, p, X[t], Js, offsets, context, dims, in_mean, in_scale, Zins[p][t])


@numba.njit(cache=True, error_model="numpy")
def _widest_head(Outs):
    """The largest head width m_p of the experts' outputs (T, N, m_p): one scratch fits them all."""
    m_max = 0
    for out in Outs:
        m_max = max(m_max, out.shape[2])
    return m_max


def _sample_factors(T, N, dims, du):
    """Storage of the samples' factorizations, per step, that the forward leaves for the adjoint
    (which would otherwise refactorize), samples last: the experts' precisions P_p,
    eigenvectors and eigenvalues of expm's E_p (or cholesky's T_p), L (a product's chol(Λ); one
    MLP's noise factor S), and a product's mean and v = L⁻ᵀ ε."""
    P, dmax = len(dims), max(1, int(max(dims)))
    return (np.empty((T, P, dmax, dmax, N)), np.empty((T, P, dmax, dmax, N)), np.empty((T, P, dmax, N)),
            np.empty((T, P, dmax, dmax, N)), np.empty((T, du, du, N)), np.empty((T, du, N)), np.empty((T, du, N)))


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _step_forward(t, kind, out_scale, dims, expm_flags, rows, cols, JsT, control_scale, prior_precision,
                  A, B, eps, eta, sigma, X, U, Outs, factors):
    """From the experts' head outputs at step t: U[t] (the policy's samples with ε_t) and
    X[t+1] = A X[t] + B (U[t] + σ η_t). JsT: the affine maps' J_p (d_p, d_u, N). The samples'
    factorizations go into factors (_sample_factors) for the adjoint. False if a precision is
    not positive definite."""
    T, N, du = eps.shape
    FP, FQ, Flam, FT, FL, Fmean, Fv = factors
    dmax = FP.shape[2]
    m_max = _widest_head(Outs)
    O = np.empty((m_max, N))
    E, W, K = np.empty((dmax, dmax, N)), np.empty((dmax, dmax, N)), np.empty((dmax, dmax, N))
    PA = np.empty((dmax, du, N))
    Lam, r, tmp, e_t = np.empty((du, du, N)), np.empty((du, N)), np.empty((du, N)), np.empty((du, N))
    c, s = np.empty(N), np.empty(N)
    for i in range(N):
        for a in range(du):
            e_t[a, i] = eps[t, i, a]
    L = FL[t]
    if kind == 0:
        Om = O[:Outs[0].shape[2]]
        _heads_batch(Outs[0], t, Om)
        Ed = E[:du, :du]
        _entries_batch(Om, du, rows[0], cols[0], Ed)
        if expm_flags[0]:  # S = D chol(expm(E))
            Q, lam = FQ[t, 0, :du, :du], Flam[t, 0, :du]
            _eigh_batch(Ed, Q, lam, W[:du, :du], c, s)
            _expm_from_eigh_batch(Q, lam, 1.0, K[:du, :du], c)
            # expm of a symmetric matrix is positive definite: a failure here is a non-finite or
            # underflowed network, whose NaN states the trainer rejects
            _cholesky_batch(K[:du, :du], L)
        else:
            _triangular_factor_batch(Ed, L)
        osc = out_scale[0]
        for a in range(du):
            for b in range(du):
                for i in range(N):
                    L[a, b, i] *= osc[a]
        for a in range(du):
            for i in range(N):
                tmp[a, i] = osc[a] * Om[a, i]
            for b in range(a + 1):
                for i in range(N):
                    tmp[a, i] += L[a, b, i] * e_t[b, i]
    else:
        for a in range(du):
            for b in range(du):
                for i in range(N):
                    Lam[a, b, i] = prior_precision if a == b else 0.0
            for i in range(N):
                r[a, i] = 0.0
        for p in range(len(dims)):
            dp = dims[p]
            Om = O[:Outs[p].shape[2]]
            _heads_batch(Outs[p], t, Om)
            Pp = FP[t, p, :dp, :dp]
            _expert_precision_batch(Om, dp, rows[p], cols[p], expm_flags[p], out_scale[p], Pp, E[:dp, :dp],
                                    FQ[t, p, :dp, :dp], Flam[t, p, :dp], W[:dp, :dp], FT[t, p, :dp, :dp],
                                    K[:dp, :dp], c, s)
            J = JsT[p]
            PAp = PA[:dp]
            _matmul_batch(Pp, J, PAp)  # P_p J_p; A_p = scale · J_p
            osc = out_scale[p]
            for a in range(du):
                for b in range(du):
                    for k in range(dp):
                        for i in range(N):
                            Lam[a, b, i] += control_scale * control_scale * J[k, a, i] * PAp[k, b, i]
                for k in range(dp):
                    for i in range(N):
                        r[a, i] += control_scale * PAp[k, a, i] * osc[k] * Om[k, i]
        if not _cholesky_batch(Lam, L):
            return False
        mean, v = Fmean[t], Fv[t]
        _solve_lower_batch(L, r, tmp)
        _solve_upper_t_batch(L, tmp, mean)
        _solve_upper_t_batch(L, e_t, v)
        for a in range(du):
            for i in range(N):
                tmp[a, i] = mean[a, i] + v[a, i]
    for i in range(N):
        for a in range(du):
            U[t, i, a] = tmp[a, i]
    if t + 1 < T:
        for i in range(N):
            _linear_step(A, B, X[t, i], U[t, i], sigma[i], eta[t, i], X[t + 1, i])
    return True


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _step_backward(t, kind, out_scale, dims, expm_flags, rows, cols, JsT, control_scale, prior_precision,
                   A, B, eps, GX, GU, lam_next, Outs, factors, out_bars, lam_t):
    """The adjoint of step t's algebra: dL/d(head outputs) of each expert into out_bars[p][t] (N, m_p),
    from ū_t = dL/dU[t] + Bᵀ λ_{t+1}; lam_t = dL/dX[t] + Aᵀ λ_{t+1} (the networks' part is added
    by _add_input_adjoint)."""
    T, N, du = eps.shape
    FP, FQ, Flam, FT, FL, Fmean, Fv = factors
    dmax = FP.shape[2]
    m_max = _widest_head(Outs)
    O, ob = np.empty((m_max, N)), np.empty((m_max, N))
    W, V, Ebar, Pbar = (np.empty((dmax, dmax, N)), np.empty((dmax, dmax, N)), np.empty((dmax, dmax, N)),
                        np.empty((dmax, dmax, N)))
    JL = np.empty((dmax, du, N))
    Lbar, Lambar, Wu, Vu = np.empty((du, du, N)), np.empty((du, du, N)), np.empty((du, du, N)), np.empty((du, du, N))
    ubar, a_vec, rbar, e_t = np.empty((du, N)), np.empty((du, N)), np.empty((du, N)), np.empty((du, N))
    Ar, PAr = np.empty((dmax, N)), np.empty((dmax, N))
    g, ubar_i = np.empty(N), np.empty(du)
    last = t + 1 >= T
    for i in range(N):
        _costate(A, B, GX[t, i], GU[t, i], lam_next[i], last, lam_t[i], ubar_i)
        for a in range(du):
            ubar[a, i] = ubar_i[a]
            e_t[a, i] = eps[t, i, a]
    L = FL[t]
    if kind == 0:  # the factor S = L of Σ and expm's eigendecomposition, as the forward left them
        m = Outs[0].shape[2]
        osc = out_scale[0]
        for a in range(du):
            for i in range(N):
                ob[a, i] = osc[a] * ubar[a, i]
            for b in range(du):  # C̄ = D S̄ with S̄ = ū εᵀ (lower)
                for i in range(N):
                    Lbar[a, b, i] = osc[a] * ubar[a, i] * e_t[b, i] if b <= a else 0.0
        if expm_flags[0]:
            for a in range(du):  # C = D⁻¹ S
                for b in range(du):
                    for i in range(N):
                        Wu[a, b, i] = L[a, b, i] / osc[a]
            _cholesky_adjoint_batch(Wu, Lbar, Lambar, Vu, Pbar[:du, :du])
            _expm_adjoint_batch(FQ[t, 0, :du, :du], Flam[t, 0, :du], 1.0, Lambar, Ebar[:du, :du], W[:du, :du], g)
            for k in range(rows[0].shape[0]):
                rr, cc = rows[0][k], cols[0][k]
                for i in range(N):
                    ob[du + k, i] = Ebar[rr, cc, i] if rr == cc else Ebar[rr, cc, i] + Ebar[cc, rr, i]
        else:
            for k in range(rows[0].shape[0]):
                rr, cc = rows[0][k], cols[0][k]
                for i in range(N):
                    ob[du + k, i] = Lbar[rr, cc, i] * L[rr, cc, i] / osc[rr] if rr == cc else Lbar[rr, cc, i]
        for i in range(N):
            for k in range(m):
                out_bars[0][t, i, k] = ob[k, i]
        return
    # The product, as the forward left it.
    _product_adjoint_batch(L, Fv[t], Fmean[t], ubar, a_vec, rbar, Lbar, Lambar, Wu, Vu)
    for p in range(len(dims)):
        dp = dims[p]
        m = Outs[p].shape[2]
        Om = O[:m]
        _heads_batch(Outs[p], t, Om)
        J = JsT[p]
        osc = out_scale[p]
        Pp = FP[t, p, :dp, :dp]
        for a in range(dp):  # A r̄ and P A r̄ (A = scale · J)
            for i in range(N):
                Ar[a, i] = 0.0
            for b in range(du):
                for i in range(N):
                    Ar[a, i] += control_scale * J[a, b, i] * rbar[b, i]
        for a in range(dp):
            for i in range(N):
                PAr[a, i] = 0.0
            for k in range(dp):
                for i in range(N):
                    PAr[a, i] += Pp[a, k, i] * Ar[k, i]
            for i in range(N):
                ob[a, i] = osc[a] * PAr[a, i]
        _matmul_batch(J, Lambar, JL[:dp])  # P̄ = A Λ̄ Aᵀ + sym((A r̄) μ_pᵀ)
        Pb = Pbar[:dp, :dp]
        _matmul_batch(JL[:dp], J, Pb, transpose_b=True)
        for a in range(dp):
            for b in range(dp):
                for i in range(N):
                    Pb[a, b, i] = (control_scale * control_scale * Pb[a, b, i]
                                   + 0.5 * (Ar[a, i] * osc[b] * Om[b, i] + osc[a] * Om[a, i] * Ar[b, i]))
        _expert_precision_adjoint_batch(Pb, dp, expm_flags[p], osc, FQ[t, p, :dp, :dp], Flam[t, p, :dp],
                                        FT[t, p, :dp, :dp], Pp, ob, rows[p], cols[p], V[:dp, :dp], W[:dp, :dp],
                                        Ebar[:dp, :dp], g)
        for i in range(N):
            for k in range(m):
                out_bars[p][t, i, k] = ob[k, i]


@numba.njit(cache=True, error_model="numpy")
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


@numba.njit(cache=True, error_model="numpy")
def _input_adjoints_all(kind, dims, in_scale, Js, zbars, lam_t):
    """lam_t += dL/dX[t] through every expert's input, from zbars[p] (N, in_p)."""
    for p in range(len(zbars)):
        _add_input_adjoint(kind, p, dims, in_scale, Js, zbars[p], lam_t)


# ---------------------------------------------------------------------------------------------
# The torch side.


def _experts_of(policy):
    """(kind, experts) of a policy the compiled rollout runs, or None. kind: 0 an MLP policy,
    1 a product over [x, ẋ] (acceleration or force control), 2 a product under velocity control."""
    from ..policies import MLPGaussianPolicy, ProductOfPolicies
    from ..taskspaces.affine import is_affine
    if isinstance(policy, MLPGaussianPolicy):
        return 0, [policy]
    if isinstance(policy, ProductOfPolicies) and all(isinstance(e, MLPGaussianPolicy) for e in policy.experts) \
            and all(is_affine(m) for m in policy.task_maps):
        return (2 if policy.control == "velocity" else 1), list(policy.experts)
    return None


def compiled_rollout_supports(policy, dynamics) -> bool:
    """Whether rollout_compiled runs this policy on these dynamics: an MLPGaussianPolicy, or a
    ProductOfPolicies of MLP experts over identity, fixed-frame and object-frame maps; dynamics
    with constant A, B (double or simple integrator)."""
    return _experts_of(policy) is not None and hasattr(dynamics, "A") and hasattr(dynamics, "B")


class _PolicyArrays:
    """The policy's normalizations and covariance layout as numpy, its layers' weights and biases
    (`layers`, copied at each call), and its parameters in a fixed order for the gradients."""

    def __init__(self, policy, network_precision: str = "float64"):
        self.kind, experts = _experts_of(policy)
        self.network_dtype = np.dtype(network_precision)
        self.parameters, self._linears = [], []
        for expert in experts:
            linears = [m for m in expert.body if isinstance(m, torch.nn.Linear)] + [expert.head]
            self._linears.append(linears)
            for layer in linears:
                self.parameters += [layer.weight, layer.bias]
        self.n_layers = np.array([len(linears) for linears in self._linears], dtype=np.int64)
        self.in_mean = tuple(e.input_mean.numpy() for e in experts)
        self.in_scale = tuple(e.input_scale.numpy() for e in experts)
        self.out_scale = tuple(e.output_scale.numpy() for e in experts)
        self.dims = np.array([e.control_dim for e in experts], dtype=np.int64)
        self.expm = np.array([e.covariance == "expm" for e in experts])
        self.rows = tuple(np.ascontiguousarray(e._tril[0].numpy()) for e in experts)
        self.cols = tuple(np.ascontiguousarray(e._tril[1].numpy()) for e in experts)
        if self.kind in (1, 2):
            self.maps = policy.task_maps
            self.control_scale = 1.0 / policy.mass if policy.control == "force" else 1.0
            self.prior_precision = float(policy.prior_precision)
        else:
            self.maps, self.control_scale, self.prior_precision = None, 1.0, 0.0
        self.context_dim = policy.context_dim

    def layers(self):
        """Every layer's weights (out, in), their transposes (in, out) and biases, per expert in
        order, packed in flat arrays of network_dtype (row-major), and their table: per layer
        [offset of its weights, out, in, offset of its bias]. Flat arrays keep the kernels'
        signatures independent of the networks' shapes (one compilation per dtype, not one per
        architecture); with both layouts every product runs in the one BLAS is faster at
        (_times_weights_transposed, _times_weights)."""
        linears = [layer for expert in self._linears for layer in expert]
        rows, w_offset, b_offset = [], 0, 0
        for layer in linears:  # Python integers: numpy's scalar indexing is slow
            out, inp = layer.weight.shape
            rows.append((w_offset, out, inp, b_offset))
            w_offset, b_offset = w_offset + out * inp, b_offset + out
        table = np.array(rows, dtype=np.int64)
        matrices = [layer.weight.detach().numpy() for layer in linears]
        weights = np.concatenate([w.ravel() for w in matrices]).astype(self.network_dtype)
        transposed = np.concatenate([w.T.ravel() for w in matrices]).astype(self.network_dtype)
        biases = np.concatenate([layer.bias.detach().numpy() for layer in linears]).astype(self.network_dtype)
        return weights, transposed, biases, table

    def affine_maps(self, context, N: int):
        """Per-sample (J_p (N, d_p, d), offset_p (N, d_p)) of the product's affine maps."""
        if self.kind == 0:
            return (np.zeros((N, 1, 1)),), (np.zeros((N, 1)),)
        from ..taskspaces.affine import affine_terms
        return affine_terms(self.maps, context, N)


@numba.njit(cache=True, inline="always")
def _block(flat, offset, rows, cols):
    """flat[offset:] as a row-major (rows, cols) array."""
    return flat[offset:offset + rows * cols].reshape(rows, cols)


@numba.njit(cache=True, inline="always")
def _steps_block(flat, offset, T, N, width):
    """flat[offset:] as a (T, N, width) array."""
    return flat[offset:offset + T * N * width].reshape(T, N, width)


@numba.njit(cache=True, inline="always")
def _times_weights_transposed(gemm_addresses, x, weights, transposed, w_offset, width, inputs, out):
    """out = x Wᵀ for the layer's W (width, inputs), in whichever layout BLAS runs faster at these
    shapes: a narrowing layer (the heads) as products with W's rows (MKL: 2.6 against 8.4 µs for
    64 × 150 · 150 × 5), the others untransposed with Wᵀ (31 against 37 µs at 150 × 150)."""
    if width < inputs:
        gemm(gemm_addresses, x, _block(weights, w_offset, width, inputs), out, False, True, 0.0)
    else:
        gemm(gemm_addresses, x, _block(transposed, w_offset, inputs, width), out, False, False, 0.0)


@numba.njit(cache=True, inline="always")
def _times_weights(gemm_addresses, delta, weights, transposed, w_offset, width, inputs, out):
    """out = delta W for the layer's W (width, inputs), the adjoint's product, in whichever layout
    BLAS runs faster: a widening layer (the inputs') as products with Wᵀ's rows (MKL: 1.5 against
    6.8 µs for 64 × 150 · 150 × 2), the others untransposed."""
    if inputs < width:
        gemm(gemm_addresses, delta, _block(transposed, w_offset, inputs, width), out, False, True, 0.0)
    else:
        gemm(gemm_addresses, delta, _block(weights, w_offset, width, inputs), out, False, False, 0.0)


@numba.njit(cache=True, error_model="numpy")
def _rollout_forward(gemm_addresses, kind, n_layers, weights, transposed, biases, table, hidden_offsets, Js,
                     offsets, context, dims, in_mean, in_scale, out_scale, expm_flags, rows, cols, JsT, control_scale,
                     prior_precision, A, B, eps, eta, sigma, X, U, Zins, hiddens, Outs, factors):
    """The whole rollout: per step every expert's input, its layers (gemm, then bias and tanh;
    the head's output in float64 into Outs[p][t]) and the step's algebra (_step_forward).
    weights, transposed (their transposes), biases, table: _PolicyArrays.layers(); hiddens: a
    (T, N, out) slot for every layer's output in order, packed, the k-th at hidden_offsets[k]: the
    hidden layers' tanh outputs and the heads' products before their bias (the adjoint's deltas
    share the layout). False if a precision was not positive definite (the later steps are not run)."""
    T, N, _ = eps.shape
    for t in range(T):
        _inputs_all(kind, t, X, Js, offsets, context, dims, in_mean, in_scale, Zins)
        layer = 0
        for p in range(len(Zins)):
            below = Zins[p][t]
            for _ in range(n_layers[p] - 1):
                w_offset, width, inputs, b_offset = table[layer]
                out = _steps_block(hiddens, hidden_offsets[layer], T, N, width)[t]
                _times_weights_transposed(gemm_addresses, below, weights, transposed, w_offset, width, inputs, out)
                bias_tanh(out, biases[b_offset:b_offset + width])
                below = out
                layer += 1
            w_offset, width, inputs, b_offset = table[layer]
            head = _steps_block(hiddens, hidden_offsets[layer], T, N, width)[t]  # the head's slot, before its bias
            _times_weights_transposed(gemm_addresses, below, weights, transposed, w_offset, width, inputs, head)
            out = Outs[p][t]
            for i in range(N):
                for k in range(width):
                    out[i, k] = head[i, k] + biases[b_offset + k]
            layer += 1
        if not _step_forward(t, kind, out_scale, dims, expm_flags, rows, cols, JsT, control_scale, prior_precision,
                             A, B, eps, eta, sigma, X, U, Outs, factors):
            return False
    return True


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _times_tanh_derivative(delta, h):
    """delta *= 1 − h² (tanh' at the layer's output h), in place, in the arrays' dtype (a float
    literal would widen float32 to float64)."""
    N, M = delta.shape
    for i in range(N):
        for j in range(M):
            delta[i, j] -= delta[i, j] * h[i, j] * h[i, j]


@numba.njit(cache=True, fastmath=FAST, error_model="numpy")
def _add_column_sums(delta, out):
    """out (float64) += the column sums of delta (N, M), whatever delta's dtype."""
    N, M = delta.shape
    for i in range(N):
        for j in range(M):
            out[j] += delta[i, j]


@numba.njit(cache=True, error_model="numpy")
def _rollout_backward(gemm_addresses, kind, n_layers, weights, transposed, table, hidden_offsets, out_scale, dims, expm_flags, rows,
                      cols, Js, JsT, in_scale, control_scale, prior_precision, A, B, eps, GX, GU, Outs, factors, Zins,
                      hiddens, deltas, head_deltas, zbars, grad_weights, grad_biases):
    """The adjoint of _rollout_forward: per step backwards, the algebra's adjoint (into each
    expert's head_deltas[p][t], views of deltas), then dL/d(pre-activation) of every layer below
    (deltas: (T, N, out) per layer, packed at hidden_offsets' positions), dL/d(input) (zbars[p]) and
    the costate, and the biases' gradients (float64 grad_biases, summed while each step's deltas
    are in cache); then each layer's weight gradient over all steps and samples in one product,
    into grad_weights (laid out as weights). weights, transposed, table: as the forward's."""
    T, N, _ = eps.shape
    n = A.shape[0]
    lam_next, lam_t = np.zeros((N, n)), np.empty((N, n))
    grad_biases[:] = 0.0
    for t in range(T - 1, -1, -1):
        _step_backward(t, kind, out_scale, dims, expm_flags, rows, cols, JsT, control_scale, prior_precision,
                       A, B, eps, GX, GU, lam_next, Outs, factors, head_deltas, lam_t)
        first = 0
        for p in range(len(Zins)):
            for layer in range(first + n_layers[p] - 1, first - 1, -1):
                w_offset, width, inputs, b_offset = table[layer]
                delta = _steps_block(deltas, hidden_offsets[layer], T, N, width)[t]
                _add_column_sums(delta, grad_biases[b_offset:b_offset + width])
                if layer == first:
                    _times_weights(gemm_addresses, delta, weights, transposed, w_offset, width, inputs, zbars[p])
                else:  # into the layer below, times tanh' there
                    below = _steps_block(deltas, hidden_offsets[layer - 1], T, N, inputs)[t]
                    _times_weights(gemm_addresses, delta, weights, transposed, w_offset, width, inputs, below)
                    _times_tanh_derivative(below, _steps_block(hiddens, hidden_offsets[layer - 1], T, N, inputs)[t])
            first += n_layers[p]
        _input_adjoints_all(kind, dims, in_scale, Js, zbars, lam_t)
        lam_next, lam_t = lam_t, lam_next
    first = 0
    for p in range(len(Zins)):
        for layer in range(first, first + n_layers[p]):
            w_offset, width, inputs, b_offset = table[layer]
            delta = _block(deltas, hidden_offsets[layer], T * N, width)
            if layer == first:
                below = Zins[p].reshape(T * N, inputs)
            else:
                below = _block(hiddens, hidden_offsets[layer - 1], T * N, inputs)
            grad = _block(grad_weights, w_offset, width, inputs)
            if width > inputs:  # as its transpose: BLAS runs a wide result faster at these shapes
                grad_t = np.empty((inputs, width), grad_weights.dtype)
                gemm(gemm_addresses, below, delta, grad_t, True, False, 0.0)
                grad[:] = grad_t.T
            else:
                gemm(gemm_addresses, delta, below, grad, True, False, 0.0)
        first += n_layers[p]


NETWORK_PRECISIONS = ("float64", "float32")


class CompiledRolloutPass:
    """One compiled rollout of a policy (_rollout_forward) and, once, its adjoint
    (_rollout_backward), on numpy arrays and outside autograd: the layers' products through
    BLAS's gemm called from inside the kernels (native.ROUTINES), the Gaussian algebra of all
    samples in loops over them. The autograd function of rollout_compiled wraps it; a trainer
    that computes its loss's gradient in the states itself calls it directly."""

    def __init__(self, policy, dynamics, network_precision: str = "float64"):
        if network_precision not in NETWORK_PRECISIONS:
            raise ValueError(f"network_precision: expected one of {NETWORK_PRECISIONS}, got {network_precision!r}")
        self.arrays = _PolicyArrays(policy, network_precision)
        self.parameters = self.arrays.parameters  # the order of backward()'s gradients
        self.A, self.B = np.ascontiguousarray(dynamics.A, float), np.ascontiguousarray(dynamics.B, float)
        self._saved = None

    def forward(self, xi0, eps, eta, sigma, context):
        """States (T, N, n) and commands (T, N, d_u) from xi0 (N, n), noise eps and eta (T, N, d_u),
        force noise std sigma (N,), context (N, c), (c,) or None (float64 numpy arrays); NaN
        everywhere if the network is not finite."""
        arrays, A = self.arrays, self.A
        T, N, du = eps.shape
        n = A.shape[0]
        dtype = arrays.network_dtype
        weights, transposed, biases, table = arrays.layers()
        Js, offsets = arrays.affine_maps(context, N)
        JsT = tuple(np.ascontiguousarray(J.transpose(1, 2, 0)) for J in Js)  # samples last, for the algebra
        c = (np.ascontiguousarray(np.broadcast_to(np.asarray(context, float), (N, arrays.context_dim)))
             if arrays.kind == 0 and context is not None else np.zeros((N, 0)))
        # Per expert: inputs (T, N, in) in network_dtype, the heads' outputs (T, N, m) in float64 for
        # the algebra; every layer's output (T, N, out) packed in one array (the hidden layers' tanh
        # forwards, every layer's dL/d(pre-activation) backwards).
        first = np.cumsum(np.r_[0, arrays.n_layers[:-1]])
        heads = first + arrays.n_layers - 1
        Zins = tuple(np.empty((T, N, table[f, 2]), dtype) for f in first)
        Outs = tuple(np.empty((T, N, table[h, 1])) for h in heads)
        layer_offsets = np.cumsum(np.r_[0, T * N * table[:-1, 1]])
        # From the pool (their pages already mapped); given back by the backward pass.
        hiddens = native.SCRATCH.take(T * N * int(table[:, 1].sum()), dtype)
        X, U = np.empty((T, N, n)), np.empty((T, N, du))
        X[0] = xi0
        factors = _sample_factors(T, N, arrays.dims, du)
        routines = native.ROUTINES
        self.ok = _rollout_forward(routines.gemms, arrays.kind, arrays.n_layers, weights, transposed, biases,
                                   table, layer_offsets, Js, offsets, c, arrays.dims, arrays.in_mean, arrays.in_scale,
                                   arrays.out_scale, arrays.expm, arrays.rows, arrays.cols, JsT, arrays.control_scale,
                                   arrays.prior_precision, A, self.B, eps, eta, sigma, X, U, Zins, hiddens, Outs,
                                   factors)
        if not self.ok:  # a non-finite network: the trainer rejects the step
            X[:], U[:] = np.nan, np.nan
        self._saved = (weights, transposed, table, layer_offsets, heads, Js, JsT, eps, hiddens, Outs, Zins, factors)
        return X, U

    def backward(self, grad_states, grad_commands) -> list:
        """The gradients (float64 numpy, shaped as `parameters`) of Σ grad_states · X + Σ
        grad_commands · U (either None: zero) after forward(); NaN if the forward stopped. Once
        per forward: it gives the forward's buffers back to the pool."""
        if self._saved is None:
            raise RuntimeError("the compiled rollout's backward runs once per forward (its buffers are reused): "
                               "retain_graph is not supported")
        weights, transposed, table, layer_offsets, heads, Js, JsT, eps, hiddens, Outs, Zins, factors = self._saved
        self._saved = None
        arrays, A, B = self.arrays, self.A, self.B
        if not self.ok:  # the forward stopped: its later steps hold no factorization to run back through
            return [np.full(tuple(p.shape), np.nan) for p in self.parameters]
        T, N, du = eps.shape
        n = A.shape[0]
        GX = np.ascontiguousarray(grad_states, float) if grad_states is not None else np.zeros((T, N, n))
        GU = np.ascontiguousarray(grad_commands, float) if grad_commands is not None else np.zeros((T, N, du))
        dtype = arrays.network_dtype
        # dL/d(pre-activation) of every layer at every step, kept for one weight-gradient product
        # per layer over all steps and samples at the end (one large GEMM instead of T small ones).
        deltas = native.SCRATCH.take(hiddens.size, dtype)
        head_deltas = tuple(deltas[layer_offsets[h]:layer_offsets[h] + T * N * table[h, 1]].reshape(T, N, table[h, 1])
                            for h in heads)
        zbars = tuple(np.empty((N, z.shape[2]), dtype) for z in Zins)
        grad_weights, grad_biases = np.empty_like(weights), np.empty(int(table[:, 1].sum()))
        _rollout_backward(native.ROUTINES.gemms, arrays.kind, arrays.n_layers, weights, transposed, table, layer_offsets,
                          arrays.out_scale, arrays.dims, arrays.expm, arrays.rows, arrays.cols, Js, JsT,
                          arrays.in_scale, arrays.control_scale, arrays.prior_precision, A, B, eps, GX, GU, Outs,
                          factors, Zins, hiddens, deltas, head_deltas, zbars, grad_weights, grad_biases)
        native.SCRATCH.give(hiddens, deltas)  # no views of them survive this call
        grad_weights = grad_weights.astype(np.float64, copy=False)
        flat = []  # the parameters' order: per expert, per layer, weight then bias
        for w_offset, out, inp, b_offset in table.tolist():
            flat += [grad_weights[w_offset:w_offset + out * inp].reshape(out, inp), grad_biases[b_offset:b_offset + out]]
        return flat


class _CompiledRollout(torch.autograd.Function):
    """CompiledRolloutPass as an autograd function of the policy's parameters."""

    @staticmethod
    def forward(ctx, rollout, xi0, eps, eta, sigma, context, *parameters):
        X, U = rollout.forward(xi0, eps, eta, sigma, context)
        ctx.rollout = rollout
        return torch.from_numpy(X), torch.from_numpy(U)

    @staticmethod
    def backward(ctx, grad_states, grad_commands):
        grads = ctx.rollout.backward(None if grad_states is None else grad_states.numpy(),
                                     None if grad_commands is None else grad_commands.numpy())
        return (None,) * 6 + tuple(torch.from_numpy(g) for g in grads)


def rollout_compiled(policy, dynamics, xi0, policy_noise, force_noise_std, force_noise, context=None,
                     network_precision: str = "float64"):
    """The compiled twin of rollout_policy for the policies compiled_rollout_supports: states
    (T, N, n) and commands (T, N, d_u) from xi0 (N, n), noise (T, N, d_u), force_noise_std
    (N,), context (N, c), (c,) or None; differentiable in the policy's weights and biases.
    network_precision: the floating-point type of the experts' layers, forwards and backwards
    ("float32" halves the cost of their matrix products and tanh, the weights' and biases'
    gradients included, which are cast to float64 at the end; the Gaussian algebra, the dynamics
    and the costates stay float64)."""
    rollout = CompiledRolloutPass(policy, dynamics, network_precision)
    to_numpy = lambda x: np.ascontiguousarray(torch.as_tensor(x, dtype=torch.float64).detach().numpy())
    ctx = None if context is None else to_numpy(context)
    return _CompiledRollout.apply(rollout, to_numpy(xi0), to_numpy(policy_noise), to_numpy(force_noise),
                                  to_numpy(force_noise_std), ctx, *rollout.parameters)
