"""The compiled rollout of time-dependent products over joint and pose spaces (the painting's
policy) against the per-step torch graph it replaces: the same states, commands and task-space
features (1e-10) and the same gradients of the experts' parameters and of the initial states
(1e-8, relative), with diagonal and full noise factors, world and object frames, affine maps;
the trainer takes the same steps on both paths."""

import numpy as np
import pytest
import torch

from gamp_drake.dynamics import (DoubleIntegrator, DynamicsParameters, GaussianInitialState, kinematic_rollout_supports,
                                 rollout_kinematic_product)
from gamp_drake.dynamics.rollout import rollout_policy
from gamp_drake.policies import TimeProductOfPolicies
from gamp_drake.taskspaces import FixedFrameMap, IdentityMap, ObjectFrameMap, PoseMap
from gamp_drake.training import ProductTrajectoryGenerator, TimeProductConfig, build_time_product_trainer

T, N = 14, 3


@pytest.fixture(scope="module")
def demos(painting_demos):
    return painting_demos


@pytest.fixture(scope="module")
def maps(painting_maps):
    return painting_maps


def perturbed(policy, seed):
    """Parameters away from the demos' fit, so that no gradient is special."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return policy


def both_paths(policy, dynamics, xi0, contexts, seed=1, commands=False):
    """(states, commands, features, ∂L/∂ξ0, ∂L/∂θ) of the torch graph and of the compiled pass for
    one random linear functional L of all three outputs (commands: features with each space's
    command ÿ_p = J_p u + J̇_p q̇)."""
    g = torch.Generator().manual_seed(seed)
    n, d = dynamics.state_dim, dynamics.control_dim
    eps = torch.randn(T, N, d, generator=g, dtype=torch.float64)
    eta = torch.randn(T, N, d, generator=g, dtype=torch.float64)
    sigma = torch.tensor([0.0, 0.5, 2.0], dtype=torch.float64)
    phase = policy.step_phase(T)
    ctx = torch.as_tensor(contexts)
    weights = None
    out = []
    for compiled in (False, True):
        policy.zero_grad()
        terms = policy.terms(phase)
        x0 = torch.as_tensor(xi0).clone().requires_grad_(True)
        if compiled:
            X, U, Z = rollout_kinematic_product(policy, dynamics, x0, eps, sigma, eta, ctx, terms,
                                                command_features=commands)
        else:
            X, U = rollout_policy(lambda t, x, e: policy.sample(x, e, policy.at(terms, t), ctx), dynamics, x0, eps,
                                  sigma, eta)
            from gamp_drake.taskspaces.maps import task_space_accelerations, task_space_states
            if commands:
                pairs = task_space_accelerations(policy.task_maps, X, U, ctx.expand(T, N, -1))
                Z = torch.cat([torch.cat(pair, -1) for pair in pairs], -1)
            else:
                Z = torch.cat([z for z, _ in task_space_states(policy.task_maps, X, ctx.expand(T, N, -1))], -1)
        if weights is None:
            weights = [torch.randn(a.shape, generator=g, dtype=torch.float64) for a in (X, U, Z)]
        sum((a * w).sum() for a, w in zip((X, U, Z), weights)).backward()
        out.append((X.detach(), U.detach(), Z.detach(), x0.grad.clone(),
                    [p.grad.clone() for p in policy.parameters() if p.grad is not None]))
    return out


def assert_same(reference, compiled):
    for a, b in zip(reference[:3], compiled[:3]):
        assert a.shape == b.shape
        assert float((a - b).abs().max()) <= 1e-10 * max(1.0, float(a.abs().max()))
    for a, b in zip([reference[3], *reference[4]], [compiled[3], *compiled[4]]):
        assert float(a.abs().max()) > 0
        assert float((a - b).abs().max()) <= 1e-8 * float(a.abs().max())
    assert len(reference[4]) == len(compiled[4]) > 0


def painting_policy(maps, demos, full_noise):
    torch.manual_seed(0)
    policy = TimeProductOfPolicies.from_demonstrations(maps, demos, n_basis=6, kp_init=50.0, kp_max=400.0,
                                                       kv_max=40.0, full_noise=full_noise)
    return perturbed(policy, 3)


@pytest.mark.parametrize("full_noise, commands", [(False, False), (True, False), (False, True)])
def test_painting_product_values_and_gradients_match_the_torch_graph(maps, demos, full_noise, commands):
    policy = painting_policy(maps, demos, full_noise)
    dynamics = DoubleIntegrator(7, demos.dt)
    assert kinematic_rollout_supports(policy, dynamics)
    rng = np.random.default_rng(0)
    xi0 = demos.state[:N, 0] + np.concatenate([0.05 * rng.normal(size=(N, 7)), 0.3 * rng.normal(size=(N, 7))], 1)
    reference, compiled = both_paths(policy, dynamics, xi0, demos.context[:N], commands=commands)
    assert reference[2].shape[-1] == (3 if commands else 2) * sum(m.dim for m in maps)
    assert_same(reference, compiled)


def test_affine_maps_and_an_object_frame_on_a_point(demos):
    """Joint space, a fixed frame and an object frame (affine maps, one context per sample) on a
    3-D point: no chain."""
    rng = np.random.default_rng(1)
    angle = rng.uniform(-np.pi, np.pi, N)
    R = np.zeros((N, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = np.cos(angle), -np.sin(angle), np.sin(angle), \
        np.cos(angle), 1.0
    contexts = np.concatenate([rng.normal(size=(N, 3)), R.reshape(N, 9)], 1)
    from gamp_drake.data import Demonstrations
    t = np.linspace(0, 1, 30)
    x = np.stack([np.stack([np.sin(2 * t + k), np.cos(t - k), t * k], -1) for k in range(N)])
    v = np.gradient(x, t[1] - t[0], axis=1)
    a = np.gradient(v, t[1] - t[0], axis=1)
    point = Demonstrations(state=np.concatenate([x, v], -1), control=a, dt=float(t[1] - t[0]), context=contexts)
    fixed = FixedFrameMap(R[0], np.array([0.2, -0.1, 0.3]))
    policy = perturbed(TimeProductOfPolicies.from_demonstrations([IdentityMap(3), fixed, ObjectFrameMap(3)], point,
                                                                 n_basis=5), 4)
    dynamics = DoubleIntegrator(3, point.dt)
    assert kinematic_rollout_supports(policy, dynamics)
    for commands in (False, True):
        reference, compiled = both_paths(policy, dynamics, point.state[:, 0], contexts, commands=commands)
        assert_same(reference, compiled)


def test_supports_only_what_it_computes(maps, demos):
    policy = painting_policy(maps, demos, False)
    assert not kinematic_rollout_supports(policy, DoubleIntegrator(8, demos.dt))
    slow = PoseMap(maps[1].chain, maps[1].R_ref.numpy(), velocity="rotation_vector")
    other = TimeProductOfPolicies(maps[:1] + [slow], list(policy.experts[:2]), 14, context_dim=12)
    assert not kinematic_rollout_supports(other, DoubleIntegrator(7, demos.dt))
    generator = ProductTrajectoryGenerator(other, DoubleIntegrator(7, demos.dt), GaussianInitialState.fit(demos),
                                           T, demos.context)
    assert not generator.compiled  # falls back to the torch graph
    with pytest.raises(ValueError, match="TimeProductOfPolicies"):
        rollout_kinematic_product(other, DoubleIntegrator(7, demos.dt), np.zeros((1, 14)), np.zeros((T, 1, 7)),
                                  np.zeros(1), np.zeros((T, 1, 7)), demos.context[:1])


def test_sample_ranges_on_threads_give_the_single_thread_result(maps, demos):
    policy = painting_policy(maps, demos, False)
    dynamics = DoubleIntegrator(7, demos.dt)
    g = torch.Generator().manual_seed(2)
    n = 5
    args = (torch.as_tensor(np.repeat(demos.state[:1, 0], n, 0)), torch.randn(T, n, 7, generator=g, dtype=torch.float64),
            torch.full((n,), 0.3, dtype=torch.float64), torch.randn(T, n, 7, generator=g, dtype=torch.float64),
            torch.as_tensor(demos.context[np.arange(n) % 3]))
    results = []
    threads = torch.get_num_threads()
    try:
        for k in (1, 2):
            torch.set_num_threads(k)
            policy.zero_grad()
            X, U, Z = rollout_kinematic_product(policy, dynamics, *args)
            (X.sum() + U.sum() + Z.sum()).backward()
            results.append([X.detach(), U.detach(), Z.detach()] + [p.grad.clone() for p in policy.parameters()
                                                                    if p.grad is not None])
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)


def test_non_finite_terms_give_non_finite_rollouts_not_a_crash(maps, demos):
    policy = painting_policy(maps, demos, False)
    terms = [list(term) for term in policy.terms(policy.step_phase(T))]
    terms[1][2] = terms[1][2].clone()
    terms[1][2][5] = float("nan")  # the world-pose expert's noise factor at step 5
    X, U, Z = rollout_kinematic_product(policy, DoubleIntegrator(7, demos.dt), np.repeat(demos.state[:1, 0], 2, 0),
                                        np.zeros((T, 2, 7)), np.zeros(2), np.zeros((T, 2, 7)), demos.context[:2],
                                        [tuple(t) for t in terms])
    assert torch.isfinite(X[:5]).all() and torch.isfinite(U[:5]).all()
    assert not torch.isfinite(U[5:]).any() and not torch.isfinite(X[6:]).any()


@pytest.mark.parametrize("features", ["state", "state_control"])
def test_painting_trainer_takes_the_same_steps_on_both_paths(demos, maps, features):
    losses = []
    for compiled in (False, True):
        cfg = TimeProductConfig(n_basis=6, bc_iterations=5, n_samples=4, compiled=compiled, seed=2, features=features)
        trainer, _ = build_time_product_trainer(demos, maps, cfg)
        widths = [(3 if features == "state_control" else 2) * m.dim for m in maps]
        assert trainer.generator.feature_blocks == tuple(widths)
        assert trainer.generator.compiled == compiled
        trainer.train(iterations=2, progress=False)
        trainer.train(iterations=1, progress=False)  # a second call copies the trainer to warm up
        losses.append((trainer.history["loss"], [p.detach().clone() for p in trainer.policy.parameters()]))
    np.testing.assert_allclose(losses[0][0], losses[1][0], rtol=1e-9)
    for a, b in zip(losses[0][1], losses[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)
    assert len(losses[0][0]) == 3


def test_painting_trainer_reduces_the_steps_as_configured(demos, maps):
    """time_reduction reaches the painting's loss: a temperature of one step is the sum, one of
    n_steps the mean, and the two differ."""
    def first_loss(reduction):
        cfg = TimeProductConfig(n_basis=6, bc_iterations=5, n_samples=4, seed=2, time_reduction=reduction)
        trainer, _ = build_time_product_trainer(demos, maps, cfg)
        trainer.train(iterations=1, progress=False)
        return trainer.history["loss"][0]
    total, mean = first_loss("sum"), first_loss("mean")
    np.testing.assert_allclose(first_loss(1.0), total, rtol=1e-12)
    np.testing.assert_allclose(first_loss(float(demos.n_steps)), mean, rtol=1e-12)
    assert abs(total - mean) > 1e-3 * abs(mean)
    with pytest.raises(ValueError, match="time_reduction"):
        TimeProductConfig(time_reduction=0.0)


def test_rotation_log_at_the_reference_and_without_contexts(maps, demos):
    """A start where the tool's rotation equals the map's reference (the rotation vector's
    small-angle branch at the first step), a world-pose map only (no context): the same values
    and gradients as the torch graph."""
    chain = maps[1].chain
    q0 = torch.as_tensor(demos.state[0, 0, :7])
    with torch.no_grad():
        R0, _ = chain.pose(q0)
    world = PoseMap(chain, R0.numpy())
    from gamp_drake.data import Demonstrations
    plain = Demonstrations(state=demos.state, control=demos.control, dt=demos.dt)
    policy = perturbed(TimeProductOfPolicies.from_demonstrations([IdentityMap(7), world], plain, n_basis=5), 5)
    assert policy.context_dim == 0
    xi0 = np.concatenate([np.repeat(q0.numpy()[None], N, 0), 0.2 * np.random.default_rng(3).normal(size=(N, 7))], 1)
    reference, compiled = both_paths(policy, DoubleIntegrator(7, demos.dt), xi0, np.zeros((N, 0)))
    assert float(reference[2][0, :, 14 + 3:14 + 6].abs().max()) < 1e-6  # at the reference: log ≈ 0
    assert_same(reference, compiled)


def test_inputs_are_checked_before_any_work(maps, demos):
    policy = painting_policy(maps, demos, False)
    dynamics = DoubleIntegrator(7, demos.dt)
    good = dict(xi0=np.zeros((2, 14)), policy_noise=np.zeros((T, 2, 7)), force_noise_std=np.zeros(2),
                force_noise=np.zeros((T, 2, 7)), contexts=demos.context[:2])
    for name, bad in (("xi0", np.zeros((3, 14))), ("force_noise", np.zeros((T + 1, 2, 7))),
                      ("force_noise_std", np.zeros(3)), ("contexts", np.zeros((2, 9))),
                      ("policy_noise", np.zeros((T, 2, 6)))):
        with pytest.raises(ValueError, match=name):
            rollout_kinematic_product(policy, dynamics, **{**good, name: bad})
    with pytest.raises(ValueError, match="force_noise_std: the compiled adjoint"):
        rollout_kinematic_product(policy, dynamics, **{**good, "force_noise_std": torch.zeros(2, requires_grad=True)})
    with pytest.raises(ValueError, match="terms"):
        rollout_kinematic_product(policy, dynamics, **good, terms=policy.terms(policy.step_phase(T + 2)))


def test_command_features_of_the_demos_are_their_task_space_accelerations(demos, maps):
    """[y_p, ẏ_p, ÿ_p] per space: in joint space ÿ is the demos' q̈ itself; in a pose space the
    finite difference of ẏ_p along the demo (J q̈ + J̇ q̇ to O(dt))."""
    policy = painting_policy(maps, demos, False)
    generator = ProductTrajectoryGenerator(policy, DoubleIntegrator(7, demos.dt), GaussianInitialState.fit(demos),
                                           demos.n_steps, demos.context, features="state_control")
    z = generator.demo_features(demos)
    assert z.shape == (demos.n_demos, demos.n_steps, 3 * sum(m.dim for m in maps))
    np.testing.assert_allclose(z[..., 14:21], demos.control, atol=1e-12)
    start = 21
    pose_velocity, pose_acceleration = z[..., start + 6:start + 12], z[..., start + 12:start + 18]
    difference = np.diff(pose_velocity, axis=1) / demos.dt
    midpoint = 0.5 * (pose_acceleration[:, 1:] + pose_acceleration[:, :-1])
    scale = np.abs(midpoint).max()
    assert scale > 0.1
    assert np.abs(difference - midpoint).max() <= 0.02 * scale
    with pytest.raises(ValueError, match="features"):
        ProductTrajectoryGenerator(policy, DoubleIntegrator(7, demos.dt), GaussianInitialState.fit(demos),
                                   demos.n_steps, demos.context, features="commands")
    with pytest.raises(ValueError, match="features"):
        TimeProductConfig(features="control")
