"""The learned classifier D_φ that multiplies D_q (eq. 8): it learns to tell data from samples,
its term reaches the policy through the rollouts, and both trainers run the paper's schedule."""

import numpy as np
import pytest
import torch

import gamp_drake as gd
from gamp_drake.discriminators import NeuralDiscriminator, NeuralDiscriminatorConfig


def test_the_classifier_learns_what_per_step_gaussians_cannot_see():
    """Data: random walks with smooth steps; samples: the same per-step marginals with the
    steps shuffled in time (independent across steps). D_q's factorized Gaussians cannot tell
    them apart; a temporal convolution can."""
    rng = np.random.default_rng(0)
    T = 64
    smooth = np.cumsum(rng.normal(size=(400, T, 1)), 1) / np.sqrt(np.arange(1, T + 1))[None, :, None]
    shuffled = smooth[rng.integers(0, 400, (400, T)), np.arange(T)[None, :]]  # same marginals per step
    np.testing.assert_allclose(smooth.std((0, 2)), shuffled.std((0, 2)), rtol=0.2)
    d = NeuralDiscriminator(smooth, parameter_dim=0, config=NeuralDiscriminatorConfig(
        use_parameters=False, steps_per_iteration=1, learning_rate=3e-3))
    for i in range(300):
        pick = rng.integers(0, 400, 64)
        d.train_step(smooth[pick], shuffled[pick])
    with torch.no_grad():
        p_data = torch.exp(d.log_d(torch.as_tensor(smooth[:200]))).numpy()
        p_samples = torch.exp(d.log_d(torch.as_tensor(shuffled[:200]))).numpy()
    assert (p_data > 0.5).mean() > 0.9 and (p_samples < 0.5).mean() > 0.9


def test_its_term_reaches_the_rollouts():
    d = NeuralDiscriminator(np.random.default_rng(0).normal(size=(5, 20, 3)), parameter_dim=2)
    z = torch.randn(7, 20, 3, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(d.log_d(z, torch.rand(7, 2)).sum(), z)
    assert grad.shape == z.shape and float(grad.abs().sum()) > 0


def test_bad_settings():
    for kwargs in ({"channels": 0}, {"start_fraction": 1.0}, {"learning_rate": -1.0}, {"kernel": 2.5}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            NeuralDiscriminatorConfig(**kwargs)


def test_fit_runs_the_paper_schedule_and_saves(letter_g, tmp_path):
    model = gd.fit(letter_g, iterations=40, seed=0, neural_discriminator=True, progress=False,
                   neural={"start_fraction": 0.5})
    assert model.history["iterations"] == 40 and model.history["neural_from_iteration"] == 20
    assert len(model.history["classifier_loss"]) == 20 and np.isfinite(model.history["loss"]).all()
    plain = gd.fit(letter_g, iterations=40, seed=0, progress=False)
    assert plain.history["loss"][:20] == model.history["loss"][:20]  # D_q alone until then
    assert plain.history["loss"][20:] != model.history["loss"][20:]
    model.save(tmp_path / "m.gamp")
    np.testing.assert_array_equal(gd.load(tmp_path / "m.gamp").sample(3, seed=1)[0], model.sample(3, seed=1)[0])


def test_the_chunked_trainer_takes_it_too(data_dir):
    from gamp_drake.data import build_moving_object_dataset, load_letters
    from gamp_drake.experiments.moving_object import discriminator_maps
    from gamp_drake.policies import ProductOfPolicies
    from gamp_drake.training import ChunkedAdversarialTrainer, ChunkedConfig
    letters = load_letters(data_dir, "S,J")
    train = build_moving_object_dataset(letters["S"], letters["J"], seed=0)[0].velocity_control()
    policy = ProductOfPolicies.with_mlp_experts(discriminator_maps(), 2, context_dim=6, hidden=(8,),
                                                control="velocity").normalize_to_demonstrations(train)
    trainer = ChunkedAdversarialTrainer(policy, gd.SimpleIntegrator(2, train.dt), train, discriminator_maps(),
                                        ChunkedConfig(n_chunks=8, chunk_length=16, n_components=3))
    lr = trainer.optimizer.param_groups[0]["lr"]
    trainer.train_with_learned_discriminator(iterations=6, progress=False)
    assert trainer.history["neural_from_iteration"] == 4 and len(trainer.neural.history) == 2
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(0.3 * lr)
    assert np.isfinite(trainer.history["loss"]).all()
