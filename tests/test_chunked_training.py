"""GAMP on chunks for time-independent policies, trajectory metrics, and the moving-object and
high-dimensional experiments end to end."""

import json

import numpy as np
import pytest
import torch

from gamp_drake.data import Demonstrations
from gamp_drake.dynamics import DoubleIntegrator
from gamp_drake.metrics import diverged, mae_to_closest
from gamp_drake.policies import MLPGaussianPolicy, ProductOfPolicies
from gamp_drake.taskspaces import FixedFrameMap, ObjectFrameMap, planar_pose_context
from gamp_drake.training import (ChunkedAdversarialTrainer, ChunkedConfig, fit_behaviour_cloning,
                                 rollout_time_independent)


def attractor_demos(n=8, T=60, dt=0.02, seed=0):
    """A stable point attractor: ẍ = −16 (x − g) − 8 ẋ from random starts, g = (0.3, −0.2)."""
    rng = np.random.default_rng(seed)
    goal = np.array([0.3, -0.2])
    x = rng.uniform(-0.5, 0.5, (n, 2))
    v = np.zeros((n, 2))
    state, control = [], []
    for _ in range(T):
        a = -16 * (x - goal) - 8 * v
        state.append(np.concatenate([x, v], -1))
        control.append(a)
        x, v = x + dt * v + 0.5 * dt ** 2 * a, v + dt * a
    return Demonstrations(state=np.stack(state, 1), control=np.stack(control, 1), dt=dt, name="attractor")


def test_gamp_on_chunks_moves_rollouts_towards_the_demos():
    """From an untrained MLP (mean ≈ 0: the point mass drifts), 200 GAMP iterations raise the
    demos' density q_data of the rollouts by a wide margin (seeded; 80 iterations are too few for
    a margin that holds across seeds)."""
    demos = attractor_demos()
    dyn = DoubleIntegrator(2, demos.dt)
    torch.manual_seed(0)
    policy = MLPGaussianPolicy(4, 2, hidden=(32, 32), covariance="cholesky", init_log_std=-1.0)
    policy.normalize_to_demonstrations(demos)
    config = ChunkedConfig(n_chunks=32, chunk_length=20, n_components=3, learning_rate=1e-2,
                           position_noise_std=0.02, reinit_every=20)
    trainer = ChunkedAdversarialTrainer(policy, dyn, demos, config=config)

    def score():
        with torch.no_grad():
            g = torch.Generator().manual_seed(5)
            states, _ = rollout_time_independent(policy, dyn, demos.state[:, 0], demos.n_steps, generator=g)
            z = trainer.features(states)
            return float(trainer.log_densities(z, trainer.q_data).mean())

    before = score()
    trainer.train(iterations=200, progress=False)
    after = score()
    assert len(trainer.history["loss"]) == 200 and np.isfinite(trainer.history["loss"]).all()
    assert after > before + 6.0, (before, after)
    # Seeded: the same config gives the same first losses.
    torch.manual_seed(0)
    again = MLPGaussianPolicy(4, 2, hidden=(32, 32), covariance="cholesky", init_log_std=-1.0)
    again.normalize_to_demonstrations(demos)
    t2 = ChunkedAdversarialTrainer(again, dyn, demos, config=config)
    t2.train(iterations=3, progress=False)
    np.testing.assert_allclose(t2.history["loss"], trainer.history["loss"][:3], rtol=1e-10)


def test_per_space_discriminator_is_the_sum_of_log_densities():
    """eqs. 6–7: log q = Σ_p log q_p(T_p(ξ)); the object-frame space sees each demo in its own
    object's frame."""
    demos = attractor_demos(n=6, T=30)
    ctx = planar_pose_context(torch.tensor(np.random.default_rng(1).uniform(-1, 1, (6, 2))),
                              torch.tensor(np.random.default_rng(2).uniform(-1, 1, 6))).numpy()
    demos = Demonstrations(state=demos.state, control=demos.control, dt=demos.dt, context=ctx)
    maps = [FixedFrameMap(np.eye(2), np.zeros(2)), ObjectFrameMap(2)]
    policy = ProductOfPolicies.with_mlp_experts(maps, 2, context_dim=6, hidden=(8,), covariance="cholesky")
    trainer = ChunkedAdversarialTrainer(policy, DoubleIntegrator(2, demos.dt), demos, maps,
                                        ChunkedConfig(n_chunks=8, chunk_length=10, n_components=2))
    state = torch.as_tensor(demos.state[:, :5])
    c = torch.as_tensor(ctx).unsqueeze(1).expand(-1, 5, -1)
    z = trainer.features(state, c)
    total = trainer.log_densities(z, trainer.q_data)
    separate = sum(m.log_prob(zp.reshape(-1, 4)).reshape(6, 5) for m, zp in zip(trainer.q_data, z))
    np.testing.assert_allclose(total.numpy(), separate.numpy(), atol=1e-12)
    # Object-frame features of demo 0's first state, by hand.
    p, R = ctx[0, :2], ctx[0, 2:].reshape(2, 2)
    np.testing.assert_allclose(z[1][0, 0, :2].numpy(), R.T @ (demos.state[0, 0, :2] - p), atol=1e-12)
    trainer.train(iterations=2, progress=False)
    assert len(trainer.q_samples) == 2


def test_state_control_features_add_the_command_in_each_task_space():
    """features="state_control" (eqs. 5–7 under acceleration or force control): [y_p, ẏ_p, J_p u];
    the object-frame space sees the command in the object's axes; q_data is fitted on 6-D points."""
    demos = attractor_demos(n=6, T=30)
    ctx = planar_pose_context(torch.tensor(np.random.default_rng(1).uniform(-1, 1, (6, 2))),
                              torch.tensor(np.random.default_rng(2).uniform(-1, 1, 6))).numpy()
    demos = Demonstrations(state=demos.state, control=demos.control, dt=demos.dt, context=ctx)
    maps = [FixedFrameMap(np.eye(2), np.zeros(2)), ObjectFrameMap(2)]
    policy = ProductOfPolicies.with_mlp_experts(maps, 2, context_dim=6, hidden=(8,), control="force", mass=2.0)
    config = ChunkedConfig(n_chunks=8, chunk_length=10, n_components=2, features="state_control")
    trainer = ChunkedAdversarialTrainer(policy.normalize_to_demonstrations(demos), DoubleIntegrator(2, demos.dt, mass=2.0),
                                        demos, maps, config)
    assert [m.means.shape[-1] for m in trainer.q_data] == [6, 6]
    z = trainer.features(torch.as_tensor(demos.state[:1, :1]), torch.as_tensor(ctx[None, :1]),
                         torch.as_tensor(demos.control[:1, :1]))
    R = ctx[0, 2:].reshape(2, 2)
    np.testing.assert_allclose(z[1][0, 0, 2:4].numpy(), R.T @ demos.state[0, 0, 2:], atol=1e-12)
    np.testing.assert_allclose(z[1][0, 0, 4:].numpy(), R.T @ demos.control[0, 0], atol=1e-12)
    np.testing.assert_allclose(z[0][0, 0, 4:].numpy(), demos.control[0, 0], atol=1e-12)
    trainer.train(iterations=3, progress=False)
    assert np.isfinite(trainer.history["loss"]).all() and len(trainer.q_samples) == 2
    with pytest.raises(ValueError, match="features"):
        ChunkedConfig(features="commands")


def test_behaviour_cloning_minibatches_fit_a_product_policy():
    demos = attractor_demos()
    torch.manual_seed(0)
    policy = ProductOfPolicies.with_mlp_experts([FixedFrameMap(np.eye(2), np.zeros(2))], 2, hidden=(32,),
                                                ).normalize_to_demonstrations(demos)
    history = fit_behaviour_cloning(policy, demos, iterations=300, learning_rate=3e-3, batch_size=256)
    assert len(history) == 300
    assert np.mean(history[-20:]) < np.mean(history[:20]) - 0.5
    with torch.no_grad():
        mean, _ = policy(torch.as_tensor(demos.state))
    residual = np.abs(mean.numpy() - demos.control)
    # The demos' law u = −16 (x − g) − 8 ẋ is recovered where the data are (median error; the
    # few large commands at the starts get wide variances under maximum likelihood).
    assert np.median(residual) < 0.1 * np.median(np.abs(demos.control))
    with pytest.raises(ValueError, match="batch_size"):
        fit_behaviour_cloning(policy, demos, iterations=1, batch_size=0)


@pytest.mark.parametrize("field, value, message", [
    ("chunk_length", 1, "chunk_length"), ("memory", 1.0, "memory"), ("n_components", 0, "n_components"),
    ("position_noise_std", -1.0, "position_noise_std"), ("learning_rate", 0.0, "learning_rate")])
def test_chunked_config_validation(field, value, message):
    with pytest.raises(ValueError, match=message):
        ChunkedConfig(**{field: value})


def test_trajectory_metrics():
    refs = np.zeros((2, 5, 2))
    refs[1] += 1.0
    x = np.stack([np.full((5, 2), 0.9), np.full((5, 2), 0.2), np.full((5, 2), 50.0)])
    mae, idx = mae_to_closest(x, refs)
    np.testing.assert_allclose(mae, [0.1, 0.2, 49.0])
    np.testing.assert_array_equal(idx, [1, 0, 1])
    x[1, 3, 0] = np.nan
    np.testing.assert_array_equal(diverged(x, refs), [False, True, True])
    with pytest.raises(ValueError, match="positions, references"):
        mae_to_closest(x[:, :3], refs)


@pytest.mark.parametrize("system", ["simple_integrator", "double_integrator"])
def test_moving_object_cli_end_to_end(tmp_path, data_dir, system):
    from gamp_drake.experiments.cli import main
    out = tmp_path / "mo.json"
    assert main(["moving-object", "--data-dir", str(data_dir), "--out", str(out), "--plots", str(tmp_path),
                 "--system", system, "--imitation-seconds", "0.5", "--adversarial-seconds", "60",
                 "--adversarial-iterations", "20", "--no-progress"]) == 0
    result = json.loads(out.read_text())
    assert result["config"]["system"] == system
    for name in ("task_space", "mlp"):
        row = result["rows"][name]
        assert set(row) == {"gamp_noise", "gamp", "imitation"}
        for r in row.values():
            assert r["train_mae"]["mean"] > 0 and r["test_mae"]["std"] >= 0 and isinstance(r["diverged"], int)
        assert result["iterations"][name]["gamp"] == 20
        assert (tmp_path / f"flow_{name}.png").stat().st_size > 10_000


def test_velocity_commanded_demonstrations_replay_on_the_simple_integrator(data_dir):
    from gamp_drake.data import build_moving_object_dataset, load_letters
    from gamp_drake.dynamics import SimpleIntegrator
    letters = load_letters(data_dir, "S,J")
    train, _ = build_moving_object_dataset(letters["S"], letters["J"], seed=0)
    demos = train.velocity_control()
    assert demos.state_dim == 2 and demos.velocity_commanded and demos.velocity_control() is demos
    np.testing.assert_array_equal(demos.positions, train.positions)
    x = demos.state[:, 0]
    for t in range(demos.n_steps - 1):
        x = SimpleIntegrator(2, demos.dt).step(x, demos.control[:, t])
    np.testing.assert_allclose(x, demos.state[:, -1], atol=1e-12)


def test_velocity_control_product_uses_commands_in_its_discriminator(data_dir):
    """Under velocity control each space's features are [y_p, J_p u] (eq. 7): the object-frame
    features of a demo step are its position and velocity in the object's axes."""
    import gamp_drake as gd
    from gamp_drake.data import build_moving_object_dataset, load_letters
    from gamp_drake.experiments.moving_object import discriminator_maps
    from gamp_drake.policies import ProductOfPolicies
    from gamp_drake.training import ChunkedAdversarialTrainer, ChunkedConfig
    letters = load_letters(data_dir, "S,J")
    train = build_moving_object_dataset(letters["S"], letters["J"], seed=0)[0].velocity_control()
    policy = ProductOfPolicies.with_mlp_experts(discriminator_maps(), 2, context_dim=6, hidden=(8,),
                                                control="velocity").normalize_to_demonstrations(train)
    trainer = ChunkedAdversarialTrainer(policy, gd.SimpleIntegrator(2, train.dt), train, discriminator_maps(),
                                        ChunkedConfig(n_chunks=8, chunk_length=10, n_components=3, q_samples_points=50))
    c = train.context[0]
    p, R = c[:2], c[2:].reshape(2, 2)
    z = trainer.features(torch.as_tensor(train.state[:1, :1]), torch.as_tensor(c[None, None]),
                         torch.as_tensor(train.control[:1, :1]))
    np.testing.assert_allclose(z[1][0, 0].numpy(), np.r_[R.T @ (train.state[0, 0] - p), R.T @ train.control[0, 0]],
                               atol=1e-12)
    trainer.train(iterations=3, progress=False)
    assert np.isfinite(trainer.history["loss"]).all()


def test_high_dim_end_to_end(tmp_path, data_dir):
    from gamp_drake.data import load_letters
    from gamp_drake.experiments.cli import main
    from gamp_drake.experiments.high_dim import concatenate_letters
    letters = load_letters(data_dir, "G,S")
    demos = concatenate_letters(letters, 6, np.random.default_rng(0))
    assert demos.state.shape[1:] == (200, 12) and len(demos.metadata["letters"]) == 3
    first = demos.metadata["letters"][0]
    np.testing.assert_allclose(np.sort(demos.positions[:, 0, 0]),
                               np.sort(letters[first].positions[:demos.n_demos, 0, 0]))
    out = tmp_path / "hd.json"
    assert main(["high-dim", "--data-dir", str(data_dir), "--out", str(out), "--plots", str(tmp_path),
                 "--dims", "2,4", "--concatenations", "1", "--imitation-seconds", "0.3",
                 "--eval-times", "0.001,0.002,0.6", "--no-progress"]) == 0
    result = json.loads(out.read_text())
    for dim in ("2", "4"):  # one step outlasts 1 ms, so the second segment starts past its time
        r = result["dims"][dim]
        assert r["times_s"] == [0.0, 0.001, 0.002, 0.6]
        assert len(r["log_final_dist"]) == len(r["log_final_std"]) == 4 and isinstance(r["diverged"], int)
    assert (tmp_path / "high_dim.png").exists()


def test_high_dim_with_the_neural_discriminator_follows_the_schedule(tmp_path, data_dir):
    """D_φ joins at the first evaluation time at or after 60 % of the last (here the third of
    three segments of 3 iterations: from iteration 6), and the evaluations stay finite."""
    from gamp_drake.experiments.cli import main
    out = tmp_path / "hd.json"
    assert main(["high-dim", "--data-dir", str(data_dir), "--out", str(out), "--dims", "2", "--concatenations", "1",
                 "--imitation-seconds", "30", "--imitation-iterations", "20", "--eval-times", "100,200,300",
                 "--iterations-per-eval", "3", "--neural-discriminator", "--no-progress"]) == 0
    run = json.loads(out.read_text())["dims"]["2"]["runs"][0]
    assert run["iterations"] == 9 and run["neural_from_iteration"] == 6 and run["classifier_steps"] == 3
    from gamp_drake.experiments.high_dim import HighDimConfig
    with pytest.raises(ValueError, match="eval_times_s"):  # no evaluation time where D_φ could join
        HighDimConfig(neural_discriminator=True, eval_times_s=(100.0, 1000.0))
    assert all(np.isfinite(f["log_final_dist"]) for f in run["figures"])
