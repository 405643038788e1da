import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from gamp_drake.policies.product import (GaussianExpert, product_log_prob, product_of_experts,
                                         sample_product)
from gamp_drake.taskspaces.maps import (FixedFrameMap, IdentityMap, ObjectFrameMap,
                                        planar_pose_context)


def chol(cov):
    return torch.linalg.cholesky(torch.as_tensor(cov, dtype=torch.float64))


def experts_2d():
    R = np.array([[np.cos(0.7), -np.sin(0.7)], [np.sin(0.7), np.cos(0.7)]])
    return [GaussianExpert(torch.tensor([0.3, -0.2]), chol([[0.5, 0.1], [0.1, 0.2]]), torch.eye(2, dtype=torch.float64)),
            GaussianExpert(torch.tensor([0.5, 0.4]), chol([[0.05, 0.0], [0.0, 1.0]]), torch.tensor(R.T),
                           torch.tensor([0.1, 0.0]))]


def test_product_matches_brute_force_on_a_grid():
    experts = experts_2d()
    mean, L = product_of_experts(experts)
    grid = np.stack(np.meshgrid(np.linspace(-3, 3, 601), np.linspace(-3, 3, 601)), -1).reshape(-1, 2)
    log_density = np.zeros(len(grid))
    for e in experts:
        y = grid @ e.A.numpy().T + (0 if e.b is None else e.b.numpy())
        cov = (e.chol @ e.chol.T).numpy()
        log_density += multivariate_normal(e.mean.numpy(), cov).logpdf(y)
    w = np.exp(log_density - log_density.max())
    w /= w.sum()
    grid_mean = w @ grid
    grid_cov = (grid - grid_mean).T @ ((grid - grid_mean) * w[:, None])
    np.testing.assert_allclose(mean.numpy(), grid_mean, atol=1e-4)
    np.testing.assert_allclose(torch.cholesky_inverse(L).numpy(), grid_cov, atol=1e-4)


def test_single_identity_expert_is_itself():
    e = GaussianExpert(torch.tensor([1.0, -2.0]), chol([[2.0, 0.3], [0.3, 0.5]]), torch.eye(2, dtype=torch.float64))
    mean, L = product_of_experts([e])
    np.testing.assert_allclose(mean.numpy(), [1.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(torch.cholesky_inverse(L).numpy(), [[2.0, 0.3], [0.3, 0.5]], atol=1e-12)
    u = torch.tensor([0.2, 0.1], dtype=torch.float64)
    assert float(product_log_prob(u, mean, L)) == pytest.approx(
        multivariate_normal([1.0, -2.0], [[2.0, 0.3], [0.3, 0.5]]).logpdf([0.2, 0.1]), abs=1e-12)
    with pytest.raises(ValueError, match="at least one expert"):
        product_of_experts([])


def test_reparametrized_samples_have_the_product_covariance():
    mean, L = product_of_experts(experts_2d())
    noise = torch.randn(200000, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    u = sample_product(mean, L, noise)
    np.testing.assert_allclose(u.mean(0).numpy(), mean.numpy(), atol=5e-3)
    np.testing.assert_allclose(np.cov(u.numpy().T), torch.cholesky_inverse(L).numpy(), atol=5e-3)


def test_task_maps_and_their_jacobians():
    x = torch.tensor([[0.3, -0.1], [1.0, 2.0]], dtype=torch.float64, requires_grad=True)
    context = planar_pose_context(torch.tensor([0.5, 0.2], dtype=torch.float64),
                                  torch.tensor(0.4, dtype=torch.float64)).expand(2, 6)
    R = FixedFrameMap(np.array([[0.0, -1.0], [1.0, 0.0]]), np.array([1.0, 1.0]))
    for task_map, ctx in ((IdentityMap(2), None), (R, None), (ObjectFrameMap(2), context)):
        assert task_map(x, ctx).shape == (2, 2)
        J = task_map.jacobian(x, ctx)
        for i in range(2):
            J_auto = torch.autograd.functional.jacobian(lambda v: task_map(v, None if ctx is None else ctx[i]), x[i])
            np.testing.assert_allclose(J[i].detach().numpy(), J_auto.numpy(), atol=1e-12)
    # The object frame: the object's own position maps to the origin, its x axis to e1.
    obj = ObjectFrameMap(2)
    origin = obj(torch.tensor([0.5, 0.2], dtype=torch.float64), context[0])
    np.testing.assert_allclose(origin.detach().numpy(), [0, 0], atol=1e-12)
    along = obj(torch.tensor([0.5 + np.cos(0.4), 0.2 + np.sin(0.4)], dtype=torch.float64), context[0])
    np.testing.assert_allclose(along.detach().numpy(), [1, 0], atol=1e-12)
    with pytest.raises(ValueError, match="context: expected"):
        obj(x, torch.zeros(3))
