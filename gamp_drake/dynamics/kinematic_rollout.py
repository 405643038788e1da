"""Compiled reparametrized rollouts of a time-dependent product of eq.-15 experts over joint space
and end-effector pose spaces of a robot (the painting's policy, paper section 4.1), with a
hand-written adjoint.

A step of the torch path is hundreds of small ops (the chain's forward kinematics, J and J̇q̇ per
pose map, the experts, the product's Cholesky factor); here a step is one compiled pass per
sample: forward kinematics along the chain's joint data (world axes a_i and origins o_i), the
geometric Jacobian and bias acceleration J̇q̇ from them, each map's [y_p, ẏ_p], J_p and J̇_p q̇
(pose maps: positions and the rotation vector of R_refᵀ R in the world or an object's frame;
affine maps: joint space, fixed or object frames), the experts' means k_p(t) − K_p(t) z_p, the
closed-form product (eqs. 3–4) and u = μ + L⁻ᵀ ε, then the double integrator's step. The rollout
also returns the task-space features z_t = [z_1, …, z_P] (the discriminator's, eq. 6), optionally
with each space's command ÿ_p = J_p u + J̇_p q̇ (eq. 7's T_u), so that the kinematics run once per
step.

The adjoint runs each sample's steps backwards, recomputing a step's forward quantities from the
stored state: the product's algebra (Murray's Cholesky adjoint), the experts' terms (the
gradients of K_p(t), k_p(t), S_p(t), which torch then carries to the basis weights), the maps
(the rotation vector's derivative, the frames' rotations) and the chain in reverse mode: the
bias acceleration's recursion backwards, then ∂/∂q_k of the joint axes, origins and tool pose
in closed form (∂a_i/∂q_k = a_k × a_i, ∂o_i/∂q_k = a_k × (o_i − o_k) for k < i,
∂p/∂q_k = a_k × (p − o_k), ∂R/∂q_k = [a_k]× R).

Layout: sample-major (T, N, ·) arrays; float64 (the product's precision spans the joint
expert's and the pose experts' scales, and the adjoint runs through whole movements).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
import torch
from torch.autograd.function import once_differentiable

from .policy_rollout import _cholesky, _costate, _linear_step, _product_sample_adjoint, _solve_lower, _solve_upper_t

AFFINE, POSE = 0, 1


# ---------------------------------------------------------------------------------------------
# The chain: forward kinematics, Jacobian and bias acceleration, and their adjoint.


@numba.njit(cache=True)
def _chain_forward(q, qd, fR, fp, axes, Kx, Kx2, R, p, a, o, Jc, bc, lin, lev, Om, ar, e, tipv, G, tmp, vs):
    """Tool rotation R, position p, world axes a (n, 3) and origins o (n, 3); the geometric
    Jacobian Jc (6, n) (rows [ω; v]) and the bias acceleration bc = J̇q̇ (6) ([α; a]); the
    recursion's intermediates (lin, lev, Om, ar, e, tipv) for the adjoint; vs: scratch (6, 3)."""
    n = axes.shape[0]
    for r in range(3):
        p[r] = 0.0
        for c in range(3):
            R[r, c] = 1.0 if r == c else 0.0
    for i in range(n + 1):
        for r in range(3):  # p ← p + R p_fixed, R ← R R_fixed
            acc = 0.0
            for c in range(3):
                acc += R[r, c] * fp[i, c]
            p[r] += acc
        _mat3(R, fR[i], tmp)
        for r in range(3):
            for c in range(3):
                R[r, c] = tmp[r, c]
        if i == n:
            break
        for r in range(3):
            acc = 0.0
            for c in range(3):
                acc += R[r, c] * axes[i, c]
            a[i, r] = acc
            o[i, r] = p[r]
        s, co = math.sin(q[i]), math.cos(q[i])
        for r in range(3):  # Rodrigues: R ← R + R (sin K + (1 − cos) K²)
            for c in range(3):
                G[r, c] = s * Kx[i, r, c] + (1.0 - co) * Kx2[i, r, c]
        _mat3(R, G, tmp)
        for r in range(3):
            for c in range(3):
                R[r, c] += tmp[r, c]
    for r in range(3):
        tipv[r] = 0.0
    for i in range(n):
        for r in range(3):
            lev[i, r] = p[r] - o[i, r]
        _cross(a[i], lev[i], lin[i])
        for r in range(3):
            Jc[r, i] = a[i, r]
            Jc[3 + r, i] = lin[i, r]
            tipv[r] += lin[i, r] * qd[i]
    for r in range(6):
        bc[r] = 0.0
    om, wo, w, ov, l1, l2 = vs[0], vs[1], vs[2], vs[3], vs[4], vs[5]
    for r in range(3):
        om[r] = 0.0
        wo[r] = 0.0
    for i in range(n):
        for r in range(3):
            Om[i, r] = om[r]
        _cross(om, o[i], ov)  # ȯ_i = Ω_i × o_i − Σ_{j<i} w_j × o_j
        for r in range(3):
            ov[r] -= wo[r]
        _cross(om, a[i], ar[i])  # ȧ_i = Ω_i × a_i
        for r in range(3):
            e[i, r] = tipv[r] - ov[r]
        _cross(ar[i], lev[i], l1)
        _cross(a[i], e[i], l2)
        for r in range(3):
            bc[r] += ar[i, r] * qd[i]
            bc[3 + r] += (l1[r] + l2[r]) * qd[i]
            w[r] = a[i, r] * qd[i]
        _cross(w, o[i], l1)
        for r in range(3):
            om[r] += w[r]
            wo[r] += l1[r]


@numba.njit(cache=True, inline="always")
def _mat3(A, B, out):
    """out = A B for 3 × 3 matrices."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]


@numba.njit(cache=True, inline="always")
def _cross(x, y, out):
    out[0] = x[1] * y[2] - x[2] * y[1]
    out[1] = x[2] * y[0] - x[0] * y[2]
    out[2] = x[0] * y[1] - x[1] * y[0]


@numba.njit(cache=True, inline="always")
def _cross_acc(x, y, out, scale):
    """out += scale · (x × y)."""
    out[0] += scale * (x[1] * y[2] - x[2] * y[1])
    out[1] += scale * (x[2] * y[0] - x[0] * y[2])
    out[2] += scale * (x[0] * y[1] - x[1] * y[0])


@numba.njit(cache=True)
def _chain_adjoint(qd, R, p, a, o, lin, lev, Om, ar, e, Jbar, bbar, Rbar, pbar, qbar, qdbar,
                   abar, obar, levbar, vs, X):
    """q̄ and q̇̄ (accumulated) from the adjoints of R, p (Rbar, pbar: modified), Jc (Jbar)
    and bc (bbar), by _chain_forward's recursion in reverse; vs (16, 3), X (3, 3): scratch."""
    n = a.shape[0]
    om_bar, wo_bar, tipv_bar, wbar, lbar, arbar, ebar, ovbar = vs[0], vs[1], vs[2], vs[3], vs[4], vs[5], vs[6], vs[7]
    w, l1, linbar, rvec, s1, s2, v, lv = vs[8], vs[9], vs[10], vs[11], vs[12], vs[13], vs[14], vs[15]
    for r in range(3):
        om_bar[r] = 0.0   # adjoint of Ω_{i+1}, carried down
        wo_bar[r] = 0.0   # adjoint of Σ_{j≤i} w_j × o_j
        tipv_bar[r] = 0.0
        s1[r] = 0.0
        s2[r] = 0.0
    for i in range(n):
        for r in range(3):
            abar[i, r] = 0.0
            obar[i, r] = 0.0
            levbar[i, r] = 0.0
    for i in range(n - 1, -1, -1):
        for r in range(3):
            w[r] = a[i, r] * qd[i]
            wbar[r] = om_bar[r]
        _cross_acc(o[i], wo_bar, wbar, 1.0)     # w_i × o_i
        _cross_acc(wo_bar, w, obar[i], 1.0)
        acc = 0.0
        for r in range(3):
            abar[i, r] += wbar[r] * qd[i]
            acc += wbar[r] * a[i, r]
            lbar[r] = bbar[3 + r] * qd[i]         # Σ l_i q̇_i
        _cross(ar[i], lev[i], l1)
        _cross_acc(a[i], e[i], l1, 1.0)
        for r in range(3):
            acc += bbar[3 + r] * l1[r] + bbar[r] * ar[i, r]
        qdbar[i] += acc
        for r in range(3):
            arbar[r] = bbar[r] * qd[i]            # Σ ȧ_i q̇_i
        _cross_acc(lev[i], lbar, arbar, 1.0)      # l_i = ȧ_i × lev_i + a_i × e_i
        _cross_acc(lbar, ar[i], levbar[i], 1.0)
        _cross_acc(e[i], lbar, abar[i], 1.0)
        _cross(lbar, a[i], ebar)
        for r in range(3):                        # e_i = ṗ − ȯ_i
            tipv_bar[r] += ebar[r]
            ovbar[r] = -ebar[r]
        _cross_acc(a[i], arbar, om_bar, 1.0)      # ȧ_i = Ω_i × a_i
        _cross_acc(arbar, Om[i], abar[i], 1.0)
        _cross_acc(o[i], ovbar, om_bar, 1.0)      # ȯ_i = Ω_i × o_i − WO_i
        _cross_acc(ovbar, Om[i], obar[i], 1.0)
        for r in range(3):
            wo_bar[r] -= ovbar[r]
    for i in range(n):
        acc = 0.0
        for r in range(3):
            linbar[r] = tipv_bar[r] * qd[i] + Jbar[3 + r, i]
            acc += tipv_bar[r] * lin[i, r]
            abar[i, r] += Jbar[r, i]
        qdbar[i] += acc
        _cross_acc(lev[i], linbar, abar[i], 1.0)  # lin_i = a_i × lev_i
        _cross_acc(linbar, a[i], levbar[i], 1.0)
        for r in range(3):                        # lev_i = p − o_i
            pbar[r] += levbar[i, r]
            obar[i, r] -= levbar[i, r]
    # ∂/∂q_k: a_k · (Σ_{i>k} [a_i × ā_i + o_i × ō_i] − o_k × Σ_{i>k} ō_i + (p − o_k) × p̄ + r),
    # r the axial vector of R R̄ᵀ's antisymmetric part (⟨R̄, [a]× R⟩ = a · r).
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(3):
                acc += R[r, k] * Rbar[c, k]
            X[r, c] = acc
    rvec[0] = X[1, 2] - X[2, 1]
    rvec[1] = X[2, 0] - X[0, 2]
    rvec[2] = X[0, 1] - X[1, 0]
    for k in range(n - 1, -1, -1):
        for r in range(3):
            v[r] = s1[r] + rvec[r]
        _cross_acc(o[k], s2, v, -1.0)
        for r in range(3):
            lv[r] = p[r] - o[k, r]
        _cross_acc(lv, pbar, v, 1.0)
        qbar[k] += a[k, 0] * v[0] + a[k, 1] * v[1] + a[k, 2] * v[2]
        _cross_acc(a[k], abar[k], s1, 1.0)
        _cross_acc(o[k], obar[k], s1, 1.0)
        for r in range(3):
            s2[r] += obar[k, r]


# ---------------------------------------------------------------------------------------------
# The rotation vector of a rotation matrix (taskspaces.pose.rotation_log) and its adjoint.


@numba.njit(cache=True, inline="always")
def _log_terms(M):
    v0 = 0.5 * (M[2, 1] - M[1, 2])
    v1 = 0.5 * (M[0, 2] - M[2, 0])
    v2 = 0.5 * (M[1, 0] - M[0, 1])
    c = 0.5 * (M[0, 0] + M[1, 1] + M[2, 2] - 1.0)
    s2 = v0 * v0 + v1 * v1 + v2 * v2
    s = math.sqrt(s2 + 1e-30)
    theta = math.atan2(s, c)
    return v0, v1, v2, c, s2, s, theta


@numba.njit(cache=True)
def _rotation_log(M, y):
    v0, v1, v2, c, s2, s, theta = _log_terms(M)
    ratio = 1.0 + s2 / 6.0 if s2 < 1e-12 else theta / s
    y[0], y[1], y[2] = v0 * ratio, v1 * ratio, v2 * ratio


@numba.njit(cache=True)
def _rotation_log_adjoint(M, ybar, Mbar):
    """Mbar (3, 3) = ∂⟨ȳ, log M⟩/∂M (overwritten)."""
    v0, v1, v2, c, s2, s, theta = _log_terms(M)
    small = s2 < 1e-12
    ratio = 1.0 + s2 / 6.0 if small else theta / s
    ratio_bar = ybar[0] * v0 + ybar[1] * v1 + ybar[2] * v2
    vb0, vb1, vb2 = ybar[0] * ratio, ybar[1] * ratio, ybar[2] * ratio
    c_bar = 0.0
    if small:
        s2_bar = ratio_bar / 6.0
    else:
        theta_bar = ratio_bar / s
        s_bar = -ratio_bar * theta / (s * s)
        denom = s * s + c * c
        s_bar += theta_bar * c / denom
        c_bar = -theta_bar * s / denom
        s2_bar = s_bar / (2.0 * s)
    vb0 += 2.0 * s2_bar * v0
    vb1 += 2.0 * s2_bar * v1
    vb2 += 2.0 * s2_bar * v2
    for r in range(3):
        for k in range(3):
            Mbar[r, k] = 0.5 * c_bar if r == k else 0.0
    Mbar[2, 1] += 0.5 * vb0
    Mbar[1, 2] -= 0.5 * vb0
    Mbar[0, 2] += 0.5 * vb1
    Mbar[2, 0] -= 0.5 * vb1
    Mbar[1, 0] += 0.5 * vb2
    Mbar[0, 1] -= 0.5 * vb2


# ---------------------------------------------------------------------------------------------
# One step of one sample: maps, experts, product.


@numba.njit(cache=True)
def _policy_at(x, t, i, ts, eps_ti, kinds, dims, has_pose, fR, fp, axes, Kx, Kx2, JA, off, Rl, po, Ra,
               Kt, kt, St, prior, st, sc):
    """The policy's sample sc[12] at state x (2n) and step t for sample i; the intermediates the
    adjoint needs go to the stored arrays st[·][i, ts] (_stored_arrays), the rest to the scratch
    sc (_scratch_arrays). False if Λ is not positive definite."""
    n = axes.shape[0]
    R, p, a, o = st[0][i, ts], st[1][i, ts], st[2][i, ts], st[3][i, ts]
    lin, lev, Om, ar, e = st[4][i, ts], st[5][i, ts], st[6][i, ts], st[7][i, ts], st[8][i, ts]
    Jp, Zp, Mrot, Wm, Rw = st[9][i, ts], st[10][i, ts], st[11][i, ts], st[12][i, ts], st[13][i, ts]
    L, mu, v = st[14][i, ts], st[15][i, ts], st[16][i, ts]
    Jc, bc, tipv, G, T33, vs, Yp, Bp, Mean, Lam, h, tmp, u = sc
    q, qd = x[:n], x[n:]
    if has_pose:
        _chain_forward(q, qd, fR, fp, axes, Kx, Kx2, R, p, a, o, Jc, bc, lin, lev, Om, ar, e, tipv, G, T33, vs)
    for ii in range(n):
        h[ii] = 0.0
        for jj in range(n):
            Lam[ii, jj] = prior if ii == jj else 0.0
    for m in range(kinds.shape[0]):
        d = dims[m]
        if kinds[m] == AFFINE:
            for r in range(d):
                acc = off[m, i, r]
                for c in range(n):
                    acc += JA[m, i, r, c] * q[c]
                    Jp[m, r, c] = JA[m, i, r, c]
                Yp[m, r] = acc
                Bp[m, r] = 0.0
        else:
            for r in range(3):
                acc = 0.0
                for c in range(3):
                    acc += Rl[m, i, r, c] * (p[c] - po[m, i, c])
                Yp[m, r] = acc
                for c in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += Ra[m, i, r, k] * R[k, c]
                    Mrot[m, r, c] = acc
            _rotation_log(Mrot[m], Yp[m, 3:6])
            for r in range(3):
                for c in range(n):
                    acc_l, acc_a = 0.0, 0.0
                    for k in range(3):
                        acc_l += Rl[m, i, r, k] * Jc[3 + k, c]
                        acc_a += Ra[m, i, r, k] * Jc[k, c]
                    Jp[m, r, c] = acc_l
                    Jp[m, 3 + r, c] = acc_a
                acc_l, acc_a = 0.0, 0.0
                for k in range(3):
                    acc_l += Rl[m, i, r, k] * bc[3 + k]
                    acc_a += Ra[m, i, r, k] * bc[k]
                Bp[m, r] = acc_l
                Bp[m, 3 + r] = acc_a
        for r in range(d):
            Zp[m, r] = Yp[m, r]
            acc = 0.0
            for c in range(n):
                acc += Jp[m, r, c] * qd[c]
            Zp[m, d + r] = acc
        for r in range(d):  # μ_p = k_p(t) − K_p(t) z_p
            acc = kt[m, t, r]
            for c in range(2 * d):
                acc -= Kt[m, t, r, c] * Zp[m, c]
            Mean[m, r] = acc
        for r in range(d):  # [W_p, r_p] = S_p⁻¹ [J_p, μ_p − b_p] (forward substitution)
            for c in range(n):
                acc = Jp[m, r, c]
                for k in range(r):
                    acc -= St[m, t, r, k] * Wm[m, k, c]
                Wm[m, r, c] = acc / St[m, t, r, r]
            acc = Mean[m, r] - Bp[m, r]
            for k in range(r):
                acc -= St[m, t, r, k] * Rw[m, k]
            Rw[m, r] = acc / St[m, t, r, r]
        for ii in range(n):  # Λ += W_pᵀ W_p, h += W_pᵀ r_p
            acc = 0.0
            for k in range(d):
                acc += Wm[m, k, ii] * Rw[m, k]
            h[ii] += acc
            for jj in range(n):
                acc = 0.0
                for k in range(d):
                    acc += Wm[m, k, ii] * Wm[m, k, jj]
                Lam[ii, jj] += acc
    if not _cholesky(Lam, L):
        return False
    _solve_lower(L, h, tmp)
    _solve_upper_t(L, tmp, mu)
    _solve_upper_t(L, eps_ti, v)
    for c in range(n):
        u[c] = mu[c] + v[c]
    return True


def _stored_arrays(n_times, N, n, P, dmax):
    """What a step leaves for the adjoint, per (time, sample): the chain's R, p, axes, origins and
    recursion terms; per map J_p, z_p, the rotation of its log, W_p = S_p⁻¹ J_p, r_p; the product's
    L, μ, v. n_times = 1 (no adjoint to come): one slot per sample, reused at every step."""
    e = lambda *shape: np.empty((N, n_times) + shape)  # a sample's steps contiguous
    return (e(3, 3), e(3), e(n, 3), e(n, 3), e(n, 3), e(n, 3), e(n, 3), e(n, 3), e(n, 3),
            e(P, dmax, n), e(P, 2 * dmax), e(P, 3, 3), e(P, dmax, n), e(P, dmax), e(n, n), e(n), e(n))


@numba.njit(cache=True)
def _scratch_arrays(n, P, dmax):
    return (np.empty((6, n)), np.empty(6), np.empty(3), np.empty((3, 3)), np.empty((3, 3)), np.empty((16, 3)),
            np.empty((P, dmax)), np.empty((P, dmax)), np.empty((P, dmax)), np.empty((n, n)), np.empty(n),
            np.empty(n), np.empty(n))


@numba.njit(cache=True, nogil=True)
def _rollout_forward(kinds, dims, has_pose, fR, fp, axes, Kx, Kx2, JA, off, Rl, po, Ra, Kt, kt, St, prior,
                     A, B, xi0, eps, eta, sigma, X, U, Z, st, with_commands, first, stop):
    """X (T, N, 2n), U (T, N, n), Z (T, N, D) filled for the samples first … stop − 1, the
    adjoint's intermediates into st (_stored_arrays); Z per space [y_p, ẏ_p] or, with_commands,
    [y_p, ẏ_p, J_p u + J̇_p q̇]. False if a precision is not positive definite (X, U, Z then hold
    NaN from that sample's step on)."""
    T, N, n = eps.shape
    P, dmax = kinds.shape[0], Kt.shape[2]
    sc = _scratch_arrays(n, P, dmax)
    u, Bp, Zp_all, Jp_all = sc[12], sc[7], st[10], st[9]
    every_step = st[0].shape[1] > 1
    ok = True
    for i in range(first, stop):
        for j in range(2 * n):
            X[0, i, j] = xi0[i, j]
        for t in range(T):
            ts = t if every_step else 0
            if not _policy_at(X[t, i], t, i, ts, eps[t, i], kinds, dims, has_pose, fR, fp, axes, Kx, Kx2, JA, off,
                              Rl, po, Ra, Kt, kt, St, prior, st, sc):
                ok = False
                X[t:, i] = np.nan
                U[t:, i] = np.nan
                Z[t:, i] = np.nan
                if every_step:  # the adjoint of a failed sample is NaN, not stale memory
                    st[14][i, t:] = np.nan
                    st[15][i, t:] = np.nan
                    st[16][i, t:] = np.nan
                break
            col = 0
            for m in range(P):
                for r in range(2 * dims[m]):
                    Z[t, i, col] = Zp_all[i, ts, m, r]
                    col += 1
                if with_commands:
                    for r in range(dims[m]):
                        acc = Bp[m, r]
                        for c in range(n):
                            acc += Jp_all[i, ts, m, r, c] * u[c]
                        Z[t, i, col] = acc
                        col += 1
            for c in range(n):
                U[t, i, c] = u[c]
            if t + 1 < T:
                _linear_step(A, B, X[t, i], u, sigma[i], eta[t, i], X[t + 1, i])
    return ok


@numba.njit(cache=True, nogil=True)
def _rollout_backward(kinds, dims, has_pose, fR, fp, axes, Kx, Kx2, JA, off, Rl, po, Ra, Kt, kt, St, prior,
                      A, B, eps, X, GX, GU, GZ, st, with_commands, gK, gk, gS, gxi0, first, stop):
    """Gradients of the experts' terms gK (P, T, dmax, 2dmax), gk, gS (lower parts; accumulated
    over the samples first … stop − 1) and of their initial states gxi0 (N, 2n) from the loss's
    gradients GX, GU, GZ of the outputs and the forward pass's intermediates st."""
    T, N, n = eps.shape
    P, dmax = kinds.shape[0], Kt.shape[2]
    vs, X33 = np.empty((16, 3)), np.empty((3, 3))
    lam_next, lam = np.zeros(2 * n), np.zeros(2 * n)
    ubar, avec, hbar = np.empty(n), np.empty(n), np.empty(n)
    Lbar, Lambar, Wu, Vu = np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n))
    Wbar, rbar, Gm, zbar = np.empty((dmax, n)), np.empty(dmax), np.empty((dmax, n + 1)), np.empty(2 * dmax)
    Jbar, bbar, Rbar, pbar = np.empty((6, n)), np.empty(6), np.empty((3, 3)), np.empty(3)
    Mbar, u = np.empty((3, 3)), np.empty(n)
    width = 3 if with_commands else 2  # features per task dimension: y, ẏ (and ÿ)
    abar, obar, levbar = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    for i in range(first, stop):
        for j in range(2 * n):
            lam_next[j] = 0.0
        for t in range(T - 1, -1, -1):
            last = t + 1 >= T
            R, p, a, o = st[0][i, t], st[1][i, t], st[2][i, t], st[3][i, t]
            lin, lev, Om, ar, e = st[4][i, t], st[5][i, t], st[6][i, t], st[7][i, t], st[8][i, t]
            Jp, Zp, Mrot, Wm, Rw = st[9][i, t], st[10][i, t], st[11][i, t], st[12][i, t], st[13][i, t]
            L, mu, v = st[14][i, t], st[15][i, t], st[16][i, t]
            _costate(A, B, GX[t, i], GU[t, i], lam_next, last, lam, ubar)
            if with_commands:  # ÿ_p = J_p u + b_p: ū += J_pᵀ ÿ̄_p (u recomputed: cheaper than a kept copy of U)
                for c in range(n):
                    u[c] = mu[c] + v[c]
                col = 0
                for m in range(P):
                    d = dims[m]
                    for c in range(n):
                        acc = 0.0
                        for r in range(d):
                            acc += Jp[m, r, c] * GZ[t, i, col + 2 * d + r]
                        ubar[c] += acc
                    col += 3 * d
            _product_sample_adjoint(L, v, mu, ubar, avec, hbar, Lbar, Lambar, Wu, Vu)
            for r in range(6):
                bbar[r] = 0.0
                for c in range(n):
                    Jbar[r, c] = 0.0
            for r in range(3):
                pbar[r] = 0.0
                for c in range(3):
                    Rbar[r, c] = 0.0
            col = 0
            for m in range(P):
                d = dims[m]
                # Λ = Σ Wᵀ W + λI, h = Σ Wᵀ r: W̄ = 2 W Λ̄ + r h̄ᵀ, r̄ = W h̄.
                for r in range(d):
                    acc_r = 0.0
                    for c in range(n):
                        acc = 0.0
                        for k in range(n):
                            acc += Wm[m, r, k] * Lambar[k, c]
                        Wbar[r, c] = 2.0 * acc + Rw[m, r] * hbar[c]
                        acc_r += Wm[m, r, c] * hbar[c]
                    rbar[r] = acc_r
                # [W, r] = S⁻¹ [J, μ − b]: Gm = S⁻ᵀ [W̄, r̄] (back substitution) = [J̄, (μ − b)̄];
                # S̄ = −tril(Gm [W, r]ᵀ).
                for r in range(d - 1, -1, -1):
                    for c in range(n + 1):
                        acc = Wbar[r, c] if c < n else rbar[r]
                        for k in range(r + 1, d):
                            acc -= St[m, t, k, r] * Gm[k, c]
                        Gm[r, c] = acc / St[m, t, r, r]
                for r in range(d):
                    for c in range(r + 1):
                        acc = Gm[r, n] * Rw[m, c]
                        for k in range(n):
                            acc += Gm[r, k] * Wm[m, c, k]
                        gS[m, t, r, c] -= acc
                # μ_p = k − K z_p: k̄ = μ̄, K̄ = −μ̄ zᵀ, z̄ = −Kᵀ μ̄ + the features' gradient.
                for c in range(2 * d):
                    acc = GZ[t, i, col + c]
                    for r in range(d):
                        acc -= Kt[m, t, r, c] * Gm[r, n]
                    zbar[c] = acc
                for r in range(d):
                    gk[m, t, r] += Gm[r, n]
                    for c in range(2 * d):
                        gK[m, t, r, c] -= Gm[r, n] * Zp[m, c]
                # z_p = [y_p, J_p q̇]: q̇̄ += J_pᵀ ẏ̄, J̄_p += ẏ̄ q̇ᵀ (into Gm's J̄ columns);
                # ÿ_p = J_p u + b_p: J̄_p += ÿ̄ uᵀ, b̄_p += ÿ̄ (below, as −(μ − b)̄).
                for c in range(n):
                    acc = 0.0
                    for r in range(d):
                        acc += Jp[m, r, c] * zbar[d + r]
                        Gm[r, c] += zbar[d + r] * X[t, i, n + c]
                    lam[n + c] += acc
                if with_commands:
                    for r in range(d):
                        abar_r = GZ[t, i, col + 2 * d + r]
                        Gm[r, n] -= abar_r
                        for c in range(n):
                            Gm[r, c] += abar_r * u[c]
                col += width * d
                if kinds[m] == AFFINE:  # y = J q + offset, J constant
                    for c in range(n):
                        acc = 0.0
                        for r in range(d):
                            acc += JA[m, i, r, c] * zbar[r]
                        lam[c] += acc
                    continue
                # Pose map: y = [R_l (p − p_o), log(R_a R)], J_p = [R_l J_v; R_a J_ω], b_p likewise
                # (b̄_p = −(μ − b)̄).
                _rotation_log_adjoint(Mrot[m], zbar[3:6], Mbar)
                for r in range(3):
                    for c in range(3):
                        pbar[c] += Rl[m, i, r, c] * zbar[r]
                        acc = 0.0
                        for k in range(3):
                            acc += Ra[m, i, k, r] * Mbar[k, c]
                        Rbar[r, c] += acc
                    for c in range(n):
                        acc_l, acc_a = 0.0, 0.0
                        for k in range(3):
                            acc_l += Rl[m, i, k, r] * Gm[k, c]
                            acc_a += Ra[m, i, k, r] * Gm[3 + k, c]
                        Jbar[3 + r, c] += acc_l
                        Jbar[r, c] += acc_a
                    acc_l, acc_a = 0.0, 0.0
                    for k in range(3):
                        acc_l -= Rl[m, i, k, r] * Gm[k, n]
                        acc_a -= Ra[m, i, k, r] * Gm[3 + k, n]
                    bbar[3 + r] += acc_l
                    bbar[r] += acc_a
            if has_pose:
                _chain_adjoint(X[t, i, n:], R, p, a, o, lin, lev, Om, ar, e, Jbar, bbar, Rbar, pbar,
                               lam[:n], lam[n:], abar, obar, levbar, vs, X33)
            for j in range(2 * n):
                lam_next[j] = lam[j]
        for j in range(2 * n):
            gxi0[i, j] = lam_next[j]


# ---------------------------------------------------------------------------------------------
# torch glue.


def _chain_arrays(chain):
    """(fixed rotations (n+1, 3, 3), fixed offsets (n+1, 3), joint axes (n, 3), K, K² (n, 3, 3)):
    the chain as F_0 J_0 F_1 … J_{n−1} F_n, identity where two joints are adjacent."""
    fR, fp, axes, K, K2 = [], [], [], [], []
    R0, p0 = np.eye(3), np.zeros(3)
    for step in chain._steps:
        if step[0] == "fixed":
            R1, p1 = step[1].numpy(), step[2].numpy()
            R0, p0 = R0 @ R1, p0 + R0 @ p1
        else:
            fR.append(R0)
            fp.append(p0)
            R0, p0 = np.eye(3), np.zeros(3)
            axes.append(step[1].numpy())
            K.append(step[2].numpy())
            K2.append(step[3].numpy())
    fR.append(R0)
    fp.append(p0)
    return tuple(np.ascontiguousarray(np.array(x, dtype=np.float64)) for x in (fR, fp, axes, K, K2))


def _pose_map_type():
    from ..taskspaces.pose import PoseMap
    return PoseMap


def kinematic_rollout_supports(policy, dynamics) -> bool:
    """True when rollout_kinematic_product runs `policy` on `dynamics`: a TimeProductOfPolicies
    over affine maps (joint space, fixed or object frames) and angular-velocity PoseMaps of one
    chain through all the joints, on a DoubleIntegrator in the joint positions (exact types: a
    subclass may compute something else)."""
    from ..policies.task_product import TimeProductOfPolicies
    from .double_integrator import DoubleIntegrator
    from ..taskspaces.affine import is_affine
    if type(policy) is not TimeProductOfPolicies or type(dynamics) is not DoubleIntegrator:
        return False
    n = policy.control_dim
    if dynamics.dim != n:
        return False
    chains = []
    for m in policy.task_maps:
        if type(m) is _pose_map_type():
            if m.velocity != "angular" or m.chain.n_joints != n:
                return False
            chains.append(m.chain)
        elif not is_affine(m) or m.dim != n:
            return False
    return all(c is chains[0] or c.config() == chains[0].config() for c in chains)


class _MapArrays:
    """The task maps' per-sample data for the kernels: affine (J, offset), pose (R_l, p_o, R_a)."""

    def __init__(self, policy, contexts, n_samples: int):
        from ..taskspaces.affine import affine_terms
        P, n = len(policy.task_maps), policy.control_dim
        dims = [m.dim for m in policy.task_maps]
        self.dmax = max(dims)
        self.kinds = np.array([POSE if isinstance(m, _pose_map_type()) else AFFINE for m in policy.task_maps],
                              dtype=np.int64)
        self.dims = np.array(dims, dtype=np.int64)
        N = n_samples
        self.JA = np.zeros((P, N, self.dmax, n))
        self.off = np.zeros((P, N, self.dmax))
        self.Rl = np.zeros((P, N, 3, 3))
        self.po = np.zeros((P, N, 3))
        self.Ra = np.zeros((P, N, 3, 3))
        ctx = None if contexts is None else np.asarray(contexts, float)
        pose_chain = None
        for j, m in enumerate(policy.task_maps):
            if self.kinds[j] == AFFINE:
                (J,), (offset,) = affine_terms([m], ctx, N)
                self.JA[j, :, :m.dim], self.off[j, :, :m.dim] = J, offset
                continue
            pose_chain = m.chain
            R_ref = m.R_ref.numpy()
            if m.in_object_frame:
                if ctx is None:
                    raise ValueError("context: a PoseMap in an object's frame needs the object pose [p (3), R (9)]")
                p_o, R_o = ctx[:, :3], ctx[:, 3:12].reshape(-1, 3, 3)
                self.Rl[j] = np.transpose(R_o, (0, 2, 1))
                self.po[j] = p_o
                self.Ra[j] = R_ref.T @ np.transpose(R_o, (0, 2, 1))
            else:
                self.Rl[j] = np.eye(3)
                self.Ra[j] = R_ref.T
        self.has_pose = pose_chain is not None
        self.chain = _chain_arrays(pose_chain) if self.has_pose else (
            np.tile(np.eye(3), (n + 1, 1, 1)), np.zeros((n + 1, 3)), np.zeros((n, 3)), np.zeros((n, 3, 3)),
            np.zeros((n, 3, 3)))

    def args(self):
        fR, fp, axes, K, K2 = self.chain
        return (self.kinds, self.dims, self.has_pose, fR, fp, axes, K, K2, self.JA, self.off, self.Rl, self.po,
                self.Ra)


def _padded_terms(terms, dims, dmax):
    P, T = len(terms), terms[0][0].shape[0]
    Kt, kt, St = np.zeros((P, T, dmax, 2 * dmax)), np.zeros((P, T, dmax)), np.zeros((P, T, dmax, dmax))
    for j, (K, k, S) in enumerate(terms):
        d = dims[j]
        Kt[j, :, :d, :2 * d] = K.detach().numpy()
        kt[j, :, :d] = k.detach().numpy()
        St[j, :, :d, :d] = S.detach().numpy()
    return Kt, kt, St


_POOL = None  # (pid, ThreadPoolExecutor): the kernels release the GIL, samples run on threads


def _sample_ranges(N):
    """Contiguous sample ranges, one per thread (torch's thread count, at most one per core)."""
    k = max(1, min(N, os.cpu_count() or 1, torch.get_num_threads()))
    edges = np.linspace(0, N, k + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def _run_on_threads(fn, ranges):
    """fn(first, stop) for each range; on a thread pool made in this process (a pool inherited
    through fork has no threads)."""
    global _POOL
    if len(ranges) == 1:
        return [fn(*ranges[0])]
    if _POOL is None or _POOL[0] != os.getpid():
        _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=os.cpu_count() or 1, thread_name_prefix="kinematic"))
    return [f.result() for f in [_POOL[1].submit(fn, *r) for r in ranges]]


class _KinematicProductRollout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, maps, prior, A, B, with_commands, xi0, eps, eta, sigma, *flat_terms):
        terms = [flat_terms[3 * j:3 * j + 3] for j in range(len(flat_terms) // 3)]
        Kt, kt, St = _padded_terms(terms, maps.dims, maps.dmax)
        eps_np = np.ascontiguousarray(eps.detach().numpy(), dtype=np.float64)
        T, N, n = eps_np.shape
        X, U = np.empty((T, N, 2 * n)), np.empty((T, N, n))
        Z = np.empty((T, N, int((3 if with_commands else 2) * maps.dims.sum())))
        adjoint = any(ctx.needs_input_grad)
        st = _stored_arrays(T if adjoint else 1, N, n, len(maps.dims), maps.dmax)
        args = (*maps.args(), Kt, kt, St, prior, A, B, np.ascontiguousarray(xi0.detach().numpy()), eps_np,
                np.ascontiguousarray(eta.detach().numpy(), dtype=np.float64),
                np.ascontiguousarray(sigma.detach().numpy(), dtype=np.float64), X, U, Z, st, with_commands)
        _run_on_threads(lambda first, stop: _rollout_forward(*args, first, stop), _sample_ranges(N))
        ctx.maps, ctx.prior, ctx.A, ctx.B, ctx.with_commands = maps, prior, A, B, with_commands
        ctx.arrays = (Kt, kt, St, eps_np, X.copy() if adjoint else None, st if adjoint else None)
        ctx.feature_dim = Z.shape[2]
        return torch.from_numpy(X), torch.from_numpy(U), torch.from_numpy(Z)

    @staticmethod
    @once_differentiable
    def backward(ctx, gX, gU, gZ):
        Kt, kt, St, eps_np, X, st = ctx.arrays
        ctx.arrays = None  # the stored intermediates go with the graph
        T, N, n = eps_np.shape
        grad = lambda g, shape: (np.zeros(shape) if g is None
                                 else np.ascontiguousarray(g.detach().numpy(), dtype=np.float64))
        GX, GU, GZ = grad(gX, X.shape), grad(gU, (T, N, n)), grad(gZ, (T, N, ctx.feature_dim))
        gxi0 = np.zeros((N, 2 * n))

        def run(first, stop):  # each range sums its own samples' gradients
            gK, gk, gS = np.zeros_like(Kt), np.zeros_like(kt), np.zeros_like(St)
            _rollout_backward(*ctx.maps.args(), Kt, kt, St, ctx.prior, ctx.A, ctx.B, eps_np, X, GX, GU, GZ, st,
                              ctx.with_commands, gK, gk, gS, gxi0, first, stop)
            return gK, gk, gS
        parts = _run_on_threads(run, _sample_ranges(N))
        gK, gk, gS = (sum(part[j] for part in parts) for j in range(3))
        grads = []
        for j, d in enumerate(ctx.maps.dims):
            grads += [torch.from_numpy(gK[j, :, :d, :2 * d].copy()), torch.from_numpy(gk[j, :, :d].copy()),
                      torch.from_numpy(gS[j, :, :d, :d].copy())]
        return (None, None, None, None, None, torch.from_numpy(gxi0), None, None, None, *grads)


def rollout_kinematic_product(policy, dynamics, xi0, policy_noise, force_noise_std, force_noise, contexts=None,
                              terms=None, command_features: bool = False):
    """States (T, N, 2n), commands (T, N, n) and task-space features (T, N, Σ 2 d_p: [y_p, ẏ_p] per
    map; command_features: Σ 3 d_p, [y_p, ẏ_p, ÿ_p = J_p u + J̇_p q̇]) of rollouts of a
    TimeProductOfPolicies (kinematic_rollout_supports) through a DoubleIntegrator, differentiable
    in the experts' parameters (through `terms`, default policy.terms at the rollout's phases) and
    in xi0 (N, 2n). policy_noise, force_noise (T, N, n); force_noise_std (N,); contexts (N, c)."""
    if not kinematic_rollout_supports(policy, dynamics):
        raise ValueError("policy: expected a TimeProductOfPolicies over affine maps and angular PoseMaps of one "
                         "chain, on a DoubleIntegrator (see kinematic_rollout_supports)")
    eps = torch.as_tensor(policy_noise, dtype=torch.float64)
    n = policy.control_dim
    if eps.ndim != 3 or eps.shape[2] != n:
        raise ValueError(f"policy_noise: expected (T, N, {n}), got {tuple(eps.shape)}")
    T, N, _ = eps.shape
    shapes = {"xi0": (xi0, (N, 2 * n)), "force_noise": (force_noise, (T, N, n)),
              "force_noise_std": (force_noise_std, (N,))}
    if contexts is not None:
        shapes["contexts"] = (contexts, (N, policy.context_dim))
    for name, (value, shape) in shapes.items():
        if tuple(torch.as_tensor(value).shape) != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {tuple(torch.as_tensor(value).shape)}")
        if name != "xi0" and isinstance(value, torch.Tensor) and value.requires_grad:
            raise ValueError(f"{name}: the compiled adjoint gives no gradient in it (use the torch graph)")
    if terms is None:
        terms = policy.terms(policy.step_phase(T))
    for j, (K, k, S) in enumerate(terms):
        if K.shape[0] != T or k.shape[0] != T or S.shape[0] != T:
            raise ValueError(f"terms[{j}]: expected {T} steps, as the noise, got {K.shape[0]}")
    maps = _MapArrays(policy, None if contexts is None else torch.as_tensor(contexts).detach().numpy(), N)
    flat = [x for term in terms for x in term]
    return _KinematicProductRollout.apply(maps, float(policy.prior_precision), np.asarray(dynamics.A, float),
                                          np.asarray(dynamics.B, float), bool(command_features),
                                          torch.as_tensor(xi0, dtype=torch.float64),
                                          eps, torch.as_tensor(force_noise, dtype=torch.float64),
                                          torch.as_tensor(force_noise_std, dtype=torch.float64), *flat)
