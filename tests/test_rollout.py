"""Rollouts: analytic moments, a naive reference loop, gradients."""

import numpy as np
import pytest
import torch

from gamp_drake.dynamics import (DoubleIntegrator, DynamicsParameters, GaussianInitialState,
                                 rollout_linear_gaussian, split_trajectory)
from gamp_drake.policies import TimeFeedbackPolicy
from gamp_drake.training import TrajectoryGenerator


def random_policy(dim=2, duration=0.5, seed=0):
    torch.manual_seed(seed)
    policy = TimeFeedbackPolicy(dim, duration, n_basis=6)
    with torch.no_grad():
        policy.weights.normal_(0.0, 0.5)
        policy.weight("log_std").add_(0.5)
        policy.noise_offdiag.normal_(0.0, 0.5)
    return policy


def naive_rollout(K, k, S, A, B, xi0, eps, eta, sigma):
    """Per-step numpy reference, batch-major."""
    T = K.shape[0]
    N = xi0.shape[1]
    X = np.zeros((T, xi0.shape[0], N))
    U = np.zeros((T, K.shape[1], N))
    X[0] = xi0
    for t in range(T):
        U[t] = k[t][:, None] - K[t] @ X[t] + S[t] @ eps[t]
        if t + 1 < T:
            X[t + 1] = A @ X[t] + B @ (U[t] + sigma[None] * eta[t])
    return X, U


def test_rollout_matches_naive_loop():
    policy = random_policy()
    dyn = DoubleIntegrator(2, 0.01, mass=1.7)
    K, k, S = (x.detach().numpy() for x in policy.linear_gaussian(np.linspace(0, 1, 50)))
    rng = np.random.default_rng(0)
    N = 7
    xi0, eps, eta = rng.standard_normal((4, N)), rng.standard_normal((50, 2, N)), rng.standard_normal((50, 2, N))
    sigma = rng.uniform(0, 3, N)
    traj = rollout_linear_gaussian(torch.tensor(K), torch.tensor(k), torch.tensor(S), dyn.A, dyn.B,
                                   xi0, torch.tensor(eps), sigma, torch.tensor(eta))
    X, U = split_trajectory(traj, 4)
    Xr, Ur = naive_rollout(K, k, S, dyn.A, dyn.B, xi0, eps, eta, sigma)
    np.testing.assert_allclose(X.numpy(), Xr, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(U.numpy(), Ur, rtol=1e-12, atol=1e-12)


def test_double_integrator_is_exact_for_constant_force():
    dyn = DoubleIntegrator(1, 0.1, mass=2.0)
    state = np.array([1.0, 0.5])
    for _ in range(10):
        state = dyn.step(state, np.array([3.0]))
    t, a = 1.0, 3.0 / 2.0
    np.testing.assert_allclose(state, [1.0 + 0.5 * t + 0.5 * a * t ** 2, 0.5 + a * t], atol=1e-12)


def test_samples_match_analytic_moments():
    """Mean and covariance of ξ_t propagate as m' = A_cl m + B k, P' = A_cl P A_clᵀ + B Q Bᵀ."""
    policy = random_policy(duration=0.3)
    dyn = DoubleIntegrator(2, 0.01)
    T, n_samples = 30, 40000
    sigma_f, sigma_0 = 2.0, 0.05
    init = GaussianInitialState(mean=[0.1, -0.2, 0.3, 0.0], cov=np.diag([1e-3, 2e-3, 1e-2, 1e-2]))
    gen = TrajectoryGenerator(policy, dyn, init, T)
    params = DynamicsParameters(force_noise_std=sigma_f, init_position_noise_std=sigma_0)
    states, _ = gen.sample([params], n_samples, seed=3)
    K, k, S = (x.detach().numpy() for x in policy.linear_gaussian(gen.phase))
    m = init.mean.copy()
    P = init.cov + np.diag([sigma_0 ** 2] * 2 + [0, 0])
    for t in range(T):
        sample = states[0, :, t]
        std = np.sqrt(np.diag(P))
        # Sample mean within 5 standard errors, covariance within 5 % of the diagonal scale.
        assert np.all(np.abs(sample.mean(0) - m) < 5 * std / np.sqrt(n_samples)), t
        np.testing.assert_allclose(np.cov(sample.T), P, atol=0.05 * np.outer(std, std).max())
        A_cl = dyn.A - dyn.B @ K[t]
        m = A_cl @ m + dyn.B @ k[t]
        P = A_cl @ P @ A_cl.T + dyn.B @ (S[t] @ S[t].T + sigma_f ** 2 * np.eye(2)) @ dyn.B.T


def test_rollout_gradcheck():
    torch.manual_seed(0)
    dyn = DoubleIntegrator(2, 0.1)
    T, N = 6, 5
    K = torch.rand(T, 2, 4, dtype=torch.float64, requires_grad=True)
    k = torch.randn(T, 2, dtype=torch.float64, requires_grad=True)
    S = torch.randn(T, 2, 2, dtype=torch.float64, requires_grad=True)
    xi0 = torch.randn(4, N, dtype=torch.float64, requires_grad=True)
    eps, eta = torch.randn(T, 2, N, dtype=torch.float64), torch.randn(T, 2, N, dtype=torch.float64)
    sigma = torch.rand(N, dtype=torch.float64)
    f = lambda K, k, S, xi0: rollout_linear_gaussian(K, k, S, dyn.A, dyn.B, xi0, eps, sigma, eta)
    assert torch.autograd.gradcheck(f, (K, k, S, xi0))


def test_policy_gradient_through_generator_matches_finite_differences():
    policy = random_policy(duration=0.2)
    dyn = DoubleIntegrator(2, 0.01)
    init = GaussianInitialState(mean=np.zeros(4), cov=1e-3 * np.eye(4))
    gen = TrajectoryGenerator(policy, dyn, init, 20)
    noise = gen.noise(2, 3, torch.Generator().manual_seed(0))
    params = [DynamicsParameters(force_noise_std=1.0), DynamicsParameters(init_position_noise_std=0.1)]
    weight = torch.randn(20, 6, 6, dtype=torch.float64)

    def loss():
        return (gen.rollout_time_major(params, noise) * weight).sum()

    value = loss()
    value.backward()
    grad = policy.weights.grad.clone()
    eps = 1e-6
    rng = np.random.default_rng(0)
    for _ in range(5):
        idx = tuple(rng.integers(0, s) for s in policy.weights.shape)
        with torch.no_grad():
            policy.weights[idx] += eps
            up = float(loss())
            policy.weights[idx] -= 2 * eps
            down = float(loss())
            policy.weights[idx] += eps
        assert grad[idx].item() == pytest.approx((up - down) / (2 * eps), rel=1e-5, abs=1e-7)


def test_noise_is_seeded():
    policy = random_policy()
    gen = TrajectoryGenerator(policy, DoubleIntegrator(2, 0.01),
                              GaussianInitialState(np.zeros(4), 1e-3 * np.eye(4)), 40)
    a, _ = gen.sample([DynamicsParameters(force_noise_std=1.0)], 5, seed=7)
    b, _ = gen.sample([DynamicsParameters(force_noise_std=1.0)], 5, seed=7)
    c, _ = gen.sample([DynamicsParameters(force_noise_std=1.0)], 5, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_parameter_validation():
    from gamp_drake.dynamics import FixedParameterSets, UniformParameterDistribution
    with pytest.raises(ValueError, match="force_noise_std: expected a finite value ≥ 0"):
        DynamicsParameters(force_noise_std=-1)
    with pytest.raises(ValueError, match="mass: not a dynamics parameter"):
        UniformParameterDistribution(mass=(0, 1))
    dist = UniformParameterDistribution(force_noise_std=(2, 4))
    draws = dist.sample(100, np.random.default_rng(0))
    values = np.array([d.force_noise_std for d in draws])
    assert values.min() >= 2 and values.max() <= 4 and 2.8 < values.mean() < 3.2
    sets = FixedParameterSets([{"force_noise_std": 1.0}, DynamicsParameters()])
    assert sets.sample(2, np.random.default_rng(0)) == sets.sets


def test_uniform_in_variance():
    from gamp_drake.dynamics import UniformParameterDistribution, distribution_from_dict
    dist = UniformParameterDistribution("variance", force_noise_std=(0.0, 10.0))
    values = np.array([d.force_noise_std for d in dist.sample(20000, np.random.default_rng(0))])
    assert (values ** 2).mean() == pytest.approx(50.0, rel=0.02)   # E[s²] = (0 + 100) / 2
    assert values.mean() == pytest.approx(20 / 3, rel=0.02)        # E[s] = ⅔ · 10
    again = distribution_from_dict(dist.to_dict())
    assert again.uniform_in == "variance" and again.ranges == dist.ranges
    with pytest.raises(ValueError, match="uniform_in"):
        UniformParameterDistribution("log", force_noise_std=(0, 1))
