"""The eq.-15 policy's trajectory latent: a force P(t) w with w drawn once per trajectory. The
compiled rollout and its adjoint against a per-step torch loop, the noise streams, the Drake
path (replay and one latched draw per run), behaviour cloning and the configs."""

import numpy as np
import pytest
import torch

from gamp_drake.dynamics import (DoubleIntegrator, DynamicsParameters, GaussianInitialState,
                                 PerturbedPointMassEnsemble, RolloutNoise, rollout_linear_gaussian,
                                 split_trajectory)
from gamp_drake.policies import TimeFeedbackPolicy
from gamp_drake.training import EnsembleTrajectoryGenerator, TrajectoryGenerator, fit_behaviour_cloning


def latent_policy(demos, n_latent=2, seed=0, per_step_std=None):
    """An eq.-15 policy away from its initialization, with a non-zero latent factor."""
    torch.manual_seed(seed)
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=12, n_latent=n_latent)
    with torch.no_grad():
        policy.weights.add_(0.3 * torch.randn_like(policy.weights))
        policy.noise_offdiag.normal_(0, 0.5)
        policy.latent_weights.normal_(0, 2.0)
        if per_step_std is not None:
            policy.weight("log_std").fill_(np.log(per_step_std))
            policy.noise_offdiag.zero_()
    return policy


def torch_loop(K, k, S, A, B, xi0, eps, sigma_f, eta):
    """The closed loop step by step in torch (the reference for the compiled rollout)."""
    A, B = torch.as_tensor(A), torch.as_tensor(B)
    xi, rows = xi0, []
    for t in range(K.shape[0]):
        u = k[t][:, None] - K[t] @ xi + S[t] @ eps[t].double()
        rows.append(torch.cat([xi, u]))
        xi = A @ xi + B @ (u + sigma_f * eta[t].double())
    return torch.stack(rows)


def test_compiled_rollout_with_a_latent_matches_the_torch_loop_with_gradients(synthetic_demos):
    demos = synthetic_demos
    policy = latent_policy(demos, n_latent=3)
    dyn = DoubleIntegrator(2, demos.dt)
    gen = TrajectoryGenerator(policy, dyn, GaussianInitialState.fit(demos), demos.n_steps)
    noise = gen.noise(2, 3, torch.Generator().manual_seed(1))
    assert noise.policy.shape == (demos.n_steps, 2 + 3, 6) and noise.latent.shape == (3, 6)
    params = [DynamicsParameters(force_noise_std=2.0), DynamicsParameters(force_noise_std=0.5)]
    xi0 = torch.as_tensor(gen.initial_states(params, noise)).reshape(-1, 4).T
    sigma_f = torch.tensor([2.0] * 3 + [0.5] * 3, dtype=torch.float64)
    weights = torch.randn(demos.n_steps, 6, 6, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    results = []
    for compiled in (True, False):
        policy.zero_grad()
        K, k, S = policy.linear_gaussian(basis=gen.basis)
        assert S.shape == (demos.n_steps, 2, 5)
        if compiled:
            Z = rollout_linear_gaussian(K, k, S, dyn.A, dyn.B, xi0, noise.policy, sigma_f, noise.force)
        else:
            Z = torch_loop(K, k, S, dyn.A, dyn.B, xi0, noise.policy, sigma_f, noise.force)
        (torch.sin(Z) * weights).sum().backward()
        results.append((Z.detach().clone(), [p.grad.clone() for p in policy.parameters()]))
    (Z_fast, g_fast), (Z_slow, g_slow) = results
    np.testing.assert_allclose(Z_fast.numpy(), Z_slow.numpy(), rtol=1e-10, atol=1e-12)
    assert float(g_fast[-1].abs().max()) > 1e-3  # the latent's gradient is not vacuous
    for a, b in zip(g_fast, g_slow):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-8, atol=1e-10)


def test_latent_draws_leave_the_other_streams_alone():
    g = lambda: torch.Generator().manual_seed(7)
    plain = RolloutNoise.sample(2, 4, 30, 4, 2, g())
    latent = RolloutNoise.sample(2, 4, 30, 4, 2, g(), latent_dim=3)
    for a, b in ((plain.initial, latent.initial), (plain.force, latent.force), (plain.policy, latent.policy[:, :2])):
        assert torch.equal(a, b)
    assert torch.equal(latent.policy[:, 2:], latent.latent.expand(30, 3, 8))  # the same w at every step
    assert abs(float(latent.latent.std()) - 1.0) < 0.5 and plain.latent.shape == (0, 8)


def test_a_zero_latent_is_eq15_and_behaviour_cloning_leaves_it_at_zero(synthetic_demos):
    demos = synthetic_demos
    with_latent = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=12, n_latent=2, latent_init="zero")
    plain = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=12)
    with torch.no_grad():
        plain.weights.add_(0.2 * torch.randn_like(plain.weights))
        with_latent.weights.copy_(plain.weights)
    dyn, init = DoubleIntegrator(2, demos.dt), GaussianInitialState.fit(demos)
    x_plain, _ = TrajectoryGenerator(plain, dyn, init, demos.n_steps).sample([DynamicsParameters()], 5, seed=3)
    x_latent, _ = TrajectoryGenerator(with_latent, dyn, init, demos.n_steps).sample([DynamicsParameters()], 5, seed=3)
    np.testing.assert_allclose(x_latent, x_plain, atol=1e-12)
    phase = plain.step_phase(demos.n_steps)
    with torch.no_grad():
        with_latent.latent_weights.normal_()  # the density is at w = 0, whatever P
        np.testing.assert_allclose(with_latent.log_prob(demos.state, demos.control, phase).numpy(),
                                   plain.log_prob(demos.state, demos.control, phase).numpy(), rtol=1e-12)
        with_latent.latent_weights.zero_()
    fit_behaviour_cloning(with_latent, demos, iterations=20)
    assert float(with_latent.latent_weights.detach().abs().max()) == 0.0
    assert with_latent.gains_summary(demos.n_steps)["latent_std_mean"] == 0.0


def test_the_ensemble_rollout_takes_the_latent():
    """The compiled ensemble rollout and its torch loop agree for a policy with a latent."""
    from test_ensemble import demos_3d
    demos = demos_3d()
    policy = latent_policy(demos, n_latent=2)
    ens = PerturbedPointMassEnsemble(3, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=5.0,
                                     force_noise_std=(0.7, 0.3, 1.1), seed=2)
    init = GaussianInitialState.fit(demos)
    params = [DynamicsParameters(init_position_noise_std=0.01)] * 3
    fast = EnsembleTrajectoryGenerator(policy, ens, init, 30)
    slow = EnsembleTrajectoryGenerator(policy, ens, init, 30, compiled=False)
    noise = fast.noise(3, 4, torch.Generator().manual_seed(1))
    weights = torch.randn(30, 9, 12, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    out = []
    for gen in (fast, slow):
        policy.zero_grad()
        Z = gen.rollout_time_major(params, noise)
        (torch.sin(Z) * weights).sum().backward()
        out.append((Z.detach().clone(), policy.latent_weights.grad.clone()))
    np.testing.assert_allclose(out[0][0].numpy(), out[1][0].numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out[0][1].numpy(), out[1][1].numpy(), rtol=1e-8, atol=1e-10)


def test_drake_replays_a_latent_rollout(synthetic_demos):
    from gamp_drake.systems.diagrams import build_model_diagram, run_model_diagram
    demos = synthetic_demos
    policy = latent_policy(demos)
    dyn = DoubleIntegrator(2, demos.dt)
    gen = TrajectoryGenerator(policy, dyn, GaussianInitialState.fit(demos), demos.n_steps)
    noise = gen.noise(1, 2, torch.Generator().manual_seed(4))
    with torch.no_grad():
        Z = gen.rollout_time_major([DynamicsParameters(force_noise_std=1.5)], noise).numpy()
    for j in range(2):
        model = build_model_diagram(policy, dyn, Z[0, :4, j], 1.5, policy_noise=noise.policy[:, :, j].numpy(),
                                    force_noise=noise.force[:, :, j].numpy())
        states, commands = run_model_diagram(model, demos.n_steps)
        np.testing.assert_allclose(states, Z[:, :4, j], atol=1e-8)
        np.testing.assert_allclose(commands, Z[:, 4:, j], atol=1e-8)
    with pytest.raises(ValueError, match="policy_noise: expected a \\(n, 4\\)"):
        build_model_diagram(policy, dyn, Z[0, :4, 0], policy_noise=noise.policy[:, :2, 0].numpy())


def test_drake_draws_one_latent_per_run(synthetic_demos):
    """With the per-step noise negligible, every step's command residual u − (k − K ξ) = P(t) w
    gives back the same w — the first step's too (a RandomSource redraws at t = 0, which the
    policy's latch at initialization skips); the same seed gives the same w, another seed
    another."""
    from gamp_drake.systems.diagrams import build_model_diagram, run_model_diagram
    demos = synthetic_demos
    policy = latent_policy(demos, per_step_std=1e-12)
    dyn = DoubleIntegrator(2, demos.dt)
    model = build_model_diagram(policy, dyn, demos.state[0, 0])
    with torch.no_grad():
        K, k, S = (x.numpy() for x in policy.linear_gaussian(policy.step_phase(demos.n_steps)))

    def latent_of_run(seed):
        states, commands = run_model_diagram(model, demos.n_steps, seed=seed)
        residual = commands - k + np.einsum("tij,tj->ti", K, states)
        w = np.array([np.linalg.lstsq(S[t, :, 2:], residual[t], rcond=None)[0] for t in range(demos.n_steps)])
        np.testing.assert_allclose(w, np.broadcast_to(w[0], w.shape), atol=1e-6)
        return w[0]
    a, b, c = latent_of_run(3), latent_of_run(3), latent_of_run(4)
    assert np.abs(a).max() > 0.05
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_the_latent_is_validated_and_travels_with_the_model(synthetic_demos, tmp_path):
    import gamp_drake as gd
    from gamp_drake.primitives.fit import FitConfig
    with pytest.raises(ValueError, match="n_latent"):
        TimeFeedbackPolicy(2, 1.0, n_latent=1.5)
    with pytest.raises(ValueError, match="n_latent: expected an integer in \\[0, 64\\]"):
        FitConfig(iterations=1, n_latent=-1)
    with pytest.raises(ValueError, match="n_latent: a trajectory latent"):
        FitConfig(iterations=1, policy="mlp", n_latent=2)
    assert (FitConfig(iterations=1).latent_size, FitConfig(iterations=1, policy="mlp").latent_size) == (2, 0)
    assert FitConfig(iterations=1).resolved_for(synthetic_demos).n_latent == 2  # what a model records
    for bad in (None, 1.0, float("nan"), 65, True):
        with pytest.raises(ValueError, match="n_latent"):
            TimeFeedbackPolicy(2, 1.0, n_latent=bad)
    model = gd.fit(synthetic_demos, iterations=5, seed=0, n_latent=2, progress=False)
    assert model.policy.n_latent == 2 and float(model.policy.latent_weights.detach().abs().max()) > 0
    model.save(tmp_path / "m.gamp")
    loaded = gd.GampModel.load(tmp_path / "m.gamp")
    np.testing.assert_array_equal(model.sample(4, seed=2)[0], loaded.sample(4, seed=2)[0])


def test_a_held_command_keeps_the_latched_latent(synthetic_demos):
    """hold=True (the command a discrete state refreshed every period, beside the latent's):
    every held command is k − K ξ + P w with the w latched at initialization; a rerun that
    skipped Initialize() gets the latent source's new draw, not w = 0."""
    from pydrake.common import RandomGenerator
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource
    from gamp_drake.systems import add_policy
    demos = synthetic_demos
    policy = latent_policy(demos, per_step_std=1e-12)
    builder = DiagramBuilder()
    system = add_policy(builder, policy, period=demos.dt, duration=policy.duration)
    x0 = demos.state[0, 0]
    state = builder.AddSystem(ConstantVectorSource(x0))
    builder.Connect(state.get_output_port(), system.GetInputPort("state"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.SetRandomContext(context, RandomGenerator(2))
    simulator.Initialize()
    own = system.GetMyContextFromRoot(context)
    w = own.get_discrete_state(system._latent).get_value().copy()
    assert np.isfinite(w).all() and np.abs(w).max() > 0.05
    with torch.no_grad():
        K, k, S = (x.numpy() for x in policy.linear_gaussian(policy.phase(np.arange(8) * demos.dt)))
    for j in range(1, 5):
        simulator.AdvanceTo(j * demos.dt + 1e-9)  # the command held now was computed at step j
        held = system.GetOutputPort("command").Eval(own)
        np.testing.assert_allclose(held, k[j] - K[j] @ x0 + S[j, :, 2:] @ w, atol=1e-8)
    assert np.array_equal(own.get_discrete_state(system._latent).get_value(), w)
    diagram.SetRandomContext(context, RandomGenerator(3))  # a new run without Initialize()
    source = diagram.GetSubsystemByName("policy_latent")
    w3 = source.get_output_port().Eval(source.GetMyContextFromRoot(context)).copy()
    assert not np.allclose(w3, w)
    simulator.AdvanceTo(7 * demos.dt + 1e-9)  # the time goes on from the first run's
    np.testing.assert_allclose(system.GetOutputPort("command").Eval(own), k[7] - K[7] @ x0 + S[7, :, 2:] @ w3,
                               atol=1e-8)


def test_noise_shapes_are_checked_before_any_work(synthetic_demos):
    from pydrake.systems.framework import DiagramBuilder
    from gamp_drake.systems import add_policy
    demos = synthetic_demos
    policy = latent_policy(demos)
    K, k, S = policy.linear_gaussian(policy.step_phase(demos.n_steps))
    dyn = DoubleIntegrator(2, demos.dt)
    xi0 = torch.zeros(4, 3, dtype=torch.float64)
    eta = torch.zeros(demos.n_steps, 2, 3)
    with pytest.raises(ValueError, match="policy_noise: expected"):  # the latent's columns missing
        rollout_linear_gaussian(K, k, S, dyn.A, dyn.B, xi0, torch.zeros(demos.n_steps, 2, 3), torch.zeros(3), eta)
    with pytest.raises(ValueError, match="noise_chol: expected"):
        rollout_linear_gaussian(K, k, S[:, :, :1], dyn.A, dyn.B, xi0, torch.zeros(demos.n_steps, 1, 3),
                                torch.zeros(3), eta)
    builder = DiagramBuilder()
    varying = np.random.default_rng(0).standard_normal((10, 4))
    for bad, message in ((varying[:, :3], "expected a \\(n, 4\\)"), (varying, "one draw, the same in every row"),
                         (np.full((10, 4), np.nan), "finite")):
        with pytest.raises(ValueError, match=message):
            add_policy(builder, policy, duration=policy.duration, noise=bad)
    assert builder.GetSystems() == []  # nothing was added: the same builder takes the policy next
    add_policy(builder, policy, duration=policy.duration)
    from gamp_drake.policies import TimeProductOfPolicies
    from gamp_drake.taskspaces import IdentityMap
    with pytest.raises(ValueError, match="experts\\[0\\]: expected n_latent = 0"):
        TimeProductOfPolicies([IdentityMap(2)], [policy], 4)


def rank_two_demos(n_demos=9, n_steps=80, n_basis=10, seed=0):
    """Demos whose deviations from their mean are two basis-spanned profiles with random
    coefficients: δx_i = Φ (a_i C_x + b_i D_x), likewise δẋ and δu (consistency with the dynamics
    does not matter to the latent's initialization)."""
    from gamp_drake.data import Demonstrations
    from gamp_drake.policies.basis import NormalizedGaussianBasis, phase_of_steps
    rng = np.random.default_rng(seed)
    Phi = NormalizedGaussianBasis(n_basis, 1.0)(phase_of_steps(n_steps))
    t = np.linspace(0, 1, n_steps)[:, None]
    mean = {"x": np.c_[np.sin(3 * t), t ** 2], "v": np.c_[3 * np.cos(3 * t), 2 * t], "u": np.c_[-9 * np.sin(3 * t), 2 + 0 * t]}
    profiles = {k: [Phi @ rng.standard_normal((n_basis, 2)) * s for _ in range(2)]
                for k, s in (("x", 0.01), ("v", 0.05), ("u", 0.5))}
    coeffs = rng.standard_normal((n_demos, 2))
    part = lambda k: mean[k][None] + np.einsum("nj,jtd->ntd", coeffs, np.array(profiles[k]))
    state = np.concatenate([part("x"), part("v")], -1)
    return Demonstrations(state=state, control=part("u"), dt=0.01), Phi


@pytest.mark.parametrize("n_latent", [2, 4])
def test_the_latent_starts_with_the_demos_covariance_of_holding_forces(n_latent):
    """P(t) P(t)ᵀ equals the demos' covariance of δf = δu + K_p δx + K_v δẋ at every step when
    their deviations have rank 2 and lie in the basis; a larger latent's extra columns are zero."""
    demos, Phi = rank_two_demos()
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=Phi.shape[1], kp_init=80.0, n_latent=n_latent,
                                                    latent_init="demos")
    phase = policy.step_phase(demos.n_steps)
    with torch.no_grad():
        P = policy.latent_factor(policy.basis_matrix(phase)).numpy()  # (T, d, n_latent)
        kp, kv, *_ = (x.numpy() for x in policy.terms(phase))
    assert np.allclose(kp, 80.0) and np.allclose(kv, 2 * np.sqrt(80.0))
    dev = lambda a: a - a.mean(0)
    forces = dev(demos.control) + kp * dev(demos.positions) + kv * dev(demos.velocities)
    expected = np.einsum("ntd,nte->tde", forces, forces) / demos.n_demos
    np.testing.assert_allclose(np.einsum("tdj,tej->tde", P, P), expected, atol=1e-6 * np.abs(expected).max())
    if n_latent > 2:
        assert np.abs(P[..., 2:]).max() < 1e-6 * np.abs(P).max()
    stds = policy.initialize_latent(demos)  # idempotent, and it reports the components' stds
    assert stds[2] < 1e-9 * stds[0] and stds[1] > 0.1 * stds[0]
    np.testing.assert_allclose(policy.latent_factor(policy.basis_matrix(phase)).detach().numpy(), P, atol=1e-12)
    # Under gains that vary in time (as after training), the forces are those of K_p(t), K_v(t).
    with torch.no_grad():
        policy.weight("kp").add_(torch.linspace(-1.0, 1.0, Phi.shape[1], dtype=torch.float64)[:, None])
        policy.weight("kv").add_(torch.linspace(0.5, -0.5, Phi.shape[1], dtype=torch.float64)[:, None])
        policy.initialize_latent(demos)
        P = policy.latent_factor(policy.basis_matrix(phase)).numpy()
        kp, kv, *_ = (x.numpy() for x in policy.terms(phase))
    assert np.ptp(kp) > 20.0 and np.ptp(kv) > 2.0
    forces = dev(demos.control) + kp * dev(demos.positions) + kv * dev(demos.velocities)
    expected = np.einsum("ntd,nte->tde", forces, forces) / demos.n_demos
    covariance = np.einsum("tdj,tej->tde", P, P)
    # kp(t) leaves the basis' span, so the fit is close rather than exact
    assert np.abs(covariance - expected).max() < 0.02 * np.abs(expected).max()


def test_latent_init_zero_and_bad_values(synthetic_demos):
    from gamp_drake import FitConfig
    zero = TimeFeedbackPolicy.from_demonstrations(synthetic_demos, n_basis=12, n_latent=2, latent_init="zero")
    demos_init = TimeFeedbackPolicy.from_demonstrations(synthetic_demos, n_basis=12, n_latent=2, latent_init="demos")
    default = TimeFeedbackPolicy.from_demonstrations(synthetic_demos, n_basis=12, n_latent=2)
    assert float(zero.latent_weights.detach().abs().max()) == 0.0 == float(default.latent_weights.detach().abs().max())
    assert float(demos_init.latent_weights.detach().abs().max()) > 0.0
    with pytest.raises(ValueError, match="latent_init"):
        TimeFeedbackPolicy.from_demonstrations(synthetic_demos, n_latent=2, latent_init="pca")
    with pytest.raises(ValueError, match="latent_init"):
        FitConfig(iterations=1, latent_init="random")
    for no_latent in ({"n_latent": 0}, {"policy": "mlp"}):  # nothing to start: an error, not a silent no-op
        with pytest.raises(ValueError, match="latent_init"):
            FitConfig(iterations=1, latent_init="demos", **no_latent)
    with pytest.raises(ValueError, match="latent_init"):
        TimeFeedbackPolicy.from_demonstrations(synthetic_demos, latent_init="demos")
    with pytest.raises(ValueError, match="n_latent"):
        TimeFeedbackPolicy.from_demonstrations(synthetic_demos, n_basis=12).initialize_latent(synthetic_demos)
