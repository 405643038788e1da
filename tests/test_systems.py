"""Drake execution path against the torch gradient path."""

import numpy as np
import torch

from gamp_drake.dynamics import DoubleIntegrator, rollout_linear_gaussian, split_trajectory
from gamp_drake.policies import TimeFeedbackPolicy
from gamp_drake.systems.diagrams import build_model_diagram, run_model_diagram
from gamp_drake.systems.policy_system import LinearGaussianSnapshot


def trained_like_policy(demos):
    torch.manual_seed(0)
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=20)
    with torch.no_grad():
        policy.weights.add_(0.3 * torch.randn_like(policy.weights))
        policy.noise_offdiag.normal_(0, 0.5)
    return policy


def test_snapshot_matches_torch(synthetic_demos):
    policy = trained_like_policy(synthetic_demos)
    snap = LinearGaussianSnapshot(policy, 1e-3, policy.duration)
    rng = np.random.default_rng(0)
    times = rng.uniform(0, policy.duration, 20)
    times = np.round(times / 1e-3) * 1e-3
    with torch.no_grad():
        K, k, S = (x.numpy() for x in policy.linear_gaussian(policy.phase(times)))
    for t, Kt, kt, St in zip(times, K, k, S):
        xi, eps = rng.standard_normal(4), rng.standard_normal(2)
        np.testing.assert_allclose(snap(t, xi, eps), kt - Kt @ xi + St @ eps, atol=1e-6)


def test_drake_model_diagram_equals_torch_rollout(synthetic_demos):
    demos = synthetic_demos
    policy = trained_like_policy(demos)
    dyn = DoubleIntegrator(2, demos.dt)
    T, sigma_f = demos.n_steps, 3.0
    rng = np.random.default_rng(1)
    eps, eta = rng.standard_normal((T, 2)), rng.standard_normal((T, 2))
    xi0 = demos.state[0, 0] + 0.01 * rng.standard_normal(4)
    with torch.no_grad():
        K, k, S = policy.linear_gaussian(policy.step_phase(T))
        traj = rollout_linear_gaussian(K, k, S, dyn.A, dyn.B, xi0[:, None], torch.tensor(eps)[:, :, None],
                                       np.array([sigma_f]), torch.tensor(eta)[:, :, None])
    X, U = (x[:, :, 0].numpy() for x in split_trajectory(traj, 4))
    model = build_model_diagram(policy, dyn, xi0, sigma_f, policy_noise=eps, force_noise=eta)
    states, commands = run_model_diagram(model, T)
    np.testing.assert_allclose(states, X, atol=1e-8)
    np.testing.assert_allclose(commands, U, atol=1e-8)


def test_random_source_runs_are_seeded(synthetic_demos):
    policy = trained_like_policy(synthetic_demos)
    dyn = DoubleIntegrator(2, synthetic_demos.dt)
    model = build_model_diagram(policy, dyn, synthetic_demos.state[0, 0], force_noise_std=1.0)
    a, _ = run_model_diagram(model, 30, seed=4)
    b, _ = run_model_diagram(model, 30, seed=4)
    c, _ = run_model_diagram(model, 30, seed=5)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
