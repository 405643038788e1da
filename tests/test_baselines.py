"""Baselines: cross-checks against independent implementations and brute force."""

import itertools

import numpy as np
import pytest

from gamp_drake.baselines import (GaussianMixture, LeftRightHMM, ProMP, fit_gmr_lqt, fit_hmm_lqt,
                                  forward_backward, linear_quadratic_tracker)
from gamp_drake.dynamics import DoubleIntegrator, DynamicsParameters, GaussianInitialState
from gamp_drake.policies import NormalizedGaussianBasis, phase_of_steps
from gamp_drake.training import TrajectoryGenerator, fit_behaviour_cloning


def mp_basis(n):
    """movement_primitives' RBFs: centres linspace(0, 1, n), variance h = −1/(8 n² ln 0.7)."""
    return NormalizedGaussianBasis(n, width=np.sqrt(-1.0 / (8.0 * n ** 2 * np.log(0.7))))


def test_promp_moments_and_conditioning_match_movement_primitives(letter_g):
    mp = pytest.importorskip("movement_primitives.promp")
    n = 12
    ours = ProMP.fit(letter_g, basis=mp_basis(n), reg=1e-8)
    theirs = mp.ProMP(n_dims=2, n_weights_per_dim=n).from_weight_distribution(ours.weight_mean,
                                                                                ours.weight_cov)
    T = np.linspace(0, 2.0, 200)
    phase = T / T[-1]
    np.testing.assert_allclose(ours.mean_trajectory(phase), theirs.mean_trajectory(T.copy()), atol=1e-10)
    np.testing.assert_allclose(np.einsum("tii->ti", ours.cov_trajectory(phase)),
                               theirs.var_trajectory(T.copy()), atol=1e-10)
    y, y_cov = np.array([0.05, -0.1]), 1e-4 * np.eye(2)
    ours_c = ours.condition_position(y, y_cov, phase=0.4)
    theirs_c = theirs.condition_position(y, y_cov, t=0.8, t_max=2.0)
    np.testing.assert_allclose(ours_c.weight_mean, theirs_c.weight_mean, atol=1e-8)
    np.testing.assert_allclose(ours_c.weight_cov, theirs_c.weight_cov, atol=1e-10)
    # Fitting the same demonstrations (their EM vs our regularized ML) gives the same mean motion.
    fitted = mp.ProMP(n_dims=2, n_weights_per_dim=n)
    fitted.imitate(np.tile(T, (letter_g.n_demos, 1)), letter_g.positions)
    np.testing.assert_allclose(ours.mean_trajectory(phase), fitted.mean_trajectory(T.copy()), atol=5e-3)


def test_promp_conditioning_passes_through_the_via_point(letter_g):
    promp = ProMP.fit(letter_g)
    via = np.array([0.1, 0.0])
    cond = promp.condition_position(via, phase=0.5)
    np.testing.assert_allclose(cond.mean_trajectory([0.5])[0], via, atol=1e-6)
    assert np.trace(cond.cov_trajectory([0.5])[0]) < 1e-6 * np.trace(promp.cov_trajectory([0.5])[0])


def test_promp_controller_reproduces_its_state_distribution(letter_g):
    promp = ProMP.fit(letter_g)
    dyn = DoubleIntegrator(2, letter_g.dt)
    phase = phase_of_steps(letter_g.n_steps)
    mean, cov = promp.state_distribution(phase)
    start = GaussianInitialState(mean[0], cov[0] + 1e-12 * np.eye(4))
    gen = TrajectoryGenerator(promp.controller(dyn, letter_g.n_steps), dyn, start, letter_g.n_steps)
    states, _ = gen.sample([DynamicsParameters()], 4000, seed=0)
    std = np.sqrt(np.einsum("tii->ti", cov))
    # Mean within a few standard errors, standard deviations within 6 % (4000 samples).
    assert np.all(np.abs(states[0].mean(0) - mean) < 5 * std / np.sqrt(4000) + 1e-6)
    np.testing.assert_allclose(states[0].std(0)[5:], std[5:], rtol=0.06)


def test_gmr_matches_the_gmr_package():
    gmr = pytest.importorskip("gmr")
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 1, 600)
    x = np.stack([t, np.sin(6 * t) + 0.05 * rng.standard_normal(600),
                  np.cos(6 * t) + 0.05 * rng.standard_normal(600)], 1)
    ours = GaussianMixture.fit(x, 5, reg=1e-6)
    theirs = gmr.GMM(5, priors=ours.priors, means=ours.means, covariances=ours.covs)
    query = np.linspace(0.05, 0.95, 7)[:, None]
    mean, cov = ours.condition([0], query)
    for q, m, c in zip(query, mean, cov):
        mvn = theirs.condition([0], q).to_mvn()
        np.testing.assert_allclose(m, mvn.mean, atol=1e-10)
        np.testing.assert_allclose(c, mvn.covariance, atol=1e-10)
    np.testing.assert_allclose(mean[:, 0], np.sin(6 * query[:, 0]), atol=0.1)


def test_em_is_monotone_and_recovers_separated_clusters():
    rng = np.random.default_rng(1)
    centres = np.array([[0, 0], [5, 0], [0, 5]])
    x = np.concatenate([c + 0.3 * rng.standard_normal((200, 2)) for c in centres])
    gmm = GaussianMixture.fit(x, 3, seed=2)
    assert np.all(np.diff(gmm.log_likelihoods) > -1e-8)
    order = np.argsort(gmm.means[:, 0] + 10 * gmm.means[:, 1])
    np.testing.assert_allclose(gmm.means[order], centres, atol=0.1)
    np.testing.assert_allclose(gmm.priors, 1 / 3, atol=0.01)


def test_lqt_matches_brute_force_quadratic_program():
    rng = np.random.default_rng(3)
    dyn = DoubleIntegrator(2, 0.1)
    T, n, du = 6, 4, 2
    r = rng.standard_normal((T, n))
    L = rng.standard_normal((T, n, n))
    Q = L @ L.transpose(0, 2, 1) + 0.1 * np.eye(n)
    R = 0.3
    xi0 = rng.standard_normal(n)
    K, k = linear_quadratic_tracker(dyn.A, dyn.B, r, Q, R)
    # Brute force: ξ = Φ ξ0 + Γ u stacked over the horizon; minimize the quadratic in u.
    Phi = np.concatenate([np.linalg.matrix_power(dyn.A, t) for t in range(T)])
    Gamma = np.zeros((T * n, (T - 1) * du))
    for t in range(1, T):
        for s in range(t):
            Gamma[t * n:(t + 1) * n, s * du:(s + 1) * du] = np.linalg.matrix_power(dyn.A, t - 1 - s) @ dyn.B
    Qb = np.zeros((T * n, T * n))
    for t in range(T):
        Qb[t * n:(t + 1) * n, t * n:(t + 1) * n] = Q[t]
    H = Gamma.T @ Qb @ Gamma + R * np.eye((T - 1) * du)
    u_star = np.linalg.solve(H, Gamma.T @ Qb @ (r.ravel() - Phi @ xi0))
    xi, u = xi0.copy(), []
    for t in range(T - 1):
        u.append(-K[t] @ xi + k[t])
        xi = dyn.A @ xi + dyn.B @ u[-1]
    np.testing.assert_allclose(np.concatenate(u), u_star, atol=1e-9)


def test_forward_backward_matches_enumeration():
    rng = np.random.default_rng(4)
    K, T = 3, 4
    init = np.array([0.6, 0.3, 0.1])
    trans = rng.dirichlet(np.ones(K), size=K)
    log_e = rng.normal(size=(T, K))
    la, lb, ll = forward_backward(np.log(init), trans, log_e)
    probs, post = 0.0, np.zeros((T, K))
    for seq in itertools.product(range(K), repeat=T):
        p = init[seq[0]] * np.exp(log_e[0, seq[0]])
        for t in range(1, T):
            p *= trans[seq[t - 1], seq[t]] * np.exp(log_e[t, seq[t]])
        probs += p
        for t in range(T):
            post[t, seq[t]] += p
    assert ll == pytest.approx(np.log(probs), rel=1e-12)
    np.testing.assert_allclose(np.exp(la + lb - ll), post / probs, atol=1e-12)


def test_hmm_left_right_structure_and_monotone_baum_welch(letter_g):
    hmm = LeftRightHMM.fit(letter_g.state, 6, reg=1e-5 * letter_g.state.reshape(-1, 4).var(0))
    assert np.all(np.diff(hmm.log_likelihoods) > -1e-6)
    assert np.allclose(np.triu(hmm.trans) - np.triu(hmm.trans, 2), hmm.trans)  # i → i or i + 1
    states = hmm.state_sequence(letter_g.n_steps)
    assert states[0] == 0 and np.all(np.diff(states) >= 0) and states[-1] > 3


@pytest.mark.parametrize("fit", [fit_gmr_lqt, fit_hmm_lqt])
def test_trackers_follow_their_reference(letter_g, fit):
    dyn = DoubleIntegrator(2, letter_g.dt)
    controller, _ = fit(letter_g, dyn)
    gen = TrajectoryGenerator(controller, dyn, GaussianInitialState.fit(letter_g), letter_g.n_steps)
    states, _ = gen.sample([DynamicsParameters()], 10, seed=0)
    # Deterministic controllers: the spread comes from p(ξ1) only and shrinks along the motion.
    assert states[0, :, -1, :2].std(0).max() < states[0, :, 0, :2].std(0).max()
    assert np.abs(states[0].mean(0)[:, :2] - letter_g.positions.mean(0)).mean() < 0.05


def test_behaviour_cloning_increases_likelihood(letter_g):
    from gamp_drake.policies import TimeFeedbackPolicy
    policy = TimeFeedbackPolicy.from_demonstrations(letter_g, n_basis=20)
    history = fit_behaviour_cloning(policy, letter_g, iterations=100)
    assert history[-1] < history[0] - 1.0


def test_contextual_promp_conditions_the_weights_on_the_context():
    """Trajectories that depend linearly on a 2-D context, y(t; c) = a(t) + c₁ b(t) + c₂ e(t):
    conditioning on an unseen context recovers its trajectory, and the conditional covariance
    is the Schur complement (smaller than the marginal)."""
    from gamp_drake.baselines import ContextualProMP
    from gamp_drake.data import Demonstrations
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 80)
    a = np.stack([np.sin(2 * t), t ** 2], -1)
    b = np.stack([0.3 * t, np.cos(3 * t)], -1)
    e = np.stack([t * (1 - t), 0.2 * t], -1)
    contexts = rng.uniform(-1, 1, (12, 2))
    pos = np.stack([a + c[0] * b + c[1] * e + 1e-4 * rng.standard_normal(a.shape) for c in contexts])
    demos = Demonstrations.from_positions(pos, 0.01, context=contexts)
    model = ContextualProMP.fit(demos, n_basis=12)
    assert model.context_dim == 2 and model.n_weights == 24
    new = np.array([0.4, -0.7])
    promp = model.condition(new)
    from gamp_drake.policies import phase_of_steps
    phase = phase_of_steps(80)
    truth = a + new[0] * b + new[1] * e
    # Against the truth seen through the same basis (the basis' own fitting error aside).
    projected = ProMP(model.basis, 2, demos.time_span, model.basis.fit(phase, truth, reg=1e-10).T.ravel(),
                      np.eye(24)).mean_trajectory(phase)
    np.testing.assert_allclose(promp.mean_trajectory(phase), projected, atol=2e-4)
    np.testing.assert_allclose(promp.mean_trajectory(phase), truth, atol=5e-3)
    marginal = ProMP.fit(demos, n_basis=12)
    assert np.trace(promp.weight_cov) < 0.01 * np.trace(marginal.weight_cov)
    with pytest.raises(ValueError, match="context: expected shape"):
        model.condition(np.zeros(3))
    with pytest.raises(ValueError, match="demos.context"):
        ContextualProMP.fit(Demonstrations.from_positions(pos, 0.01))
