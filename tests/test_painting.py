"""The painting task: per-space discriminator, time-dependent product of policies over joint and
pose spaces, its torch and Drake paths, the painting scene and the experiment end to end."""

import json

import numpy as np
import pytest
import torch

from gamp_drake.data.painting import build_painting_dataset
from gamp_drake.discriminators import TimeGaussian
from gamp_drake.dynamics import DoubleIntegrator, DynamicsParameters, GaussianInitialState
from gamp_drake.experiments.painting import (PaintingConfig, final_box_poses, final_pose_bd,
                                             painting_task_maps, run_painting, draw_test_contexts)
from gamp_drake.policies import TimeFeedbackPolicy, TimeProductOfPolicies
from gamp_drake.systems.painting import execute_painting, joint_limit_violation
from gamp_drake.systems.panda import Q_REFERENCE, Q_UPPER
from gamp_drake.taskspaces.maps import IdentityMap
from gamp_drake.training import ProductTrajectoryGenerator, fit_behaviour_cloning


@pytest.fixture(scope="module")
def demos(painting_demos):
    return painting_demos


@pytest.fixture(scope="module")
def maps(painting_maps):
    return painting_maps


@pytest.fixture(scope="module")
def policy(demos, maps):
    torch.manual_seed(0)
    pol = TimeProductOfPolicies.from_demonstrations(maps, demos, n_basis=10, kp_init=50.0, kp_max=400.0,
                                                    kv_max=40.0, full_noise=False)
    fit_behaviour_cloning(pol, demos, iterations=20, learning_rate=0.05)
    return pol


def test_block_diagonal_time_gaussian_is_the_product_of_per_block_models():
    rng = np.random.default_rng(0)
    z = rng.standard_normal((12, 5, 7)) @ rng.standard_normal((7, 7))
    joint = TimeGaussian.fit(z, reg=1e-3, blocks=(3, 4))
    parts = [TimeGaussian.fit(z[..., :3], reg=1e-3), TimeGaussian.fit(z[..., 3:], reg=1e-3)]
    x = torch.tensor(rng.standard_normal((4, 5, 7)), requires_grad=True)
    expected = parts[0].log_prob(x[..., :3]) + parts[1].log_prob(x[..., 3:])
    got = joint.log_prob(x)
    np.testing.assert_allclose(got.detach().numpy(), expected.detach().numpy(), rtol=1e-12)
    grad_got, = torch.autograd.grad(got.sum(), x)
    grad_expected, = torch.autograd.grad(expected.sum(), x)
    np.testing.assert_allclose(grad_got.numpy(), grad_expected.numpy(), rtol=1e-10, atol=1e-12)
    # The memory update keeps the blocks: cross-block covariances stay zero.
    joint.update(z[None, :6].repeat(2, 0)[0], 0.5)
    assert np.abs(joint.cov[:, :3, 3:]).max() == 0.0
    with pytest.raises(ValueError, match="features"):
        joint.update(z[..., :6], 0.5)
    with pytest.raises(ValueError, match="blocks"):
        TimeGaussian.fit(z, blocks=(3, 3))


def test_single_joint_space_expert_is_the_feedback_policy_itself(demos):
    expert = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=8, kp_init=30.0)
    with torch.no_grad():
        expert.weights.add_(0.1 * torch.randn(expert.weights.shape, generator=torch.Generator().manual_seed(1),
                                              dtype=torch.float64))
    product = TimeProductOfPolicies([IdentityMap(7)], [expert], 14)
    phase = product.step_phase(demos.n_steps)
    np.testing.assert_allclose(product.log_prob(demos.state, demos.control, phase).detach().numpy(),
                               expert.log_prob(demos.state, demos.control, phase).detach().numpy(), atol=1e-9)


def test_product_mean_is_the_weighted_least_squares_command(policy, demos, maps):
    """The closed-form product (eqs. 3–4) against an independent solve: the command u that
    minimizes Σ_p ‖J_p u + J̇_p q̇ − μ_p‖²_{Σ_p⁻¹}, stacked and solved by numpy's lstsq."""
    from gamp_drake.taskspaces.maps import task_space_states
    t = 100
    state = torch.tensor(demos.state[1, t])
    context = torch.tensor(demos.context[1])
    terms = policy.at(policy.terms(policy.step_phase(demos.n_steps)), t)
    with torch.no_grad():
        mean, L = policy.gaussian(state, terms, context)
        rows, rhs = [], []
        for (z, J, bias), (K, k, S) in zip(task_space_states(maps, state, context, with_bias=True), terms):
            mu = k - K @ z
            W = np.linalg.inv(S.numpy())  # Σ_p^{-1/2}
            rows.append(W @ J.numpy())
            rhs.append(W @ (mu - (0 if bias is None else bias)).numpy())
    u, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    np.testing.assert_allclose(mean.numpy(), u, atol=1e-8)
    precision = sum(r.T @ r for r in rows)
    np.testing.assert_allclose((L @ L.T).numpy(), precision, rtol=1e-8, atol=1e-6)


def test_torch_rollout_equals_the_drake_model_diagram_for_the_same_noise(policy, demos):
    from gamp_drake.systems.diagrams import build_model_diagram, run_model_diagram
    dynamics = DoubleIntegrator(7, demos.dt)
    initial = GaussianInitialState.fit(demos)
    generator = ProductTrajectoryGenerator(policy, dynamics, initial, demos.n_steps, demos.context[:1])
    noise = generator.noise(1, 1, torch.Generator().manual_seed(3))
    with torch.no_grad():
        states, controls = generator.rollout([DynamicsParameters()], noise)
    xi0 = states[0, 0, 0].numpy()
    model = build_model_diagram(policy, dynamics, xi0, policy_noise=noise.policy[:, :, 0].numpy(),
                                context=demos.context[0])
    drake_states, drake_commands = run_model_diagram(model, demos.n_steps)
    np.testing.assert_allclose(drake_states, states[0, 0].numpy(), atol=1e-9)
    np.testing.assert_allclose(drake_commands, controls[0, 0].numpy(), atol=1e-9)


def test_painting_execution_tracks_the_model_rollout(policy, demos):
    """The hardware-equivalent diagram (inverse dynamics on the Panda plant with the scene)
    against the double-integrator rollout, same policy noise: the joints agree within 5 mrad
    until the brush reaches the box (2.8 s; after that the barely trained policy presses into the
    box face, which the model does not have and the plant does)."""
    dynamics = DoubleIntegrator(7, demos.dt)
    generator = ProductTrajectoryGenerator(policy, dynamics, GaussianInitialState.fit(demos), demos.n_steps,
                                           demos.context[:1])
    noise = generator.noise(1, 1, torch.Generator().manual_seed(4))
    with torch.no_grad():
        states, _ = generator.rollout([DynamicsParameters()], noise)
    (run,) = execute_painting(policy, demos.context[0], [0], demos.n_steps * demos.dt,
                              policy_noise=noise.policy[:, :, 0].numpy())
    assert run.failure is None
    deviation = np.abs(run.state[:140, :7] - states[0, 0, :140, :7].numpy()).max()
    assert deviation < 5e-3
    assert deviation > 1e-6  # the plant is not the model: semi-implicit steps, the brush's mass


def test_failures_are_reported_not_dropped(demos):
    from gamp_drake.policies import LinearGaussianController
    T = demos.n_steps
    # A constant 40 rad/s² on joint 1 from rest: past twice the velocity limit within 0.3 s.
    k = np.zeros((T, 7))
    k[:, 0] = 40.0
    runaway = LinearGaussianController(np.zeros((T, 7, 14)), k, np.zeros((T, 7, 7)))
    (run,) = execute_painting(runaway, demos.context[0], [0], 1.0)
    assert run.failure is not None and "joint speed" in run.failure
    state = np.tile(np.r_[Q_REFERENCE, np.zeros(7)], (5, 1))
    assert joint_limit_violation(state) is None
    state[3, 5] = Q_UPPER[5] + 0.01
    assert "joint 6" in joint_limit_violation(state) and "step 3" in joint_limit_violation(state)


def test_final_pose_metric_and_test_contexts(demos):
    ref = final_box_poses(demos.state, demos.context)
    assert ref.shape == (3, 6)
    # Invariance: the demos end at the same place in the box frame (within the way-point noise).
    assert np.abs(ref[:, :3] - ref[:, :3].mean(0)).max() < 0.02
    assert final_pose_bd(ref, ref, (4e-6, 1e-4)) == pytest.approx(0.0, abs=1e-12)
    assert final_pose_bd(ref, ref + [0.01, 0, 0, 0, 0, 0], (4e-6, 1e-4)) > 0.1
    cfg = PaintingConfig(n_demos=3, n_test_contexts=4)
    ctx = draw_test_contexts(demos, cfg)
    assert list(ctx) == ["sigma_1", "sigma_1.41", "sigma_2"]
    poses = np.asarray(demos.metadata["box_poses"])
    # The same draws, scaled: σ_c = 2 lies twice as far from the mean as σ_c = 1.
    off1 = ctx["sigma_1"][:, :3] - poses[:, :3].mean(0)
    off2 = ctx["sigma_2"][:, :3] - poses[:, :3].mean(0)
    np.testing.assert_allclose(off2, 2 * off1, atol=1e-12)


def test_painting_experiment_end_to_end(tmp_path):
    cfg = PaintingConfig(n_demos=3, n_test_contexts=1, n_executions=2, sigma_scales=(2.0,), n_basis=8,
                         bc_iterations=5, gamp_iterations=1, n_samples=3,
                         evaluate_imitation=False)
    summary = run_painting(cfg, tmp_path, progress=False, log=lambda *_: None)
    data = json.loads((tmp_path / "painting.json").read_text())
    assert set(data["rows"]) == {"promp", "gamp"}
    for method in ("promp", "gamp"):
        assert set(data["rows"][method]) == {"train", "sigma_2"}
        for column in ("train", "sigma_2"):
            assert set(data["rows"][method][column]) == {"mean", "std"}
            assert data["failures"][method][column]["executions"] == (3 if column == "train" else 1) * 2
    assert data["train_seconds"] > 0 and summary["training"]["gamp_iterations"] == 1
    for name in ("painting_final_poses.png", "painting_gamp_train.html", "painting_gamp_sigma_2.html",
                 "painting_gamp.pt", "painting_gamp.json"):
        assert (tmp_path / name).stat().st_size > 0
    html = (tmp_path / "painting_gamp_train.html").read_text()
    assert "<html" in html.lower() and "meshcat" in html.lower()


def test_painting_cli_maps_its_options(monkeypatch, tmp_path):
    import gamp_drake.experiments.painting as painting
    from gamp_drake.experiments.cli import main
    seen = {}
    monkeypatch.setattr(painting, "run_painting", lambda config, out, progress, resume, executor: seen.update(
        config=config, out=out, resume=resume, executor=executor) or {"failed": {}})
    assert main(["painting", "--out", str(tmp_path), "--seed", "3", "--test-contexts", "5", "--executions", "4",
                 "--gamp-seconds", "12", "--no-html", "--no-imitation", "--no-progress", "--resume",
                 "--workers", "3", "--no-promp"]) == 0
    assert seen["resume"] is True and seen["executor"].workers == 3
    cfg = seen["config"]
    assert (cfg.seed, cfg.n_test_contexts, cfg.n_executions, cfg.gamp_seconds, cfg.record_html,
            cfg.evaluate_imitation, cfg.evaluate_promp, cfg.neural_discriminator) == (3, 5, 4, 12.0, False, False,
                                                                                    False, False)
    assert cfg.features == "state_control"  # the measured default, when --features is not given
    assert main(["painting", "--out", str(tmp_path), "--neural-discriminator", "--no-progress",
                 "--features", "state"]) == 0
    assert seen["config"].neural_discriminator is True and seen["config"].evaluate_promp is True
    assert seen["config"].features == "state"


def test_painting_gamp_with_the_neural_discriminator_follows_the_schedule():
    """D_q alone for the first 60 % of the iterations, then D_q · D_φ over the task-space features."""
    from gamp_drake.experiments.painting import train_gamp
    demos = build_painting_dataset(3, seed=1)
    cfg = PaintingConfig(n_demos=3, n_basis=6, bc_iterations=3, gamp_iterations=5, n_samples=3,
                         neural_discriminator=True)
    policy, imitation, figures = train_gamp(demos, cfg, progress=False, log=lambda *_: None)
    assert figures["gamp_iterations"] == 5 and figures["neural_from_iteration"] == 3
    assert all(np.isfinite(figures["gamp_loss"]))
    changed = [not torch.equal(a, b) for a, b in zip(policy.parameters(), imitation.parameters())]
    assert any(changed)


@pytest.mark.slow
def test_painting_tutorial_runs_top_to_bottom(monkeypatch):
    import runpy
    from pathlib import Path
    monkeypatch.setenv("TUTORIAL_ITERATIONS", "1")
    runpy.run_path(str(Path(__file__).resolve().parents[1] / "notebooks" / "02_painting_product_of_policies.py"))


def test_promp_context_ridge_by_leave_one_out(demos):
    from gamp_drake.baselines import ContextualProMP
    best, errors = ContextualProMP.choose_context_reg(demos, (1e-6, 1e-2, 1e2), n_basis=6)
    assert set(errors) == {1e-6, 1e-2, 1e2} and best == min(errors, key=errors.get)
    assert all(np.isfinite(v) and v > 0 for v in errors.values())
    # A huge ridge ignores the context: the conditioned mean is the mean of the others.
    assert errors[1e2] != errors[1e-6]
    with pytest.raises(ValueError, match="leave-one-out"):
        ContextualProMP.choose_context_reg(demos.subset([0, 1]), (1e-3,), n_basis=6)
    with pytest.raises(ValueError, match="promp_context_reg"):
        PaintingConfig(promp_context_reg="cv")
    with pytest.raises(ValueError, match="features"):  # GAMP's settings checked with the experiment's
        PaintingConfig(features="commands")
    with pytest.raises(ValueError, match="kp_max"):
        PaintingConfig(kp_max=0.0)


def test_painting_without_promp_runs_no_promp_unit(monkeypatch, tmp_path):
    import gamp_drake.experiments.painting as painting
    seen = {}
    monkeypatch.setattr(painting, "run_units", lambda units, results, key, path, log, after_each: seen.update(
        units=list(units)))
    for promp, imitation, expected in ((False, True, ["train", "gamp", "imitation"]),
                                       (True, False, ["train", "promp", "gamp"])):
        cfg = PaintingConfig(n_demos=3, n_test_contexts=1, sigma_scales=(2.0,), evaluate_promp=promp,
                             evaluate_imitation=imitation, record_html=False)
        painting.run_painting(cfg, tmp_path, progress=False, log=lambda *_: None)
        assert seen["units"] == expected
