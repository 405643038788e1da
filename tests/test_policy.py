import numpy as np
import torch
from scipy.stats import multivariate_normal

from gamp_drake.policies import NormalizedGaussianBasis, TimeFeedbackPolicy


def test_basis_rows_sum_to_one_and_fit_smooth_curves():
    basis = NormalizedGaussianBasis(20)
    s = np.linspace(0, 1, 200)
    np.testing.assert_allclose(basis(s).sum(1), 1.0)
    target = np.sin(2 * np.pi * s)
    fit = basis(s) @ basis.fit(s, target)
    assert np.abs(fit[:, 0] - target).max() < 0.02


def test_init_reproduces_the_mean_demo(letter_g):
    """Noise-free rollout of the initialized policy from the mean start follows the mean demo."""
    from gamp_drake.dynamics import DoubleIntegrator, DynamicsParameters, GaussianInitialState
    from gamp_drake.training import TrajectoryGenerator
    policy = TimeFeedbackPolicy.from_demonstrations(letter_g, n_basis=30, kp_init=50.0)
    phase = policy.step_phase(letter_g.n_steps)
    with torch.no_grad():
        kp, kv, *_ = policy.terms(phase)
        policy.weight("log_std").fill_(-30.0)  # deterministic policy
    np.testing.assert_allclose(kp.numpy(), 50.0)
    np.testing.assert_allclose(kv.numpy(), 2 * np.sqrt(50.0))
    start = GaussianInitialState(letter_g.state[:, 0].mean(0), 1e-30 * np.eye(4))
    gen = TrajectoryGenerator(policy, DoubleIntegrator(2, letter_g.dt), start, letter_g.n_steps)
    states, _ = gen.sample([DynamicsParameters()], 2, seed=0)
    error = np.linalg.norm(states[0, 0, :, :2] - letter_g.positions.mean(0), axis=-1)
    assert error.mean() < 0.005 and error.max() < 0.02  # metres, on a letter ±0.35 m wide


def test_log_prob_against_scipy():
    torch.manual_seed(0)
    policy = TimeFeedbackPolicy(2, 1.0, n_basis=5)
    with torch.no_grad():
        policy.weights.normal_()
        policy.noise_offdiag.normal_()
    rng = np.random.default_rng(0)
    phase = np.linspace(0, 1, 4)
    state, control = rng.standard_normal((3, 4, 4)), rng.standard_normal((3, 4, 2))
    K, k, S = (x.detach().numpy() for x in policy.linear_gaussian(phase))
    ref = np.array([[multivariate_normal(k[t] - K[t] @ state[i, t], S[t] @ S[t].T).logpdf(control[i, t])
                     for t in range(4)] for i in range(3)])
    with torch.no_grad():
        got = policy.log_prob(state, control, phase).numpy()
    np.testing.assert_allclose(got, ref, atol=1e-10)


def test_gains_are_positive_and_bounded():
    policy = TimeFeedbackPolicy(2, 1.0, n_basis=5, kp_max=500.0, kv_max=40.0)
    with torch.no_grad():
        policy.weights.normal_(0, 20)
        kp, kv, *_ = policy.terms(np.linspace(0, 1, 50))
    assert (kp > 0).all() and (kp <= 500).all() and (kv > 0).all() and (kv <= 40).all()
