import numpy as np
import pytest
import torch
from scipy.linalg import expm
from scipy.stats import multivariate_normal

from gamp_drake.policies import MLPGaussianPolicy


def random_policy(covariance, context_dim=0):
    torch.manual_seed(0)
    policy = MLPGaussianPolicy(6, 3, context_dim=context_dim, covariance=covariance)
    with torch.no_grad():
        for p in policy.parameters():
            p.normal_(0.0, 0.3)
    return policy


@pytest.mark.parametrize("covariance", ["expm", "cholesky"])
def test_snapshot_matches_torch(covariance):
    policy = random_policy(covariance, context_dim=2)
    rng0 = np.random.default_rng(5)
    policy.set_normalization(rng0.normal(1.0, 3.0, (50, 8)), rng0.normal(0.0, 7.0, (50, 3)))
    assert 1.5 < float(policy.input_scale.min()) and float(policy.output_scale.max()) < 12
    snap = policy.snapshot()
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, c, e = rng.standard_normal(6), rng.standard_normal(2), rng.standard_normal(3)
        with torch.no_grad():
            ref = policy.sample(torch.tensor(x), torch.tensor(e), torch.tensor(c)).numpy()
        np.testing.assert_allclose(snap(0.0, x, e, c), ref, atol=1e-6)


def test_expm_covariance_and_log_prob():
    policy = random_policy("expm")
    x = torch.tensor(np.random.default_rng(1).standard_normal(6))
    out = policy.head(policy.body(x)).detach().numpy()
    A = np.zeros((3, 3))
    A[np.tril_indices(3)] = out[3:]
    A = A + A.T - np.diag(np.diag(A))
    with torch.no_grad():
        mean, S = policy(x)
        u = np.array([0.1, -0.2, 0.3])
        lp = float(policy.log_prob(x, torch.tensor(u)))
    np.testing.assert_allclose((S @ S.T).numpy(), expm(A), atol=1e-12)
    assert lp == pytest.approx(multivariate_normal(mean.numpy(), expm(A)).logpdf(u), abs=1e-10)


def test_initial_std_and_validation():
    policy = MLPGaussianPolicy(4, 2, init_log_std=np.log(0.5))
    with torch.no_grad():
        _, S = policy(torch.zeros(4))
    np.testing.assert_allclose(torch.diagonal(S).numpy(), 0.5, rtol=0.05)
    with pytest.raises(ValueError, match="covariance"):
        MLPGaussianPolicy(4, 2, covariance="diag")


@pytest.mark.parametrize("covariance", ["expm", "cholesky"])
def test_large_control_dimension_scatter_matches_the_small_path(covariance):
    """d_u > 4 fills the covariance factor by indexing; it must equal the 0/1-matrix product."""
    policy = MLPGaussianPolicy(12, 6, hidden=(16,), covariance=covariance)
    entries = torch.randn(3, 21, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    for symmetric, scatter in ((True, policy._symmetric_scatter), (False, policy._lower_scatter)):
        np.testing.assert_allclose(policy._scatter(entries, scatter, symmetric).numpy(),
                                   (entries @ scatter).numpy(), atol=0)


def test_normalization_scales_mean_and_covariance():
    """Inputs are standardized: (x − mean) / scale reaches the network; output scale s gives
    mean s·μ and covariance diag(s) Σ diag(s)."""
    torch.manual_seed(1)
    policy = MLPGaussianPolicy(4, 2, hidden=(8,), covariance="cholesky")
    with torch.no_grad():
        for p in policy.parameters():
            p.normal_(0.0, 0.5)
    x = torch.tensor([0.3, -0.2, 1.0, 0.5], dtype=torch.float64)
    mean_in, scale_in = torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([2.0, 2.0, 0.5, 0.5])
    with torch.no_grad():
        m0, S0 = policy((x - mean_in) / scale_in)
        policy.input_mean.copy_(mean_in)
        policy.input_scale.copy_(scale_in)
        policy.output_scale.copy_(torch.tensor([3.0, 0.1], dtype=torch.float64))
        m1, S1 = policy(x)
    s = np.array([3.0, 0.1])
    np.testing.assert_allclose(m1.numpy(), s * m0.numpy(), rtol=1e-12)
    np.testing.assert_allclose((S1 @ S1.T).numpy(), np.outer(s, s) * (S0 @ S0.T).numpy(), rtol=1e-12)


def test_closed_form_2x2_expm_and_precision_factor():
    """The 2 × 2 closed forms equal scipy's expm (also at repeated eigenvalues, where the
    initialization starts), have finite gradients there, and R = expm(−A/2) D⁻¹ squares to Σ⁻¹."""
    from gamp_drake.policies.mlp import _expm_cholesky_2x2, _symmetric_expm_2x2
    rng = np.random.default_rng(4)
    for a, b, c in [rng.normal(0, 2, 3) for _ in range(5)] + [(0.3, 0.0, 0.3), (-2.0, 1e-9, -2.0)]:
        ref = expm(np.array([[a, b], [b, c]]))
        s11, s12, s22 = (float(v) for v in _symmetric_expm_2x2(*(torch.tensor(float(v), dtype=torch.float64) for v in (a, b, c))))
        np.testing.assert_allclose([s11, s12, s22], [ref[0, 0], ref[0, 1], ref[1, 1]], rtol=1e-12, atol=1e-15)
        L = _expm_cholesky_2x2(*(torch.tensor(float(v), dtype=torch.float64) for v in (a, b, c))).numpy()
        np.testing.assert_allclose(L @ L.T, ref, rtol=1e-12, atol=1e-15)
    abc = torch.tensor([0.3, 0.0, 0.3], dtype=torch.float64, requires_grad=True)
    _expm_cholesky_2x2(*abc).sum().backward()
    assert torch.isfinite(abc.grad).all()
    torch.autograd.gradcheck(lambda v: _expm_cholesky_2x2(v[0], v[1], v[2]),
                             (torch.tensor([0.2, -0.4, 0.9], dtype=torch.float64, requires_grad=True),))
    policy = random_policy("expm")
    policy2 = MLPGaussianPolicy(6, 2, covariance="expm")
    policy2.output_scale.copy_(torch.tensor([2.0, 0.5], dtype=torch.float64))
    x = torch.tensor(rng.standard_normal((3, 6)))
    for p in (policy, policy2):
        with torch.no_grad():
            mean, S = p(x)
            mean2, R = p.precision_factor(x)
        np.testing.assert_allclose(mean2.numpy(), mean.numpy())
        np.testing.assert_allclose((R.transpose(-1, -2) @ R @ S @ S.transpose(-1, -2)).numpy(),
                                   np.broadcast_to(np.eye(p.control_dim), S.shape), atol=1e-9)
