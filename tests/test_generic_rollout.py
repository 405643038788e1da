"""Step-by-step rollouts of nonlinear policies, chunks, and imitation of MLP policies."""

import numpy as np
import pytest
import torch

from gamp_drake.data import Demonstrations, sample_chunks
from gamp_drake.dynamics import (DoubleIntegrator, rollout_linear_gaussian, rollout_policy,
                                 split_trajectory)
from gamp_drake.policies import MLPGaussianPolicy, TimeFeedbackPolicy
from gamp_drake.training import fit_behaviour_cloning


def test_generic_rollout_equals_the_compiled_linear_rollout(synthetic_demos):
    torch.manual_seed(0)
    policy = TimeFeedbackPolicy.from_demonstrations(synthetic_demos, n_basis=10)
    dyn = DoubleIntegrator(2, synthetic_demos.dt)
    T, N = 30, 5
    K, k, S = policy.linear_gaussian(np.linspace(0, 1, synthetic_demos.n_steps)[:T])
    rng = np.random.default_rng(0)
    xi0, eps, eta = rng.standard_normal((N, 4)), rng.standard_normal((T, N, 2)), rng.standard_normal((T, N, 2))
    sigma = rng.uniform(0, 2, N)
    states, commands = rollout_policy(
        lambda t, x, e: k[t] - x @ K[t].T + e @ S[t].T, dyn, xi0, torch.tensor(eps), sigma, torch.tensor(eta))
    traj = rollout_linear_gaussian(K, k, S, dyn.A, dyn.B, xi0.T, torch.tensor(eps).transpose(1, 2),
                                   sigma, torch.tensor(eta).transpose(1, 2))
    X, U = split_trajectory(traj, 4)
    np.testing.assert_allclose(states.detach().numpy(), X.transpose(1, 2).detach().numpy(), atol=1e-12)
    np.testing.assert_allclose(commands.detach().numpy(), U.transpose(1, 2).detach().numpy(), atol=1e-12)
    # Gradients reach an MLP policy through the step-by-step rollout.
    mlp = MLPGaussianPolicy(4, 2, hidden=(16, 16))
    s, _ = rollout_policy(lambda t, x, e: mlp.sample(x, e), dyn, xi0, torch.tensor(eps), sigma, torch.tensor(eta))
    s[-1].sum().backward()
    assert mlp.head.weight.grad.abs().sum() > 0


def test_chunks(synthetic_demos):
    rng = np.random.default_rng(1)
    chunks = sample_chunks(synthetic_demos, 50, 12, rng, initial_noise_std=0.01)
    assert chunks.state.shape == (50, 12, 4) and chunks.control.shape == (50, 12, 2)
    i = 7
    np.testing.assert_array_equal(chunks.state[i], synthetic_demos.state[chunks.demo_index[i],
                                                                        chunks.start[i]:chunks.start[i] + 12])
    offset = chunks.initial_state - chunks.state[:, 0]
    assert 0.005 < offset.std() < 0.015
    with pytest.raises(ValueError, match="length"):
        sample_chunks(synthetic_demos, 5, 1000, rng)


def test_behaviour_cloning_of_an_mlp_with_context():
    """Imitation init of a context-dependent MLP: u = −2 (x − c), recovered from the demos."""
    rng = np.random.default_rng(2)
    n, T = 12, 40
    context = rng.uniform(-1, 1, (n, 2))
    x = rng.uniform(-1, 1, (n, T, 2))
    state = np.concatenate([x, np.zeros((n, T, 2))], -1)
    control = -2.0 * (x - context[:, None]) + 0.05 * rng.standard_normal((n, T, 2))
    demos = Demonstrations(state=state, control=control, dt=0.01, context=context)
    torch.manual_seed(0)
    policy = MLPGaussianPolicy(4, 2, context_dim=2, hidden=(32, 32), covariance="cholesky")
    history = fit_behaviour_cloning(policy, demos, iterations=400, learning_rate=0.01)
    assert history[-1] < history[0] - 2.0
    with torch.no_grad():
        mean, _ = policy(torch.tensor([0.5, 0.0, 0.0, 0.0]), torch.tensor([0.0, 0.0]))
    np.testing.assert_allclose(mean.numpy(), [-1.0, 0.0], atol=0.2)
    no_context = Demonstrations(state=state, control=control, dt=0.01)
    with pytest.raises(ValueError, match="demos.context"):
        fit_behaviour_cloning(policy, no_context, iterations=1)


def test_moving_object_dataset(data_dir, tmp_path):
    from gamp_drake.data import build_moving_object_dataset, load_letters
    from gamp_drake.taskspaces import ObjectFrameMap
    letters = load_letters(data_dir, "S,J")
    train, test = build_moving_object_dataset(letters["S"], letters["J"], seed=0)
    assert train.state.shape == (50, 400, 4) and test.state.shape == (50, 400, 4)
    assert train.context.shape == (50, 6)
    # Deterministic, and storable with its context.
    again, _ = build_moving_object_dataset(letters["S"], letters["J"], seed=0)
    np.testing.assert_array_equal(again.state, train.state)
    back = Demonstrations.load(train.save(tmp_path / "train.npz"))
    np.testing.assert_array_equal(back.context, train.context)
    # The first part is the S in the world frame; after the blend the J seen from the object
    # frame is the J itself (relative to its start), whatever the object's pose.
    S, J = letters["S"].positions, letters["J"].positions
    np.testing.assert_allclose(train.positions[0, :175], S[0, :175], atol=1e-12)
    frame = ObjectFrameMap(2)
    for n in (0, 10, 20):  # demo 0 of situations 0, 1, 2 (different poses and pairings)
        situation = n // 10
        jj = J[(0 + 2 * situation) % len(J)]
        local = frame(torch.tensor(train.positions[n, 225:]), torch.tensor(train.context[n])).numpy()
        np.testing.assert_allclose(local, (jj - jj[0])[25:], atol=1e-9)
    # Situations differ in pose, train and test do not share poses.
    assert len(np.unique(np.round(np.concatenate([train.context, test.context])[:, :2], 6), axis=0)) == 10
