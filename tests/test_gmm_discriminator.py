import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from gamp_drake.discriminators.gmm import BatchedGMM, kmeans
from gamp_drake.dynamics import native

ROUTINE_SETS = native.Routines.available()


def clusters(seed=0, n=300):
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    return np.concatenate([c + 0.4 * rng.standard_normal((n, 2)) for c in centres]), centres


def test_em_recovers_clusters_and_is_monotone():
    x, centres = clusters()
    gmm = BatchedGMM.fit(x, 3, iterations=0, generator=torch.Generator().manual_seed(1))
    lls = [float(gmm.em_step(x)[0]) for _ in range(15)]
    assert np.all(np.diff(lls) > -1e-10)
    order = np.argsort(gmm.means[0, :, 0] + 10 * gmm.means[0, :, 1])
    np.testing.assert_allclose(gmm.means[0, order], centres, atol=0.1)
    np.testing.assert_allclose(np.exp(gmm.log_weights[0]), 1 / 3, atol=0.02)
    np.testing.assert_allclose(gmm.covs[0, order], np.tile(0.16 * np.eye(2), (3, 1, 1)), atol=0.03)


def test_log_prob_against_scipy_and_gradient():
    x, _ = clusters(1, 50)
    gmm = BatchedGMM.fit(x, 3, iterations=5, generator=torch.Generator().manual_seed(0))
    w = np.exp(gmm.log_weights[0])
    ref = np.log(sum(w[k] * multivariate_normal(gmm.means[0, k], gmm.covs[0, k]).pdf(x) for k in range(3)))
    np.testing.assert_allclose(gmm.log_prob(torch.tensor(x)).numpy(), ref, atol=1e-10)
    xt = torch.tensor(x[:6], requires_grad=True)
    assert torch.autograd.gradcheck(gmm.log_prob, (xt,))


def test_overflowing_or_nan_points_give_non_finite_densities_not_an_error():
    """The trainers reject a step on a non-finite loss or a degenerate fit: an overflowing
    quadratic form or a NaN state must come out non-finite in the log-density (not a
    ZeroDivisionError, not a finite value), and the E-step must fail as a degenerate fit."""
    x, _ = clusters(1, 50)
    gmm = BatchedGMM.fit(x, 3, iterations=5, generator=torch.Generator().manual_seed(0))
    y = torch.tensor([[1e200, 1e200], [0.0, 0.0], [float("nan"), 0.0]], requires_grad=True)
    out = gmm.log_prob(y)
    values = out.detach().numpy()
    assert not np.isfinite(values[0]) and np.isfinite(values[1]) and np.isnan(values[2])
    out.sum().backward()
    assert not torch.isfinite(y.grad[[0, 2]]).all() and torch.isfinite(y.grad[1]).all()
    with pytest.raises(np.linalg.LinAlgError):  # what the trainers catch to reject the step
        gmm.em_step(np.r_[x, [[1e200, 1e200]]])


def test_batched_models_are_independent():
    a, _ = clusters(2, 100)
    b = a[::-1] * 2.0 + 1.0
    joint = BatchedGMM.fit(np.stack([a, b]), 3, iterations=10, generator=torch.Generator().manual_seed(3))
    alone = BatchedGMM.fit(b, 3, iterations=10, generator=torch.Generator().manual_seed(3))
    # Same data, same number of steps: the second batch's likelihood matches fitting it alone.
    assert float(joint.em_step(np.stack([a, b]))[1]) == pytest.approx(float(alone.em_step(b)[0]), abs=0.05)


def test_stochastic_update_blends_sufficient_statistics():
    x, _ = clusters(3)
    g = torch.Generator().manual_seed(0)
    base = BatchedGMM.fit(x, 3, iterations=5, generator=g)
    plain = BatchedGMM(base.log_weights, base.means, base.covs, reg=1e-6)
    plain.em_step(x)
    fresh = BatchedGMM(base.log_weights, base.means, base.covs, reg=1e-6).stochastic_update(x, memory=0.0)
    np.testing.assert_allclose(fresh.means, plain.means, atol=1e-12)
    shifted = x + np.array([1.0, 0.0])
    blended = BatchedGMM(base.log_weights, base.means, base.covs, reg=1e-6)
    blended.stochastic_update(x, memory=0.0).stochastic_update(shifted, memory=0.5)
    # With memory ½ the overall mean moves half way towards the shifted samples.
    mean = (np.exp(blended.log_weights[0])[:, None] * blended.means[0]).sum(0)
    assert mean[0] == pytest.approx(x[:, 0].mean() + 0.5, abs=0.05)
    with pytest.raises(ValueError, match="memory"):
        blended.stochastic_update(x, memory=1.0)


def test_kmeans_and_reinitialization():
    x, centres = clusters(4)
    c, onehot = kmeans(torch.tensor(x)[None], 3, generator=torch.Generator().manual_seed(0))
    order = np.argsort(c[0, :, 0].numpy() + 10 * c[0, :, 1].numpy())
    np.testing.assert_allclose(c[0, order].numpy(), centres, atol=0.1)
    assert onehot.sum() == len(x)
    # Lloyd's fixed point: every point at its nearest centre, every centre its points' mean.
    from scipy.spatial.distance import cdist
    assign = onehot[0].numpy().argmax(1)
    np.testing.assert_array_equal(assign, cdist(x, c[0].numpy()).argmin(1))
    np.testing.assert_allclose(c[0].numpy(), np.stack([x[assign == j].mean(0) for j in range(3)]), atol=1e-12)
    # k-means++ never seeds on a point that is already a centre (its weight is zero): with as
    # many components as distinct points, the centres are the points; identical points seed too.
    points = np.random.default_rng(5).standard_normal((1, 6, 3))
    seeded, _ = kmeans(points, 6, iterations=0, generator=torch.Generator().manual_seed(2))
    assert sorted(map(tuple, seeded[0].numpy())) == sorted(map(tuple, points[0]))
    same, same_onehot = kmeans(np.ones((2, 10, 2)), 3, generator=torch.Generator().manual_seed(0))
    assert np.array_equal(same.numpy(), np.ones((2, 3, 2))) and float(same_onehot.sum()) == 20
    collapsed = BatchedGMM(np.log(np.full((1, 3), 1 / 3)), np.zeros((1, 3, 2)),
                           np.tile(np.eye(2), (1, 3, 1, 1)))
    collapsed.reinitialize(x, generator=torch.Generator().manual_seed(0))
    assert np.ptp(collapsed.means[0, :, 0]) > 3.0


def test_compiled_log_density_matches_the_torch_graph_with_its_gradient():
    import torch
    from gamp_drake.discriminators.gmm import BatchedGMM
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 300, 4, generator=g, dtype=torch.float64)
    model = BatchedGMM.fit(x, 7, iterations=5, reg=1e-3, generator=g)
    y = (2 * torch.randn(2, 50, 4, generator=g, dtype=torch.float64)).requires_grad_()
    compiled, reference = model.log_prob(y), model.log_prob(y, compiled=False)
    np.testing.assert_allclose(compiled.detach().numpy(), reference.detach().numpy(), rtol=0, atol=1e-10)
    w = torch.randn(compiled.shape, generator=g, dtype=torch.float64)
    (ga,), (gb,) = (torch.autograd.grad((v * w).sum(), y) for v in (compiled, reference))
    assert float((ga - gb).abs().max()) <= 1e-8 * float(gb.abs().max())


@pytest.mark.parametrize("routines", ROUTINE_SETS.values(), ids=ROUTINE_SETS.keys())
def test_sufficient_statistics_and_densities_match_scipy_in_four_dimensions(monkeypatch, routines):
    """The E-step's densities and the statistics are products over the points' monomials (one
    gemm each), the log-density's gradient one product over the components: against scipy's
    densities, numpy's weighted sums and the torch graph's gradient, under every BLAS that loads."""
    monkeypatch.setattr(native, "ROUTINES", routines)
    rng = np.random.default_rng(4)
    x = rng.standard_normal((400, 4)) @ np.diag([1.0, 0.5, 2.0, 0.1]) + np.array([0.0, 1.0, -2.0, 5.0])
    gmm = BatchedGMM.fit(x, 5, iterations=3, generator=torch.Generator().manual_seed(0))
    w = np.exp(gmm.log_weights[0])
    joint = np.stack([w[k] * multivariate_normal(gmm.means[0, k], gmm.covs[0, k]).pdf(x) for k in range(5)], 1)
    np.testing.assert_allclose(gmm.log_prob(torch.tensor(x)).numpy(), np.log(joint.sum(1)), rtol=0, atol=1e-10)
    resp = joint / joint.sum(1, keepdims=True) / len(x)
    (s0, s1, s2), ll = gmm.statistics(x)
    np.testing.assert_allclose(s0[0], resp.sum(0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(s1[0], resp.T @ x, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(s2[0], np.einsum("nk,ni,nj->kij", resp, x, x), rtol=1e-11, atol=1e-13)
    assert float(ll[0]) == pytest.approx(float(np.log(joint.sum(1)).mean()), abs=1e-10)
    compiled, graph = (torch.tensor(x[:60], requires_grad=True) for _ in range(2))
    gmm.log_prob(compiled).sum().backward()
    gmm.log_prob(graph, compiled=False).sum().backward()
    np.testing.assert_allclose(compiled.grad.numpy(), graph.grad.numpy(), rtol=1e-9, atol=1e-11)


def m_step_reference(stats, reg):
    """Weights, means and covariances from (Σr, Σr x, Σr x xᵀ) per point, in numpy."""
    s0, s1, s2 = stats
    means = s1 / s0[..., None]
    covs = s2 / s0[..., None, None] - means[..., :, None] * means[..., None, :] + np.diag(reg)
    return np.log(s0 / s0.sum(-1, keepdims=True)), means, covs


@pytest.mark.parametrize("routines", ROUTINE_SETS.values(), ids=ROUTINE_SETS.keys())
def test_compiled_em_steps_match_statistics_blended_and_maximized_in_numpy(monkeypatch, routines):
    """Each mixture's EM steps run in one compiled call (E-step, blend with the kept statistics,
    M-step, precisions): against the statistics of each step blended and maximized in numpy, for
    two batched 4-D mixtures, plain EM and stochastic EM with memory, under every BLAS that loads."""
    monkeypatch.setattr(native, "ROUTINES", routines)
    rng = np.random.default_rng(5)
    reg = np.array([1e-3, 2e-3, 1e-3, 5e-3])
    points = [rng.standard_normal((2, 300, 4)) * np.array([1.0, 0.5, 2.0, 0.3]) + shift for shift in (0.0, 0.4, -0.2)]
    model = BatchedGMM.fit(points[0], 4, iterations=2, reg=reg, generator=torch.Generator().manual_seed(0))
    reference = BatchedGMM(model.log_weights, model.means, model.covs, reg=reg)
    model.em_step(points[0])
    reference = BatchedGMM(*m_step_reference(reference.statistics(points[0])[0], reg), reg=reg)
    np.testing.assert_allclose(model.means, reference.means, rtol=1e-12, atol=1e-12)
    kept = None
    model.stochastic_update(points[1], memory=0.3).stochastic_update(points[2], memory=0.3, iterations=3)
    for x in [points[1]] + 3 * [points[2]]:
        stats, _ = reference.statistics(x)
        kept = stats if kept is None else tuple(0.3 * old + 0.7 * new for old, new in zip(kept, stats))
        reference = BatchedGMM(*m_step_reference(kept, reg), reg=reg)
    for got, expected in ((model.log_weights, reference.log_weights), (model.means, reference.means),
                          (model.covs, reference.covs)):
        np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(model.log_prob(torch.tensor(points[2])).numpy(),
                               reference.log_prob(torch.tensor(points[2])).numpy(), rtol=0, atol=1e-9)
    # A step whose covariance degenerates raises and leaves the model as it was.
    before = [a.copy() for a in (model.log_weights, model.means, model.covs, model._stats[0])]
    with pytest.raises(np.linalg.LinAlgError):
        model.stochastic_update(np.concatenate([points[2], np.full((2, 1, 4), 1e200)], 1), memory=0.3)
    for a, b in zip(before, (model.log_weights, model.means, model.covs, model._stats[0])):
        assert np.array_equal(a, b)
