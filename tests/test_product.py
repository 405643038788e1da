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


def test_force_control_map_gives_the_acceleration_experts_product():
    """Force control: τ ~ product with A = J M⁻¹, b = J̇ẋ − J M⁻¹ h; the implied accelerations
    ẍ = M⁻¹ (τ − h) follow the acceleration-control product of the same experts."""
    from gamp_drake.policies import control_map
    rng = np.random.default_rng(3)
    J1, J2 = torch.tensor(rng.standard_normal((2, 3))), torch.tensor(rng.standard_normal((3, 3)))
    jdot = torch.tensor(rng.standard_normal(2))
    Mh = rng.standard_normal((3, 3))
    M = torch.tensor(Mh @ Mh.T + 3 * np.eye(3))
    h = torch.tensor(rng.standard_normal(3))
    mus = [torch.tensor(rng.standard_normal(2)), torch.tensor(rng.standard_normal(3))]
    chols = [chol([[0.5, 0.1], [0.1, 0.3]]), chol(np.diag([0.2, 0.4, 0.9]))]
    acc = [GaussianExpert(mus[0], chols[0], *control_map("acceleration", J1, jdot)),
           GaussianExpert(mus[1], chols[1], *control_map("acceleration", J2))]
    force = [GaussianExpert(mus[0], chols[0], *control_map("force", J1, jdot, M, h)),
             GaussianExpert(mus[1], chols[1], *control_map("force", J2, None, M, h))]
    mean_a, La = product_of_experts(acc)
    mean_f, Lf = product_of_experts(force)
    Minv = torch.linalg.inv(M)
    np.testing.assert_allclose((Minv @ (mean_f - h)).numpy(), mean_a.numpy(), atol=1e-10)
    cov_f = torch.cholesky_inverse(Lf)
    np.testing.assert_allclose((Minv @ cov_f @ Minv.T).numpy(), torch.cholesky_inverse(La).numpy(), atol=1e-10)
    # Velocity control is the plain Jacobian; bad input names the field.
    A, b = control_map("velocity", J1)
    assert b is None and torch.equal(A, J1)
    with pytest.raises(ValueError, match="mass_matrix"):
        control_map("force", J1)
    with pytest.raises(ValueError, match="mode"):
        control_map("jerk", J1)


def test_product_of_policies_over_a_fixed_and_an_object_frame():
    """The PoGP's distribution equals the brute-force product of its experts' densities in the
    task spaces, and a single identity-space expert is the expert itself."""
    from gamp_drake.policies import MLPGaussianPolicy, ProductOfPolicies
    torch.manual_seed(0)
    maps = [FixedFrameMap(np.eye(2), np.zeros(2)), ObjectFrameMap(2)]
    policy = ProductOfPolicies.with_mlp_experts(maps, 2, context_dim=6, hidden=(8, 8))
    with torch.no_grad():
        for p in policy.parameters():
            p.normal_(0.0, 0.5)
    context = planar_pose_context(torch.tensor([0.4, -0.3], dtype=torch.float64),
                                  torch.tensor(0.9, dtype=torch.float64))
    xi = torch.tensor([0.1, 0.2, -0.5, 0.3], dtype=torch.float64)
    with torch.no_grad():
        mean, L = policy(xi, context)
        grid = torch.tensor(np.stack(np.meshgrid(np.linspace(-15, 15, 801), np.linspace(-15, 15, 801)), -1).reshape(-1, 2))
        log_density = torch.zeros(len(grid), dtype=torch.float64)
        for (z, J), expert in zip(policy.task_states(xi, context), policy.experts):
            mu, S = expert(z)
            cov = (S @ S.T).numpy()
            log_density += torch.tensor(multivariate_normal(mu.numpy(), cov).logpdf((grid @ J.T).numpy()))
        w = torch.softmax(log_density, 0)
        grid_mean = w @ grid
        np.testing.assert_allclose(mean.numpy(), grid_mean.numpy(), atol=2e-3)
        lp = policy.log_prob(xi, grid[:3], context)
        ref = multivariate_normal(mean.numpy(), torch.cholesky_inverse(L).numpy()).logpdf(grid[:3].numpy())
        np.testing.assert_allclose(lp.numpy(), ref, atol=1e-9)
    single = ProductOfPolicies([IdentityMap(2)], [MLPGaussianPolicy(4, 2, hidden=(8,))], 4)
    with torch.no_grad():
        m1, L1 = single(xi)
        m2, S2 = single.experts[0](xi)
    np.testing.assert_allclose(m1.numpy(), m2.numpy(), atol=1e-12)
    np.testing.assert_allclose(torch.cholesky_inverse(L1).numpy(), (S2 @ S2.T).numpy(), atol=1e-10)
    # Gradients reach both experts through the closed-form product.
    policy.log_prob(xi, torch.tensor([0.1, 0.0]), context).backward()
    assert all(e.head.weight.grad.abs().sum() > 0 for e in policy.experts)
