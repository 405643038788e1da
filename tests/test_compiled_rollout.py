"""The compiled rollout of time-independent policies (MLP Gaussian policies, products of MLP
experts over affine task spaces) against the per-step torch graph it replaces: the same states
and commands (1e-10) and the same gradients (1e-8, relative) for every policy kind, covariance
and map, with and without context, under both control modes and both integrators."""

import numpy as np
import pytest
import torch

from gamp_drake.dynamics import DoubleIntegrator, SimpleIntegrator, compiled_rollout_supports, rollout_compiled
from gamp_drake.dynamics.rollout import rollout_policy
from gamp_drake.policies import MLPGaussianPolicy, ProductOfPolicies
from gamp_drake.taskspaces import FixedFrameMap, IdentityMap, ObjectFrameMap

T, N = 7, 5


def pose_contexts(rng, n, d=2):
    """Object poses [p, row-major R] (rotations about z in 3-D)."""
    angle = rng.uniform(-np.pi, np.pi, n)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((n, d, d))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
    if d == 3:
        R[:, 2, 2] = 1.0
    return np.concatenate([rng.normal(size=(n, d)), R.reshape(n, d * d)], 1)


def perturbed(policy, seed):
    """Weights away from their initialization (the head starts near zero) and a normalization."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.4 * torch.randn(p.shape, generator=g, dtype=p.dtype))
        experts = policy.experts if isinstance(policy, ProductOfPolicies) else [policy]
        for e in experts:
            e.input_mean.copy_(0.1 * torch.randn(e.input_mean.shape, generator=g, dtype=torch.float64))
            e.input_scale.copy_(0.5 + torch.rand(e.input_scale.shape, generator=g, dtype=torch.float64))
            e.output_scale.copy_(0.5 + torch.rand(e.output_scale.shape, generator=g, dtype=torch.float64))
    return policy


def cases():
    rng = np.random.default_rng(0)
    ctx2, ctx3 = pose_contexts(rng, N), pose_contexts(rng, N, 3)
    fixed = FixedFrameMap(np.array([[0.6, -0.8], [0.8, 0.6]]), np.array([0.3, -0.2]))
    yield "mlp expm, context", MLPGaussianPolicy(4, 2, context_dim=6, hidden=(9, 7)), DoubleIntegrator(2, 0.05), ctx2
    yield "mlp cholesky", MLPGaussianPolicy(4, 2, hidden=(8,), covariance="cholesky"), DoubleIntegrator(2, 0.05), None
    yield "mlp expm 3-D, 3 layers", MLPGaussianPolicy(6, 3, hidden=(6, 5, 4)), DoubleIntegrator(3, 0.05, mass=2.0), None
    yield "mlp 4-D cholesky", MLPGaussianPolicy(8, 4, hidden=(7,), covariance="cholesky"), DoubleIntegrator(4, 0.05), None
    yield "mlp velocity control", MLPGaussianPolicy(2, 2, hidden=(8, 8)), SimpleIntegrator(2, 0.05), None
    yield "mlp without a hidden layer", MLPGaussianPolicy(4, 2, hidden=()), DoubleIntegrator(2, 0.05), None
    yield "mlp 1-D", MLPGaussianPolicy(2, 1, hidden=(5,)), DoubleIntegrator(1, 0.05), None
    yield "mlp expm 5-D (Jacobi sweeps)", MLPGaussianPolicy(10, 5, hidden=(6,)), DoubleIntegrator(5, 0.05), None
    yield ("product 1-D, cholesky", ProductOfPolicies.with_mlp_experts([IdentityMap(1), IdentityMap(1)], 1, hidden=(5,),
                                                                       covariance="cholesky"),
           DoubleIntegrator(1, 0.05), None)
    yield ("product 3-D cholesky, force control", ProductOfPolicies.with_mlp_experts(
        [IdentityMap(3), ObjectFrameMap(3)], 3, context_dim=12, hidden=(6,), covariance="cholesky", control="force",
        mass=1.5), DoubleIntegrator(3, 0.05, mass=1.5), ctx3)
    yield ("product 4-D expm, velocity control", ProductOfPolicies.with_mlp_experts(
        [IdentityMap(4), IdentityMap(4)], 4, hidden=(6,), control="velocity"), SimpleIntegrator(4, 0.05), None)
    yield ("product expm, object frame", ProductOfPolicies.with_mlp_experts([fixed, ObjectFrameMap(2)], 2, context_dim=6,
                                                                           hidden=(9, 7)), DoubleIntegrator(2, 0.05), ctx2)
    yield ("product cholesky, force control", ProductOfPolicies.with_mlp_experts(
        [IdentityMap(2), ObjectFrameMap(2)], 2, context_dim=6, hidden=(8,), covariance="cholesky", control="force",
        mass=2.5), DoubleIntegrator(2, 0.05, mass=2.5), ctx2)
    yield ("product 3-D, one context for all", ProductOfPolicies.with_mlp_experts(
        [IdentityMap(3), ObjectFrameMap(3)], 3, context_dim=12, hidden=(6, 6)), DoubleIntegrator(3, 0.05), ctx3[0])
    yield ("product velocity control", ProductOfPolicies.with_mlp_experts(
        [fixed, ObjectFrameMap(2)], 2, context_dim=6, hidden=(9, 7), control="velocity"), SimpleIntegrator(2, 0.05), ctx2)
    yield ("product velocity control, cholesky", ProductOfPolicies.with_mlp_experts(
        [IdentityMap(2), ObjectFrameMap(2)], 2, context_dim=6, hidden=(6,), covariance="cholesky", control="velocity"),
        SimpleIntegrator(2, 0.05), ctx2)
    yield ("product without context", ProductOfPolicies.with_mlp_experts([IdentityMap(2), fixed], 2, hidden=(5, 5)),
           DoubleIntegrator(2, 0.05), None)
    # Experts of three architectures in one product (their layers packed in one flat array), one linear.
    mixed = [MLPGaussianPolicy(4, 2, hidden=(6, 5)), MLPGaussianPolicy(4, 2, hidden=(7,), covariance="cholesky"),
             MLPGaussianPolicy(4, 2, hidden=(6, 5)), MLPGaussianPolicy(4, 2, hidden=())]
    yield ("product of experts of three shapes", ProductOfPolicies([IdentityMap(2), ObjectFrameMap(2), fixed,
                                                                    IdentityMap(2)], mixed, 4, context_dim=6),
           DoubleIntegrator(2, 0.05), ctx2)


@pytest.mark.parametrize("name, policy, dynamics, context", list(cases()), ids=[c[0] for c in cases()])
def test_compiled_rollout_matches_the_torch_graph(name, policy, dynamics, context):
    perturbed(policy, 1)
    assert compiled_rollout_supports(policy, dynamics)
    g = torch.Generator().manual_seed(2)
    n, du = dynamics.state_dim, dynamics.control_dim
    xi0 = torch.randn((N, n), generator=g, dtype=torch.float64)
    eps = torch.randn((T, N, du), generator=g, dtype=torch.float64)
    eta = torch.randn((T, N, du), generator=g, dtype=torch.float64)
    sigma = torch.linspace(0.0, 0.7, N, dtype=torch.float64)
    ctx = None if context is None else torch.as_tensor(context)
    X_ref, U_ref = rollout_policy(lambda t, x, e: policy.sample(x, e, ctx), dynamics, xi0, eps, sigma, eta)
    X, U = rollout_compiled(policy, dynamics, xi0, eps, sigma, eta, context)
    np.testing.assert_allclose(X.detach().numpy(), X_ref.detach().numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(U.detach().numpy(), U_ref.detach().numpy(), rtol=0, atol=1e-10)
    assert float(U_ref.detach().std()) > 0.1  # the policy does something
    gX = torch.randn(X.shape, generator=g, dtype=torch.float64)
    gU = torch.randn(U.shape, generator=g, dtype=torch.float64)
    params = list(policy.parameters())
    reference = torch.autograd.grad((X_ref * gX).sum() + (U_ref * gU).sum(), params)
    compiled = torch.autograd.grad((X * gX).sum() + (U * gU).sum(), params)
    for a, b in zip(reference, compiled):
        scale = float(a.abs().max()) + 1e-12
        assert float((a - b).abs().max()) <= 1e-8 * scale
    assert all(float(a.abs().max()) > 0 for a in reference)


def test_gradient_check_against_finite_differences():
    """Independent of the torch path: central differences of the loss in a few weights."""
    policy = perturbed(ProductOfPolicies.with_mlp_experts([IdentityMap(2), ObjectFrameMap(2)], 2, context_dim=6,
                                                          hidden=(6,)), 3)
    dynamics = DoubleIntegrator(2, 0.05)
    rng = np.random.default_rng(4)
    ctx = pose_contexts(rng, N)
    xi0, eps, eta = rng.normal(size=(N, 4)), rng.normal(size=(T, N, 2)), rng.normal(size=(T, N, 2))
    sigma = np.full(N, 0.3)
    weights = rng.normal(size=(T, N, 4))

    def loss():
        X, U = rollout_compiled(policy, dynamics, xi0, eps, sigma, eta, ctx)
        return (X * torch.from_numpy(weights)).sum() + (U ** 2).sum()
    value = loss()
    grads = torch.autograd.grad(value, list(policy.parameters()))
    for param, grad in zip(list(policy.parameters())[:3], grads[:3]):
        flat = param.data.view(-1)
        for k in (0, flat.numel() // 2, flat.numel() - 1):
            old = float(flat[k])
            with torch.no_grad():
                flat[k] = old + 1e-6
                up = float(loss())
                flat[k] = old - 1e-6
                down = float(loss())
                flat[k] = old
            assert (up - down) / 2e-6 == pytest.approx(float(grad.view(-1)[k]), rel=1e-5, abs=1e-7)


def test_unsupported_policies_and_dynamics_take_the_torch_graph():
    from gamp_drake.experiments.painting import painting_task_maps
    from gamp_drake.policies import TimeFeedbackPolicy
    from gamp_drake.taskspaces import PoseMap
    product = ProductOfPolicies.with_mlp_experts([IdentityMap(2)], 2, hidden=(4,))
    assert not compiled_rollout_supports(product, object())  # no A, B: not linear
    pose = [m for m in painting_task_maps() if isinstance(m, PoseMap)][:1]
    assert not compiled_rollout_supports(ProductOfPolicies.with_mlp_experts(pose, 7, hidden=(4,)),
                                         DoubleIntegrator(7, 0.05))  # kinematics: not affine
    assert not compiled_rollout_supports(TimeFeedbackPolicy(4, 2, n_basis=5), DoubleIntegrator(2, 0.05))


@pytest.mark.parametrize("kind", ["mlp", "product"])
@pytest.mark.parametrize("covariance", ["expm", "cholesky"])
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), -1e6])
def test_a_non_finite_or_underflowing_covariance_gives_non_finite_states_not_a_crash(kind, covariance, d, value):
    """A covariance entry of the head at NaN, ±inf or far below exp's range: the rollout and its
    backward pass return, never raise (numba's default error model raised on a division by zero);
    a NaN comes out as non-finite states and gradients, which the trainers reject."""
    if kind == "mlp":
        policy = MLPGaussianPolicy(2 * d, d, hidden=(4,), covariance=covariance)
    else:
        policy = ProductOfPolicies.with_mlp_experts([IdentityMap(d), IdentityMap(d)], d, hidden=(4,),
                                                    covariance=covariance)
    policy = perturbed(policy, 1)
    experts = policy.experts if kind == "product" else [policy]
    with torch.no_grad():
        experts[0].head.bias[-1] = value  # the last covariance entry: a diagonal one
    g = torch.Generator().manual_seed(3)
    X, U = rollout_compiled(policy, DoubleIntegrator(d, 0.05), torch.randn(3, 2 * d, generator=g, dtype=torch.float64),
                            torch.randn(4, 3, d, generator=g, dtype=torch.float64), torch.zeros(3),
                            torch.randn(4, 3, d, generator=g, dtype=torch.float64))
    grads = torch.autograd.grad(X.nan_to_num().sum() + U.nan_to_num().sum(), list(policy.parameters()))
    if value != value:
        assert not torch.isfinite(X).all()
        assert not all(bool(torch.isfinite(grad).all()) for grad in grads)


def test_a_non_finite_policy_gives_non_finite_gradients_after_a_stopped_forward():
    policy = ProductOfPolicies.with_mlp_experts([IdentityMap(2), IdentityMap(2)], 2, hidden=(4,))
    with torch.no_grad():
        policy.experts[0].head.bias.fill_(float("nan"))
    X, U = rollout_compiled(policy, DoubleIntegrator(2, 0.05), np.zeros((3, 4)), torch.randn(4, 3, 2),
                            torch.zeros(3), torch.randn(4, 3, 2))
    assert not torch.isfinite(X).all()
    grads = torch.autograd.grad(X.nan_to_num().sum(), list(policy.parameters()))
    assert all(not torch.isfinite(grad).any() for grad in grads)


def test_the_chunked_trainer_takes_the_same_steps_compiled_and_in_torch(data_dir):
    from dataclasses import replace
    import gamp_drake as gd
    from gamp_drake.data import build_moving_object_dataset, load_letters
    from gamp_drake.primitives.fit import chunk_config, discriminator_maps, time_independent_policy
    from gamp_drake.training import ChunkedAdversarialTrainer
    letters = load_letters(data_dir, "S,J")
    train, _ = build_moving_object_dataset(letters["S"], letters["J"], seed=0)
    config = gd.FitConfig(policy="product", iterations=1, hidden=(16, 16))
    losses, weights = [], []
    for compiled, precision in ((False, "float64"), (True, "float64"), (True, "float32")):
        torch.manual_seed(0)
        trainer = ChunkedAdversarialTrainer(time_independent_policy(train, config), gd.DoubleIntegrator(2, train.dt),
                                            train, discriminator_maps(train),
                                            replace(chunk_config(config), compiled=compiled,
                                                    network_precision=precision))
        trainer.train(iterations=4, progress=False)
        losses.append(trainer.history["loss"])
        weights.append(torch.cat([p.detach().reshape(-1) for p in trainer.policy.parameters()]))
    np.testing.assert_allclose(losses[1], losses[0], rtol=1e-9)
    assert float((weights[1] - weights[0]).abs().max()) < 1e-8
    # float32 layers (the default): the same steps to float32's rounding.
    np.testing.assert_allclose(losses[2], losses[0], rtol=1e-6)
    assert 0 < float((weights[2] - weights[0]).abs().max()) < 1e-6


@pytest.mark.parametrize("name, policy, dynamics, context", list(cases()), ids=[c[0] for c in cases()])
def test_float32_layers_err_far_below_the_gradients_sampling_noise(name, policy, dynamics, context):
    """float32 layers against the float64 torch graph: states and commands within 1e-5
    relative, the gradient within 1e-5 relative, and its float32 error under 1e-3 of the
    difference one other noise draw makes to the gradient (the Monte-Carlo error an optimizer
    step carries anyway)."""
    perturbed(policy, 1)
    g = torch.Generator().manual_seed(2)
    n, du = dynamics.state_dim, dynamics.control_dim
    xi0 = torch.randn((N, n), generator=g, dtype=torch.float64)
    sigma = torch.linspace(0.0, 0.7, N, dtype=torch.float64)
    ctx = None if context is None else torch.as_tensor(context)
    params = list(policy.parameters())

    def gradient(X, U):
        loss = (X ** 2).sum() + torch.sin(U).sum()
        return torch.cat([p.reshape(-1) for p in torch.autograd.grad(loss, params)])
    draws = []
    for _ in range(2):
        eps = torch.randn((T, N, du), generator=g, dtype=torch.float64)
        eta = torch.randn((T, N, du), generator=g, dtype=torch.float64)
        draws.append((eps, eta))
    (eps, eta), (eps_other, eta_other) = draws
    X_ref, U_ref = rollout_policy(lambda t, x, e: policy.sample(x, e, ctx), dynamics, xi0, eps, sigma, eta)
    X, U = rollout_compiled(policy, dynamics, xi0, eps, sigma, eta, context, network_precision="float32")
    assert X.dtype == torch.float64
    for a, b in ((X, X_ref), (U, U_ref)):
        error = float((a - b).detach().abs().max() / b.detach().abs().max())
        assert 0 < error <= 1e-5  # float32 rounding, not float64's
    reference, single = gradient(X_ref, U_ref), gradient(X, U)
    other = gradient(*rollout_compiled(policy, dynamics, xi0, eps_other, sigma, eta_other, context))
    error = float((single - reference).norm())
    assert error <= 1e-5 * float(reference.norm())
    assert error <= 1e-3 * float((other - reference).norm())


def test_network_precision_is_checked():
    policy = ProductOfPolicies.with_mlp_experts([IdentityMap(2), IdentityMap(2)], 2, hidden=(4,))
    with pytest.raises(ValueError, match="network_precision"):
        rollout_compiled(policy, DoubleIntegrator(2, 0.05), np.zeros((3, 4)), torch.randn(4, 3, 2),
                         torch.zeros(3), torch.randn(4, 3, 2), network_precision="float16")
    from gamp_drake.training import ChunkedConfig
    with pytest.raises(ValueError, match="network_precision"):
        ChunkedConfig(network_precision="half")


def test_a_second_backward_through_one_rollout_is_refused():
    """The adjoint gives the forward's buffers back to a pool: a second pass would read reused memory."""
    torch.manual_seed(0)
    policy = ProductOfPolicies.with_mlp_experts([IdentityMap(2), IdentityMap(2)], 2, hidden=(8,))
    X, U = rollout_compiled(policy, DoubleIntegrator(2, 0.05), np.zeros((3, 4)), torch.randn(4, 3, 2),
                            torch.zeros(3), torch.zeros(4, 3, 2))
    X.sum().backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="once per forward"):
        X.sum().backward()


@pytest.mark.parametrize("setting", ["state_control", "velocity", "neural", "torch rollout"])
def test_the_compiled_trainer_step_matches_the_torch_graph_in_every_layout(data_dir, setting, monkeypatch):
    """The chunked trainer's compiled step (the rollout and its adjoint called directly, the
    features, densities and loss outside autograd) against the torch graph of every part: under
    force control with the commands in the features, under velocity control, with the neural
    discriminator's factor, and with the rollout left to the torch graph (a policy the compiled
    rollout does not run) under the compiled discriminator side."""
    from gamp_drake.training import chunked
    if setting == "torch rollout":
        monkeypatch.setattr(chunked, "compiled_rollout_supports", lambda policy, dynamics: False)
    from dataclasses import replace
    import gamp_drake as gd
    from gamp_drake.data import build_moving_object_dataset, load_letters
    from gamp_drake.primitives.fit import discriminator_maps
    from gamp_drake.training import ChunkedAdversarialTrainer, ChunkedConfig
    letters = load_letters(data_dir, "S,J")
    train, _ = build_moving_object_dataset(letters["S"], letters["J"], seed=0)
    control, dynamics = "force", gd.DoubleIntegrator(2, train.dt, mass=2.0)
    if setting == "velocity":
        train, control, dynamics = train.velocity_control(), "velocity", gd.SimpleIntegrator(2, train.dt)
    config = ChunkedConfig(n_chunks=16, chunk_length=10, n_components=4, q_samples_points=100, memory=0.3,
                           features="state_control" if setting == "state_control" else "state",
                           network_precision="float64", position_noise_std=0.02)
    losses, weights = [], []
    for compiled in (False, True):
        torch.manual_seed(0)
        policy = ProductOfPolicies.with_mlp_experts(discriminator_maps(train), 2, context_dim=6, hidden=(16, 16),
                                                    control=control, mass=2.0).normalize_to_demonstrations(train)
        trainer = ChunkedAdversarialTrainer(policy, dynamics, train, discriminator_maps(train),
                                            replace(config, compiled=compiled))
        assert trainer.compiled_features == compiled
        initial = torch.cat([p.detach().reshape(-1) for p in trainer.policy.parameters()])
        if setting == "neural":
            trainer.train(iterations=2, progress=False)
            trainer.enable_neural_discriminator()
        trainer.train(iterations=3, progress=False)
        losses.append(trainer.history["loss"])
        weights.append(torch.cat([p.detach().reshape(-1) for p in trainer.policy.parameters()]))
    np.testing.assert_allclose(losses[1], losses[0], rtol=1e-9)
    assert float((weights[1] - weights[0]).abs().max()) < 1e-8
    assert float((weights[1] - initial).abs().max()) > 1e-5  # the steps moved the weights
