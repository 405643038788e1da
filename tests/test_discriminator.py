"""Gaussian per time step, the generator loss and the metrics."""

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from gamp_drake.discriminators import (TimeGaussian, fused_generator_loss, generator_loss,
                                       log_discriminator, relative_reg)
from gamp_drake.discriminators.loss import generator_loss_and_step_weights
from gamp_drake.gaussian import bhattacharyya
from gamp_drake.metrics import bhattacharyya_distance, mse_of_means


def test_fit_and_log_prob_against_scipy():
    rng = np.random.default_rng(0)
    z = rng.standard_normal((30, 5, 3)) @ np.diag([1.0, 0.1, 3.0])
    q = TimeGaussian.fit(z, reg=1e-3)
    centred = z - z.mean(0)
    np.testing.assert_allclose(q.cov, np.einsum("nti,ntj->tij", centred, centred) / 30 + 1e-3 * np.eye(3),
                               atol=1e-12)
    ref = np.array([[multivariate_normal(q.mean[t], q.cov[t]).logpdf(z[i, t]) for t in range(5)]
                    for i in range(30)])
    np.testing.assert_allclose(q.log_prob_steps(torch.tensor(z)).numpy(), ref, atol=1e-10)
    np.testing.assert_allclose(q.log_prob(torch.tensor(z)).numpy(), ref.sum(1), atol=1e-9)


def test_log_prob_gradient():
    rng = np.random.default_rng(1)
    q = TimeGaussian.fit(rng.standard_normal((4, 10, 5, 3)), reg=1e-2)  # 4 models
    z = torch.tensor(rng.standard_normal((4, 3, 5, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(q.log_prob_steps, (z,))


def test_memory_update_is_moment_matching_of_the_mixture():
    """memory = ½ after fitting on A equals the ML fit on A ∪ B (equal sizes)."""
    rng = np.random.default_rng(2)
    a, b = rng.standard_normal((2, 20, 4, 2)), rng.standard_normal((2, 20, 4, 2)) + 1.0
    q = TimeGaussian.fit(a, reg=0.01).update(b, memory=0.5)
    both = TimeGaussian.fit(np.concatenate([a, b], axis=1), reg=0.01)
    np.testing.assert_allclose(q.mean, both.mean, atol=1e-12)
    np.testing.assert_allclose(q.cov, both.cov, atol=1e-12)
    fresh = TimeGaussian.fit(a, reg=0.01).update(b, memory=0.0)
    np.testing.assert_allclose(fresh.cov, TimeGaussian.fit(b, reg=0.01).cov, atol=1e-12)
    with pytest.raises(ValueError, match="memory: expected 0 ≤ memory < 1"):
        q.update(b, memory=1.0)


def test_shrinkage_blends_with_the_diagonal():
    rng = np.random.default_rng(3)
    z = rng.standard_normal((10, 3, 2))
    plain, shrunk = TimeGaussian.fit(z, reg=0.0), TimeGaussian.fit(z, reg=0.0, shrinkage=0.25)
    np.testing.assert_allclose(np.diagonal(shrunk.cov, axis1=1, axis2=2),
                               np.diagonal(plain.cov, axis1=1, axis2=2))
    np.testing.assert_allclose(shrunk.cov[:, 0, 1], 0.75 * plain.cov[:, 0, 1])


def test_relative_reg_is_a_fraction_of_each_coordinates_variance():
    rng = np.random.default_rng(4)
    z = rng.standard_normal((50, 20, 2)) * np.array([0.01, 10.0])
    reg = relative_reg(z, 0.1)
    np.testing.assert_allclose(reg / np.array([1e-4, 100.0]) / 0.1, 1.0, rtol=0.3)
    # A constant coordinate (a planar letter's height) gets a floor, not zero.
    flat = np.concatenate([z, np.full((50, 20, 1), 0.4)], -1)
    reg = relative_reg(flat, 0.1)
    assert reg[2] == pytest.approx(0.1 * 1e-3 * flat[..., 1].var(axis=0).mean(), rel=1e-12)


def test_fit_errors():
    with pytest.raises(ValueError, match="need at least 2 samples"):
        TimeGaussian.fit(np.zeros((1, 3, 2)))
    z = np.zeros((3, 3, 2))
    z[1, 1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        TimeGaussian.fit(z, reg=1.0)


def test_generator_loss_identities():
    a = torch.tensor([[-1.0, 2.0, 0.5]])
    # Equal densities: D = ½ everywhere, −log D = log 2.
    assert float(generator_loss(a, a, "sum")) == pytest.approx(np.log(2))
    # log D = log q_data − log(q_data + q_samples).
    ld = log_discriminator(torch.tensor(0.0), torch.tensor(np.log(3.0)))
    assert float(ld) == pytest.approx(np.log(0.25))
    with pytest.raises(ValueError, match="time_reduction"):
        generator_loss(a, a, "max")


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_closed_form_weights_match_autograd(reduction):
    rng = np.random.default_rng(5)
    a = torch.tensor(rng.normal(size=(7, 2, 3)) * 3, requires_grad=True)
    b = torch.tensor(rng.normal(size=(7, 2, 3)) * 3, requires_grad=True)
    loss = generator_loss(a, b, reduction, time_axis=0)
    ga, gb = torch.autograd.grad(loss, [a, b])
    value, wa, wb = generator_loss_and_step_weights(a.detach().numpy(), b.detach().numpy(), reduction)
    assert value == pytest.approx(float(loss.detach()), rel=1e-12)
    np.testing.assert_allclose(wa, ga.numpy(), atol=1e-14)
    np.testing.assert_allclose(wb, gb.numpy(), atol=1e-14)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_fused_loss_equals_composition(reduction):
    rng = np.random.default_rng(6)
    q_data = TimeGaussian.fit(rng.standard_normal((9, 8, 3)), reg=0.1)
    q_samples = TimeGaussian.fit(rng.standard_normal((2, 6, 8, 3)) * 1.5, reg=0.1)
    z = rng.standard_normal((2, 4, 8, 3))  # (G, M, T, D)
    z1 = torch.tensor(z, requires_grad=True)
    ref = generator_loss(q_data.log_prob_steps(z1), q_samples.log_prob_steps(z1), reduction)
    ref.backward()
    z2 = torch.tensor(z.transpose(2, 3, 0, 1).copy(), requires_grad=True)  # (T, D, G, M)
    fused = fused_generator_loss(z2, q_data, q_samples, reduction)
    fused.backward()
    assert float(fused.detach()) == pytest.approx(float(ref.detach()), rel=1e-12)
    np.testing.assert_allclose(z2.grad.numpy().transpose(2, 3, 0, 1), z1.grad.numpy(), atol=1e-12)


def test_bhattacharyya_closed_forms():
    # Identical Gaussians: 0.
    cov = np.array([[2.0, 0.3], [0.3, 1.0]])
    assert bhattacharyya([1, 2], cov, [1, 2], cov) == pytest.approx(0.0, abs=1e-14)
    # 1-D: (μ1 − μ2)² / (4 (σ1² + σ2²)) + ½ ln((σ1² + σ2²) / (2 σ1 σ2)).
    m1, m2, s1, s2 = 0.3, -0.5, 0.7, 1.9
    expected = (m1 - m2) ** 2 / (4 * (s1 ** 2 + s2 ** 2)) + 0.5 * np.log((s1 ** 2 + s2 ** 2) / (2 * s1 * s2))
    assert bhattacharyya([m1], [[s1 ** 2]], [m2], [[s2 ** 2]]) == pytest.approx(expected, rel=1e-12)
    # Symmetric.
    c2 = np.array([[1.0, -0.2], [-0.2, 0.5]])
    assert bhattacharyya([0, 1], cov, [1, 0], c2) == pytest.approx(bhattacharyya([1, 0], c2, [0, 1], cov))


def test_metric_conventions():
    rng = np.random.default_rng(7)
    x = rng.standard_normal((15, 20, 4))
    assert bhattacharyya_distance(x, x) == pytest.approx(0.0, abs=1e-12)
    assert bhattacharyya_distance(x, x + 1.0) > 0.1
    shifted = x + np.array([0.1, 0.0, 0.0, -0.3])
    assert mse_of_means(x, shifted) == pytest.approx((0.1 ** 2 + 0.3 ** 2) / 4)
    with pytest.raises(ValueError, match="samples: expected"):
        mse_of_means(x, x[:, :10])


def test_a_temperature_between_the_sum_and_the_mean():
    """time_reduction τ (steps): log q(τ) = Σ_t log N / τ; τ = T is "mean", τ = 1 is "sum", in
    the autograd loss and in the fused kernel's closed form alike."""
    import torch
    from gamp_drake.discriminators.loss import generator_loss, generator_loss_and_step_weights
    from gamp_drake.training import Algorithm1Config
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(40, 6)) * 3, rng.normal(size=(40, 6)) * 3  # (T, n)
    ta, tb = torch.as_tensor(a), torch.as_tensor(b)
    for name, tau in (("mean", 40.0), ("sum", 1.0)):
        assert float(generator_loss(ta, tb, name, time_axis=0)) == pytest.approx(float(generator_loss(ta, tb, tau, 0)))
        assert generator_loss_and_step_weights(a, b, name)[0] == pytest.approx(generator_loss_and_step_weights(a, b, tau)[0])
    losses = [float(generator_loss(ta, tb, tau, 0)) for tau in (1.0, 5.0, 40.0)]
    assert losses[0] != losses[1] != losses[2]
    for bad in ("median", 0.0, -3.0, float("nan"), True):
        with pytest.raises(ValueError, match="time_reduction"):
            Algorithm1Config(time_reduction=bad)
