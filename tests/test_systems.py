"""Drake execution path against the torch gradient path."""

import numpy as np
import pytest
import torch

from gamp_drake.dynamics import DoubleIntegrator, rollout_linear_gaussian, split_trajectory
from gamp_drake.policies import TimeFeedbackPolicy
from gamp_drake.systems.diagrams import build_model_diagram, run_model_diagram


def trained_like_policy(demos):
    torch.manual_seed(0)
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=20)
    with torch.no_grad():
        policy.weights.add_(0.3 * torch.randn_like(policy.weights))
        policy.noise_offdiag.normal_(0, 0.5)
    return policy


def test_snapshot_matches_torch(synthetic_demos):
    policy = trained_like_policy(synthetic_demos)
    snap = policy.snapshot(1e-3)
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


def test_discriminator_system_accumulates_the_run(synthetic_demos):
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from gamp_drake.discriminators import TimeGaussian, generator_loss, trajectory_features
    from gamp_drake.systems.discriminator_system import DiscriminatorSystem
    from gamp_drake.systems.policy_system import LearnedDynamicsSystem, PolicySystem
    from gamp_drake.systems.diagrams import NoiseReplay
    demos = synthetic_demos
    policy = trained_like_policy(demos)
    dyn = DoubleIntegrator(2, demos.dt)
    T = demos.n_steps
    rng = np.random.default_rng(2)
    q_data = TimeGaussian.fit(trajectory_features(demos.state, demos.control), reg=1e-2)
    q_samples = TimeGaussian.fit(trajectory_features(demos.state, demos.control) * 1.1 + 0.01, reg=1e-2)
    builder = DiagramBuilder()
    pol = builder.AddSystem(PolicySystem(policy, period=dyn.dt, hold=False))
    model = builder.AddSystem(LearnedDynamicsSystem(dyn, demos.state[0, 0]))
    noise = builder.AddSystem(NoiseReplay(rng.standard_normal((T, 2)), dyn.dt))
    disc = builder.AddSystem(DiscriminatorSystem(q_data, q_samples, 4, 2, dyn.dt))
    builder.Connect(noise.get_output_port(), pol.GetInputPort("noise"))
    builder.Connect(model.GetOutputPort("state"), pol.GetInputPort("state"))
    builder.Connect(pol.GetOutputPort("command"), model.GetInputPort("command"))
    builder.Connect(model.GetOutputPort("state"), disc.GetInputPort("state"))
    builder.Connect(pol.GetOutputPort("command"), disc.GetInputPort("command"))
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    states, commands = [], []
    for k in range(T):
        if k:
            sim.AdvanceTo(k * dyn.dt)
        ctx = sim.get_context()
        states.append(model.GetOutputPort("state").Eval(model.GetMyContextFromRoot(ctx)).copy())
        commands.append(pol.GetOutputPort("command").Eval(pol.GetMyContextFromRoot(ctx)).copy())
    sim.AdvanceTo(T * dyn.dt)  # the last step's update
    out = disc.GetOutputPort("log_densities").Eval(disc.GetMyContextFromRoot(sim.get_context()))
    z = torch.tensor(np.concatenate([states, commands], -1)[None])
    a, b = q_data.log_prob_steps(z), q_samples.log_prob_steps(z)
    np.testing.assert_allclose(out[:2], [float(a.sum()), float(b.sum())], rtol=1e-10)
    assert -out[2] == pytest.approx(float(generator_loss(a, b, "mean")), rel=1e-10)


def test_policy_system_with_context_matches_torch_mlp():
    from gamp_drake.policies import MLPGaussianPolicy
    from gamp_drake.systems.policy_system import PolicySystem
    torch.manual_seed(1)
    policy = MLPGaussianPolicy(4, 2, context_dim=3)
    system = PolicySystem(policy, period=1e-3, hold=False)
    context = system.CreateDefaultContext()
    x, e, c = np.array([0.1, -0.2, 0.3, 0.0]), np.array([0.5, -1.0]), np.array([0.2, 0.0, 1.0])
    system.GetInputPort("state").FixValue(context, x)
    system.GetInputPort("noise").FixValue(context, e)
    system.GetInputPort("context").FixValue(context, c)
    with torch.no_grad():
        ref = policy.sample(torch.tensor(x), torch.tensor(e), torch.tensor(c)).numpy()
    np.testing.assert_allclose(system.GetOutputPort("command").Eval(context), ref, atol=1e-6)


def test_product_of_policies_in_drake_equals_the_torch_rollout():
    """The same PoGP (fixed + object frame, MLP experts) and noise: the Drake model diagram and
    the torch rollout give the same trajectory."""
    from gamp_drake.dynamics import DoubleIntegrator
    from gamp_drake.policies import ProductOfPolicies
    from gamp_drake.systems.diagrams import build_model_diagram, run_model_diagram
    from gamp_drake.taskspaces import FixedFrameMap, ObjectFrameMap, planar_pose_context
    torch.manual_seed(3)
    R = np.array([[0.0, -1.0], [1.0, 0.0]])
    policy = ProductOfPolicies.with_mlp_experts([FixedFrameMap(R, np.array([0.1, 0.2])), ObjectFrameMap(2)], 2,
                                                context_dim=6, hidden=(16, 16), init_log_std=-1.0)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.2 * torch.randn_like(p))
    dyn = DoubleIntegrator(2, 0.01)
    ctx = planar_pose_context(torch.tensor([0.4, -0.1], dtype=torch.float64),
                              torch.tensor(0.6, dtype=torch.float64)).numpy()
    T = 40
    rng = np.random.default_rng(0)
    xi0, eps = np.array([0.05, 0.1, 0.0, 0.2]), rng.standard_normal((T, 2))
    with torch.no_grad():
        from gamp_drake.dynamics import rollout_policy
        states, commands = rollout_policy(lambda t, x, e: policy.sample(x, e, torch.tensor(ctx)), dyn,
                                          xi0[None], torch.tensor(eps)[:, None], np.zeros(1),
                                          torch.zeros(T, 1, 2, dtype=torch.float64))
    model = build_model_diagram(policy, dyn, xi0, policy_noise=eps, context=ctx)
    drake_states, drake_commands = run_model_diagram(model, T)
    np.testing.assert_allclose(drake_states, states[:, 0].numpy(), atol=1e-9)
    np.testing.assert_allclose(drake_commands, commands[:, 0].numpy(), atol=1e-9)
    assert np.abs(states[-1, 0, :2].numpy() - xi0[:2]).max() > 1e-3  # the policy moved the mass
    with pytest.raises(ValueError, match="context"):
        build_model_diagram(policy, dyn, xi0)
    # Force control: the product over u = m ẍ gives m times the acceleration-control mean.
    heavy = ProductOfPolicies(policy.task_maps, policy.experts, 4, control="force", mass=3.0, context_dim=6)
    with torch.no_grad():
        m_acc, _ = policy(torch.tensor(xi0), torch.tensor(ctx))
        m_force, _ = heavy(torch.tensor(xi0), torch.tensor(ctx))
    np.testing.assert_allclose(m_force.numpy(), 3.0 * m_acc.numpy(), rtol=1e-7)  # up to the 1e-9 prior
    np.testing.assert_allclose(heavy.snapshot().gaussian(xi0, ctx)[0], m_force.numpy(), rtol=1e-8)
