"""Learned-dynamics ensembles and their generator (Algorithm 2's model side)."""

import numpy as np
import pytest
import torch

from gamp_drake.data import Demonstrations
from gamp_drake.dynamics import (DoubleIntegrator, DynamicsParameters, FixedParameterSets,
                                 GaussianInitialState, PerturbedPointMassEnsemble)
from gamp_drake.policies import TimeFeedbackPolicy
from gamp_drake.training import (Algorithm1Config, EnsembleTrajectoryGenerator, RobustTrainer,
                                 TrajectoryGenerator)


def demos_3d(seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, 60)
    pos = np.stack([np.stack([0.1 * np.sin(2 * np.pi * t) + 0.01 * rng.standard_normal(),
                              0.1 * np.cos(2 * np.pi * t), 0.02 * t + 0.4], -1) for _ in range(6)])
    return Demonstrations.from_positions(pos, 0.01, mass=3.0)


def test_calibrated_perturbations_and_a_zero_ensemble_equals_the_point_mass():
    demos = demos_3d()
    ens = PerturbedPointMassEnsemble(4, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=5.0)
    g = ens.perturbation(torch.as_tensor(demos.state).reshape(1, -1, 6).expand(4, -1, -1))
    np.testing.assert_allclose(g.detach().std(dim=(1, 2)).numpy(), 5.0, rtol=1e-10)
    assert g[0].detach().std() > 0 and not torch.allclose(g[0], g[1])  # members differ
    # With the perturbation switched off, the step is the 3 kg double integrator, and the
    # ensemble generator equals the compiled linear rollout for the same noise.
    zero = PerturbedPointMassEnsemble(2, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=0.0,
                                      force_noise_std=2.0)
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=8)
    init = GaussianInitialState.fit(demos)
    params = [DynamicsParameters(force_noise_std=2.0, init_position_noise_std=0.01)] * 2
    ens_gen = EnsembleTrajectoryGenerator(policy, zero, init, demos.n_steps)
    lin_gen = TrajectoryGenerator(policy, DoubleIntegrator(3, 0.01, mass=3.0), init, demos.n_steps)
    noise = ens_gen.noise(2, 5, torch.Generator().manual_seed(0))
    a, b = ens_gen.rollout_time_major(params, noise), lin_gen.rollout_time_major(params, noise)
    np.testing.assert_allclose(a.detach().numpy(), b.detach().numpy(), atol=1e-9)
    with pytest.raises(ValueError, match="one parameter set per ensemble member"):
        ens_gen.rollout_time_major(params[:1], ens_gen.noise(1, 5, torch.Generator()))


def test_dynamics_update_fits_the_ensemble_to_executions():
    """Algorithm 2's step (d): with the policy frozen, the trainer moves the ensemble's
    parameters so that its samples approach 'real' executions of a perturbed system (a constant
    4 N push along x that the initial ensemble does not know)."""
    demos = demos_3d()
    torch.manual_seed(0)
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=8)
    init = GaussianInitialState.fit(demos)
    real = DoubleIntegrator(3, 0.01, mass=3.0)
    K, k, S = (x.detach() for x in policy.linear_gaussian(policy.step_phase(demos.n_steps)))
    rng = np.random.default_rng(1)
    x = demos.state[:, 0].copy()
    states, controls = [], []
    for t in range(demos.n_steps):
        u = k[t].numpy() - x @ K[t].numpy().T + 0.3 * rng.standard_normal((6, 3))
        states.append(x)
        controls.append(u)
        x = real.step(x, u + np.array([4.0, 0.0, 0.0]))
    executions = Demonstrations(state=np.stack(states, 1), control=np.stack(controls, 1), dt=0.01)
    ens = PerturbedPointMassEnsemble(3, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=1.0,
                                     force_noise_std=0.3)
    gen = EnsembleTrajectoryGenerator(policy, ens, init, demos.n_steps, freeze_policy=True)
    params = FixedParameterSets([DynamicsParameters(force_noise_std=0.3)] * 3)
    trainer = RobustTrainer(policy, None, init, params, executions,
                            Algorithm1Config(n_dynamics=3, n_samples=16, features="state", learning_rate=0.02,
                                             q_data_shrinkage=0.3),
                            generator=gen, parameters=ens.parameters())
    before = [p.detach().clone() for p in policy.parameters()]

    def final_x_gap():
        s, _ = gen.sample(params.sets, 16, seed=3)
        return abs(s[..., -1, 0].mean() - executions.state[:, -1, 0].mean())

    gap0 = final_x_gap()
    trainer.train(iterations=150, progress=False)
    gap1 = final_x_gap()
    assert gap1 < 0.3 * gap0, (gap0, gap1)
    for p, q in zip(policy.parameters(), before):
        assert torch.equal(p.detach(), q)  # the policy stayed frozen


@pytest.mark.parametrize("inputs,learn_mass", [("state", False), ("state_command", False), ("state", True)])
def test_compiled_ensemble_rollout_matches_the_torch_loop_with_gradients(inputs, learn_mass):
    """The numba rollout and adjoint equal the per-step torch graph: trajectories and the
    gradients of a loss with respect to the policy and to every ensemble parameter (the per-axis
    force noise included), for a perturbation of the state, of the state and the command, and
    with learned per-axis masses."""
    demos = demos_3d()
    torch.manual_seed(0)
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=8)
    ens = PerturbedPointMassEnsemble(3, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=5.0,
                                     force_noise_std=(0.7, 0.3, 1.1), inputs=inputs, reference_commands=demos.control,
                                     learn_mass=learn_mass, mass_spread=0.4 if learn_mass else 0.0, seed=2)
    assert ens.weights[0].shape[1] == (9 if inputs == "state_command" else 6)
    assert (ens.mass_parameter.requires_grad, float(ens.log_mass_ratio.detach().abs().max()) > 0.1) == (learn_mass, learn_mass)
    init = GaussianInitialState.fit(demos)
    params = [DynamicsParameters(init_position_noise_std=0.01)] * 3
    fast = EnsembleTrajectoryGenerator(policy, ens, init, 30)
    slow = EnsembleTrajectoryGenerator(policy, ens, init, 30, compiled=False)
    assert fast.compiled and not slow.compiled
    noise = fast.noise(3, 4, torch.Generator().manual_seed(1))
    weights = torch.randn(30, 9, 12, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    grads = []
    for gen in (fast, slow):
        for p in list(policy.parameters()) + list(ens.parameters()):
            p.grad = None
        Z = gen.rollout_time_major(params, noise)
        (torch.sin(Z) * weights).sum().backward()
        grads.append([p.grad.clone() for p in list(policy.parameters()) + list(ens.parameters())])
        if gen is fast:
            Z_fast = Z.detach().clone()
    np.testing.assert_allclose(Z_fast.numpy(), Z.detach().numpy(), rtol=1e-10, atol=1e-12)
    for a, b in zip(*grads):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-8, atol=1e-10)


class FakeRobot:
    """A 'real system' for Algorithm 2 without Drake: a point mass (3 kg) with a hidden constant
    push (6 N along x) and force noise, executed from the policy's tables; with stop_first, the
    first execution of every batch is reported as stopped (unstable), to check that it is
    counted and skipped."""

    def __init__(self, demos, mass=3.0, push=(6.0, 0.0, 0.0), force_noise=0.5, stop_first=True):
        self.demos, self.calls = demos, 0
        self.real = DoubleIntegrator(3, demos.dt, mass=mass)
        self.push, self.force_noise, self.stop_first = np.asarray(push, float), force_noise, stop_first

    def __call__(self, policy, starts, seeds, discriminator):
        from gamp_drake.systems.hardware import ExecutionRecord
        self.calls += 1
        T = self.demos.n_steps
        with torch.no_grad():
            K, k, S = (x.numpy() for x in policy.linear_gaussian(policy.step_phase(T)))
        records = []
        for i, (p0, seed) in enumerate(zip(starts, seeds)):
            rng = np.random.default_rng(seed)
            x = np.concatenate([p0, np.zeros(3)])
            states, controls = [], []
            for t in range(T):
                u = k[t] - K[t] @ x + S[t] @ rng.standard_normal(3)
                states.append(x)
                controls.append(u)
                x = self.real.step(x, u + self.push + self.force_noise * rng.standard_normal(3))
            stopped = "joint speed limit exceeded" if self.stop_first and i == 0 else None
            records.append(ExecutionRecord(np.array(states), np.array(controls), self.demos.dt, 1.0,
                                           stopped, -1.0))
        return records


def test_algorithm2_loop_learns_the_real_system():
    from gamp_drake.training import Algorithm2, Algorithm2Config
    demos = demos_3d()
    robot = FakeRobot(demos)
    loop = Algorithm2(demos, robot, Algorithm2Config(n_members=3, n_executions=6, policy_seconds=1.0,
                                                     dynamics_seconds=3.0, n_basis=8))
    first = loop.iterate()
    assert robot.calls == 1 and first["n_executions"] == 6 and first["n_used"] == 5
    assert first["stopped"] == ["joint speed limit exceeded"] and first["log_dq_mean"] == -1.0
    assert first["model_vs_real_bd_after"] < 0.7 * first["model_vs_real_bd_before"]
    for key in ("real", "gains", "seconds", "policy_iterations", "dynamics_iterations", "force_noise_std"):
        assert key in first
    second = loop.iterate()
    assert second["iteration"] == 1 and len(loop.executions) == 2


def test_algorithm2_policy_updates_with_the_neural_discriminator_restart_its_schedule():
    """Each policy update: D_q alone for 60 % of its steps, then a fresh classifier at the scaled
    learning rate; the next update starts again at the policy's own rate."""
    from gamp_drake.training import Algorithm2, Algorithm2Config
    demos = demos_3d()
    cfg = Algorithm2Config(n_members=2, n_executions=6, policy_iterations=10, dynamics_iterations=5, n_basis=8,
                           neural_discriminator=True)
    loop = Algorithm2(demos, FakeRobot(demos), cfg)
    trainer = loop.policy_trainer
    rates, classifiers = [], []
    for _ in range(2):
        loop.iterate()
        rates.append(trainer.optimizer.param_groups[0]["lr"])
        classifiers.append(trainer.neural)
        assert trainer.history["neural_from_iteration"] == trainer.iteration - 4
    assert rates == [cfg.policy.learning_rate * cfg.neural.policy_lr_scale] * 2
    assert classifiers[0] is not classifiers[1] and len(classifiers[1].history) == 4
    assert np.isfinite(trainer.history["loss"]).all()
    with pytest.raises(ValueError, match="neural_discriminator"):
        Algorithm2Config(neural_discriminator="yes")


def test_surface_spring_damper_holds_a_pressing_point_mass():
    """The model's table: a point mass pressed down with 8 N settles 8/k below the surface; the
    compiled rollout (and its adjoint) with the surface equals the torch loop."""
    demos = demos_3d()
    ens = PerturbedPointMassEnsemble(2, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=0.0,
                                     surface=(0.4, 1e4, 200.0))
    x = torch.tensor([[[0.1, 0.0, 0.4, 0.0, 0.0, 0.0]]], dtype=torch.float64).expand(2, 1, 6)
    press = torch.tensor([0.0, 0.0, -8.0], dtype=torch.float64).expand(2, 1, 3)
    with torch.no_grad():
        for _ in range(300):
            x = ens.step(x, press)
    np.testing.assert_allclose(x[..., 2].numpy(), 0.4 - 8.0 / 1e4, atol=1e-5)
    assert abs(float(x[0, 0, 5])) < 1e-4
    torch.manual_seed(0)
    ctrl = demos.control.copy()
    ctrl[..., 2] -= 8.0
    pressed = Demonstrations(state=demos.state, control=ctrl, dt=demos.dt)
    policy = TimeFeedbackPolicy.from_demonstrations(pressed, n_basis=8)
    surf = PerturbedPointMassEnsemble(2, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=3.0,
                                      surface=(0.41, 1e4, 200.0), seed=4)
    init = GaussianInitialState.fit(demos)
    fast = EnsembleTrajectoryGenerator(policy, surf, init, 40)
    slow = EnsembleTrajectoryGenerator(policy, surf, init, 40, compiled=False)
    noise = fast.noise(2, 3, torch.Generator().manual_seed(1))
    params = [DynamicsParameters()] * 2
    out = []
    for gen in (fast, slow):
        for p in list(policy.parameters()) + list(surf.parameters()):
            p.grad = None
        Z = gen.rollout_time_major(params, noise)
        (Z[:, 2] ** 2).sum().backward()
        out.append((Z.detach().clone(), [p.grad.clone() for p in list(policy.parameters()) + list(surf.parameters())]))
    assert (out[0][0][:, 2] < 0.41).any()  # in contact for part of the rollout
    np.testing.assert_allclose(out[0][0].numpy(), out[1][0].numpy(), rtol=1e-10, atol=1e-12)
    for a, b in zip(out[0][1], out[1][1]):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-7, atol=1e-9)
    with pytest.raises(ValueError, match="surface"):
        PerturbedPointMassEnsemble(1, 2, 0.01, 3.0, surface=(0.4, 1e4, 200.0))


def heavy_robot(demos):
    """The FakeRobot with a heavier real mass (6 kg along every axis), no push, no noise."""
    return FakeRobot(demos, mass=6.0, push=(0.0, 0.0, 0.0), force_noise=0.0, stop_first=False)


def test_learned_apparent_mass_moves_towards_the_real_mass_and_is_bounded():
    from gamp_drake.training import Algorithm2, Algorithm2Config
    demos = demos_3d()
    loop = Algorithm2(demos, heavy_robot(demos), Algorithm2Config(
        n_members=3, n_executions=6, policy_iterations=20, dynamics_iterations=150, n_basis=8,
        perturbation_std=0.5, learn_mass=True, mass_spread=0.1, keep_best_model=False))
    figures = loop.iterate()
    mass = np.array(figures["apparent_mass"])
    assert mass.shape == (3, 3) and mass[:, :2].mean() > 4.5, mass  # from ~3 kg towards 6 kg in the plane
    # The demos' height velocity never varies (a constant climb): that axis keeps 3 kg.
    assert loop.ensemble.mass_axes == (True, True, False) and np.all(mass[:, 2] == 3.0)
    assert figures["model_vs_real_bd_after"] < 0.5 * figures["model_vs_real_bd_before"]
    bounded = PerturbedPointMassEnsemble(2, 3, 0.01, 3.0, learn_mass=True, max_mass_ratio=4.0)
    with torch.no_grad():
        bounded.mass_parameter.fill_(100.0)
    np.testing.assert_allclose(bounded.apparent_mass.detach().numpy(), 12.0)
    with pytest.raises(ValueError, match="mass_spread"):
        PerturbedPointMassEnsemble(1, 3, 0.01, 3.0, mass_spread=0.2)
    with pytest.raises(ValueError, match="mass_axes"):
        PerturbedPointMassEnsemble(1, 3, 0.01, 3.0, learn_mass=True, mass_axes=(True, False))


def test_dynamics_update_keeps_the_best_model_it_visits():
    """A dynamics update that wanders (a far too large learning rate) ends on the best model it
    visited under the selection score, never worse than where it started; without the selection
    it ends worse."""
    from dataclasses import replace
    from gamp_drake.training import Algorithm2, Algorithm2Config
    from gamp_drake.training.algorithm2 import _BestModel
    demos = demos_3d()
    results = {}
    for keep in (True, False):
        cfg = Algorithm2Config(n_members=2, n_executions=6, policy_iterations=20, dynamics_iterations=60,
                               n_basis=8, keep_best_model=keep, select_every=5, seed=3)
        cfg.dynamics = replace(cfg.dynamics, learning_rate=3.0, grad_clip=0.0)
        loop = Algorithm2(demos, None, cfg)
        start = None  # the selection score of the ensemble the update starts from

        def executor(policy, starts, seeds, discriminator, robot=heavy_robot(demos)):
            nonlocal start
            records = robot(policy, starts, seeds, discriminator)
            ex = np.stack([r.state for r in records])
            start = _BestModel(loop, ex, GaussianInitialState.fit(Demonstrations(
                state=ex, control=np.stack([r.control for r in records]), dt=demos.dt)), seed=7_000)
            return records
        loop.executor = executor
        figures = loop.iterate()
        results[keep] = (start.bd, _BestModel(loop, start.real, start.initial, seed=7_000).bd, figures)
    kept_start, kept_end, kept = results[True]
    assert kept_end <= kept_start + 1e-12 and "dynamics_selected_iteration" in kept
    free_start, free_end, _ = results[False]
    assert free_end > free_start


@pytest.mark.parametrize("inputs,surface", [("state", None), ("state_command", (0.4, 1e4, 200.0))])
def test_learned_member_in_drake_equals_the_compiled_rollout(inputs, surface):
    """The Drake execution path of a learned model (PolicySystem → LearnedDynamicsSystem with a
    member's numpy snapshot, noise replayed) gives the compiled torch rollout's trajectory for
    the same noise: member j, learned masses, learned force noise, command-dependent
    perturbation and the model's table included."""
    from gamp_drake.systems.diagrams import build_model_diagram, run_model_diagram
    demos = demos_3d()
    torch.manual_seed(0)
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=8)
    ens = PerturbedPointMassEnsemble(3, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=5.0,
                                     force_noise_std=(0.8, 0.5, 1.2), inputs=inputs, reference_commands=demos.control,
                                     learn_mass=True, mass_spread=0.4, surface=surface, seed=4)
    init = GaussianInitialState.fit(demos)
    gen = EnsembleTrajectoryGenerator(policy, ens, init, demos.n_steps)
    params = [DynamicsParameters(init_position_noise_std=0.01)] * 3
    noise = gen.noise(3, 1, torch.Generator().manual_seed(5))  # one sample per member
    with torch.no_grad():
        Z = gen.rollout_time_major(params, noise).numpy()
    for j in range(3):
        member = ens.snapshot(j)
        model = build_model_diagram(policy, member, Z[0, :6, j], member.force_noise_std,
                                    policy_noise=noise.policy[:, :, j].numpy(),
                                    force_noise=noise.force[:, :, j].numpy())
        states, commands = run_model_diagram(model, demos.n_steps)
        np.testing.assert_allclose(states, Z[:, :6, j], atol=1e-9)
        np.testing.assert_allclose(commands, Z[:, 6:, j], atol=1e-8)
    with pytest.raises(ValueError, match="member index"):
        ens.snapshot(3)


def test_learned_force_noise_is_per_axis():
    """A real system with force noise along one axis only: the dynamics update raises the
    ensemble's noise along that axis above its 1 N start and above the other axes' (which have no
    unmodelled noise to explain); members may also explain part of it by their MLPs."""
    from gamp_drake.training import Algorithm2, Algorithm2Config
    demos = demos_3d()
    robot = FakeRobot(demos, push=(0.0, 0.0, 0.0), force_noise=np.array([0.0, 6.0, 0.0]), stop_first=False)
    loop = Algorithm2(demos, robot, Algorithm2Config(
        n_members=3, n_executions=8, policy_iterations=20, dynamics_iterations=150, n_basis=8,
        perturbation_std=0.5, keep_best_model=False))
    figures = loop.iterate()
    sigma = np.array(figures["force_noise_std"])
    assert sigma.shape == (3, 3)
    mean = sigma.mean(0)
    assert mean[1] > 1.5 and mean[1] > 4 * max(mean[0], mean[2]) and np.median(sigma[:, 1]) > 1.0, sigma
    with pytest.raises(ValueError, match="force_noise_std"):
        PerturbedPointMassEnsemble(1, 3, 0.01, 3.0, force_noise_std=(1.0, 2.0))


def test_policy_noise_and_model_force_noise_enter_as_one_variance():
    """The learned force noise σ and the policy's own noise S are both white forces on the same
    mass, so a rollout depends on them only through S² + σ² (per axis): a policy with S and a
    model with σ give the state distribution of a policy with √(S² + σ²) and a noiseless model
    (state-dependent perturbations and learned masses included). This is why an update that
    infers σ below the policy's S leaves the next policy's optimal gains unchanged (it lowers S
    instead); without the compensation the variances differ (the check can fail)."""
    import copy
    demos = demos_3d()
    sigma, S = np.array([2.0, 1.0, 1.5]), 1.0
    noisy = PerturbedPointMassEnsemble(2, 3, 0.01, 3.0, reference_states=demos.state, perturbation_std=1.0,
                                       force_noise_std=tuple(sigma), learn_mass=True, mass_spread=0.3, seed=1)
    quiet = copy.deepcopy(noisy)
    with torch.no_grad():
        quiet.log_force_noise_std.fill_(np.log(1e-9))
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=8, kp_init=100.0, std_init=S, full_noise=False)
    louder = copy.deepcopy(policy)
    with torch.no_grad():
        louder.weight("log_std").copy_(torch.as_tensor(np.log(np.sqrt(S ** 2 + sigma ** 2))).expand(8, 3))
    init = GaussianInitialState.fit(demos)

    def variance(pol, model, seed):
        states, _ = EnsembleTrajectoryGenerator(pol, model, init, demos.n_steps).sample(
            [DynamicsParameters()] * 2, 8000, seed=seed)
        return states.mean(1)[:, 5:], states.var(1)[:, 5:]  # per member, step and coordinate

    mean_a, var_a = variance(policy, noisy, 0)
    mean_b, var_b = variance(louder, quiet, 1)
    _, var_c = variance(policy, quiet, 2)
    ratio_ab = (var_a / var_b).mean(1)  # time-averaged, per member and coordinate
    assert np.all(np.abs(ratio_ab - 1.0) < 0.06), ratio_ab
    assert np.abs(mean_a - mean_b).max() < 0.1 * np.sqrt(var_a).mean()
    assert (var_a / var_c).mean() > 1.5  # the model noise does add variance


def noisy_pd_demonstrations(kp=150.0, noise=3.0, mass=3.0, n_demos=24, n_steps=80, dt=0.01, seed=0):
    """Demos of a point mass tracking a circle with PD gains (kp, critical·0.7 damping) and a
    white force noise `noise` N per axis: the spread a policy must reproduce."""
    rng = np.random.default_rng(seed)
    phase = np.arange(n_steps) / n_steps
    ref = np.stack([0.1 * np.sin(2 * np.pi * phase), 0.1 * np.cos(2 * np.pi * phase), np.zeros(n_steps)], -1)
    vref = np.gradient(ref, dt, axis=0)
    kv = 1.4 * np.sqrt(kp * mass)
    plant = DoubleIntegrator(3, dt, mass=mass)
    states, controls = np.zeros((n_demos, n_steps, 6)), np.zeros((n_demos, n_steps, 3))
    for i in range(n_demos):
        x = np.concatenate([ref[0] + 0.003 * rng.standard_normal(3), vref[0]])
        for k in range(n_steps):
            u = kp * (ref[k] - x[:3]) + kv * (vref[k] - x[3:]) + noise * rng.standard_normal(3)
            states[i, k], controls[i, k] = x, u
            x = plant.step(x, u)
    return Demonstrations(state=states, control=controls, dt=dt)


@pytest.mark.slow
def test_gains_rise_with_the_model_noise_only_beyond_the_policy_noise():
    """The paper's 'higher stochasticity inferred → higher gains', and its threshold. Policies
    trained (same start, seeds, steps) against models with a fixed force noise σ reproduce
    demos whose spread needs a force noise of about S* ≈ 2.5 N from the policy: σ = 1.5 N
    (0.6 S*) costs the policy part of its own noise (S² falls by about σ², the identity above) and
    barely moves its gains; σ = 6 N (2.4 S*) is more noise than the demos allow, and only higher
    gains (which damp all noise) can bring the spread back."""
    demos = noisy_pd_demonstrations()  # kp 150, 3 N of noise on 3 kg
    init = GaussianInitialState.fit(demos)
    result = {}
    for sigma in (0.3, 1.5, 6.0):
        torch.manual_seed(0)
        policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=10, kp_init=150.0,
                                                        kv_init=1.4 * np.sqrt(150.0 * 3.0), std_init=3.0)
        model = PerturbedPointMassEnsemble(2, 3, demos.dt, 3.0, reference_states=demos.state, perturbation_std=0.0,
                                           force_noise_std=sigma)
        trainer = RobustTrainer(policy, None, init, FixedParameterSets([DynamicsParameters()] * 2), demos,
                                Algorithm1Config(n_dynamics=2, n_samples=32, features="state", learning_rate=0.02),
                                generator=EnsembleTrajectoryGenerator(policy, model, init, demos.n_steps))
        trainer.train(iterations=200, progress=False)
        with torch.no_grad():
            std = policy.terms(policy.step_phase(demos.n_steps))[-1].mean(0).numpy()
        result[sigma] = (policy.gains_summary(demos.n_steps), std)
    (low, s_low), (mid, s_mid), (high, s_high) = result[0.3], result[1.5], result[6.0]
    # Below the policy's noise: gains within 20 %, the policy's own noise lower by ≈ σ² (axis
    # mean; 200 steps leave each axis within about 30 % of it, seeds 0 and 1).
    assert abs(mid["kp_mean"] / low["kp_mean"] - 1.0) < 0.2, (low, mid)
    assert np.all(s_mid < s_low)
    np.testing.assert_allclose((s_mid ** 2).mean(), (s_low ** 2).mean() - 1.5 ** 2 + 0.3 ** 2, rtol=0.2)
    # Beyond it: stiffer and more damped, the policy's noise nearly gone.
    assert high["kp_mean"] > 2.0 * low["kp_mean"] and high["kv_mean"] > 1.2 * low["kv_mean"], (low, high)
    assert np.all(s_high < 0.5 * s_low)
