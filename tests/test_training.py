"""Algorithm 1, checkpoints and the letters command end to end."""

import json

import numpy as np
import pytest
import torch

from gamp_drake.dynamics import (DoubleIntegrator, DynamicsParameters, FixedParameterSets,
                                 GaussianInitialState, UniformParameterDistribution)
from gamp_drake.policies import TimeFeedbackPolicy
from gamp_drake.training import Algorithm1Config, RobustTrainer, load_checkpoint, save_checkpoint


def make_trainer(demos, **config):
    policy = TimeFeedbackPolicy.from_demonstrations(demos, n_basis=15, kp_init=100.0)
    # Start off the demonstrations: a shifted feed-forward target, so that training has to pull
    # the sample mean back.
    with torch.no_grad():
        policy.weight("target_pos").add_(0.05)
    dist = UniformParameterDistribution(force_noise_std=(0.0, 5.0), init_position_noise_std=(0.0, 0.01))
    return RobustTrainer(policy, DoubleIntegrator(2, demos.dt), GaussianInitialState.fit(demos), dist,
                         demos, Algorithm1Config(features="state", learning_rate=0.02, **config))


def sample_mean_error(trainer, demos):
    states, _ = trainer.generator.sample([DynamicsParameters()], 64, seed=11)
    return float(np.abs(states[0].mean(0)[..., :2] - demos.positions.mean(0)).mean())


def test_short_training_lowers_loss_and_mean_error(letter_g):
    trainer = make_trainer(letter_g, seed=3)
    before = sample_mean_error(trainer, letter_g)
    history = trainer.train(iterations=300, progress=False)
    loss = np.array(history["loss"])
    assert loss[-30:].mean() < 0.7 * loss[:30].mean()
    assert sample_mean_error(trainer, letter_g) < 0.5 * before


def test_training_is_seeded(synthetic_demos):
    a, b, c = (make_trainer(synthetic_demos, seed=s) for s in (1, 1, 2))
    for t in (a, b, c):
        t.train(iterations=5, progress=False)
    assert a.history["loss"] == b.history["loss"]
    assert a.history["loss"] != c.history["loss"]
    torch.testing.assert_close(a.policy.weights, b.policy.weights)


def test_wall_clock_budget(synthetic_demos):
    trainer = make_trainer(synthetic_demos)
    history = trainer.train(seconds=0.3, progress=False)
    assert 0.3 <= history["seconds"][-1] < 1.0 and trainer.iteration > 5


def test_state_control_features_and_fixed_ensemble(synthetic_demos):
    policy = TimeFeedbackPolicy.from_demonstrations(synthetic_demos, n_basis=10)
    ensemble = FixedParameterSets([DynamicsParameters(), DynamicsParameters(force_noise_std=2.0)])
    trainer = RobustTrainer(policy, DoubleIntegrator(2, synthetic_demos.dt),
                            GaussianInitialState.fit(synthetic_demos), ensemble, synthetic_demos,
                            Algorithm1Config(n_dynamics=2, n_samples=8, features="state_control",
                                             time_reduction="sum"))
    trainer.train(iterations=3, progress=False)
    assert trainer.q_data.mean.shape == (100, 6) and trainer.q_samples.mean.shape == (2, 100, 6)
    assert trainer.params == ensemble.sets


@pytest.mark.parametrize("field, value, message", [
    ("n_samples", 1, "n_samples: expected ≥ 2"), ("memory", 1.0, "memory: expected 0 ≤ memory < 1"),
    ("time_reduction", "max", "time_reduction: expected one of"),
    ("features", "u", "features: expected one of"), ("learning_rate", 0.0, "learning_rate"),
])
def test_config_validation(field, value, message):
    with pytest.raises(ValueError, match=message):
        Algorithm1Config(**{field: value})


def test_checkpoint_round_trip_and_failed_write(tmp_path, synthetic_demos, monkeypatch):
    trainer = make_trainer(synthetic_demos)
    trainer.train(iterations=3, progress=False)
    path = save_checkpoint(tmp_path / "policy.pt", trainer.policy, trainer.config, extra={"letter": "s"})
    policy, config, extra = load_checkpoint(path)
    torch.testing.assert_close(policy.weights, trainer.policy.weights)
    torch.testing.assert_close(policy.noise_offdiag, trainer.policy.noise_offdiag)
    assert config["learning_rate"] == 0.02 and extra == {"letter": "s"}
    assert json.loads(path.with_suffix(".json").read_text())["config"]["features"] == "state"
    good = path.read_bytes()

    def broken(*args, **kwargs):
        raise RuntimeError("interrupted")
    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(RuntimeError, match="interrupted"):
        save_checkpoint(path, trainer.policy, trainer.config)
    assert path.read_bytes() == good


def test_letters_cli_end_to_end(tmp_path, data_dir):
    from gamp_drake.experiments.cli import main
    out = tmp_path / "results.json"
    code = main(["letters", "--data-dir", str(data_dir), "--letters", "G,S", "--seconds", "2",
                 "--out", str(out), "--plots", str(tmp_path / "plots"), "--no-progress"])
    assert code == 0
    results = json.loads(out.read_text())
    assert set(results["letters"]) == {"G", "S"}
    for env in ("theta1", "theta2", "theta3"):
        row = results["letters"]["G"]["gamp"][env]
        assert np.isfinite(row["mse"]) and 0 < row["bd"] < 5
        assert set(results["summary"]["gamp"][env]) == {"mse_mean", "mse_std", "bd_mean", "bd_std"}
    assert 2.0 <= results["train_seconds"]["G"] < 4.0
    assert (tmp_path / "plots" / "G.png").stat().st_size > 10_000
    assert (tmp_path / "checkpoints" / "S.pt").is_file()
    assert results["config"]["seconds"] == 2
    assert set(results["summary"]) == {"gamp", "gamp_nn", "promp", "promp_pd", "gmr_lqt", "hmm_lqt", "bc"}
    assert results["gamp_nn"]["G"]["neural_from_iteration"] < results["gamp_nn"]["G"]["iterations"]
    gains = results["promp_pd_gains"]["G"]
    assert gains["kp"] in (25.0, 100.0, 400.0, 1600.0) and gains["kv"] == pytest.approx(2 * gains["kp"] ** 0.5)
    # Tracking its own samples keeps the ProMP stable where its closed-form controller is not.
    assert results["letters"]["G"]["promp_pd"]["theta2"]["bd"] < results["letters"]["G"]["promp"]["theta2"]["bd"]


def test_letters_curve_pauses_without_changing_the_training(tmp_path, data_dir):
    """GAMP evaluated after 5 and 10 of 15 iterations: the final metrics are those of a run without
    pauses, and the 10-iteration point those of a run capped at 10."""
    from gamp_drake.experiments.letters import LettersConfig, run_letters
    common = dict(data_dir=str(data_dir), letters=["G"], seconds=1000.0, methods=("gamp",))
    curved = run_letters(LettersConfig(iterations=15, curve_iterations=(5, 10, 40), **common), progress=False,
                         log=lambda *a: None)
    plain = run_letters(LettersConfig(iterations=15, **common), progress=False, log=lambda *a: None)
    short = run_letters(LettersConfig(iterations=10, **common), progress=False, log=lambda *a: None)
    assert curved["iterations"]["G"] == 15 and set(curved["gamp_curve"]["G"]) == {"5", "10"}  # 40 is past the cap
    assert curved["letters"]["G"] == plain["letters"]["G"]
    assert curved["gamp_curve"]["G"]["10"] == short["letters"]["G"]["gamp"]
    assert curved["gamp_curve"]["G"]["5"] != curved["gamp_curve"]["G"]["10"]
    row = curved["curve_summary"]["10"]["theta2"]
    assert row["letters"] == 1 and row["bd_mean"] == short["letters"]["G"]["gamp"]["theta2"]["bd"]
    assert "gamp_curve" not in plain
    with pytest.raises(ValueError, match="curve_iterations"):
        LettersConfig(curve_iterations=(10, 5))
    with pytest.raises(ValueError, match="curve_iterations"):
        LettersConfig(curve_iterations=(0, 5))


def test_per_sample_controllers_see_the_same_noise_as_one_shared_controller(letter_g):
    """PerSampleControllerGenerator with n copies of one controller is TrajectoryGenerator's
    sample of it: the same p(ξ1) draws, policy and force noise, column by column."""
    from gamp_drake.baselines import ProMP
    from gamp_drake.dynamics import DoubleIntegrator, DynamicsParameters, GaussianInitialState
    from gamp_drake.training import PerSampleControllerGenerator, TrajectoryGenerator
    demos = letter_g
    controller = ProMP.fit(demos, n_basis=10).controller(DoubleIntegrator(2, demos.dt), demos.n_steps)
    initial = GaussianInitialState.fit(demos)
    params = [DynamicsParameters(force_noise_std=3.0, init_position_noise_std=0.01), DynamicsParameters()]
    shared = TrajectoryGenerator(controller, DoubleIntegrator(2, demos.dt), initial, demos.n_steps)
    each = PerSampleControllerGenerator(lambda n, rng: [controller] * n, DoubleIntegrator(2, demos.dt), initial,
                                        demos.n_steps)
    for a, b in zip(shared.sample(params, 6, seed=3), each.sample(params, 6, seed=3)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_letters_cli_reports_bad_input(tmp_path, capsys):
    from gamp_drake.experiments.cli import main
    assert main(["letters", "--data-dir", str(tmp_path), "--seconds", "1"]) == 2
    assert "no letter files" in capsys.readouterr().err


def test_q_samples_restart_when_parameters_are_redrawn(synthetic_demos):
    """Memory blends q_samples across iterations only while θ_f stays the same."""
    trainer = make_trainer(synthetic_demos, resample_every=3, memory=0.5)
    fits = []
    original = trainer.train_discriminator

    def spy(z, restart=False):
        fits.append(restart)
        return original(z, restart)
    trainer.train_discriminator = spy
    trainer.train(iterations=7, progress=False)
    assert fits == [True, False, False, True, False, False, True]


def test_tutorial_runs_top_to_bottom():
    import os
    import runpy
    from pathlib import Path
    os.environ["TUTORIAL_SECONDS"] = "1"
    try:
        runpy.run_path(str(Path(__file__).resolve().parents[1] / "notebooks" / "01_letters_quickstart.py"))
    finally:
        del os.environ["TUTORIAL_SECONDS"]
