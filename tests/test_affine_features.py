"""The compiled task-space features of affine maps (taskspaces.affine) against the torch maps and
their autograd adjoint, in every layout, with per-sample, shared and no contexts."""

import numpy as np
import pytest
import torch

from gamp_drake.taskspaces.affine import (FEATURE_LAYOUTS, add_affine_features_adjoint, affine_features, affine_terms,
                                          is_affine)
from gamp_drake.taskspaces.maps import FixedFrameMap, IdentityMap, ObjectFrameMap, planar_pose_context, task_space_states
from gamp_drake.taskspaces.pose import PoseMap

T, N, d = 5, 7, 2


def torch_features(maps, layout, states, commands, context):
    """What ChunkedAdversarialTrainer.features computes, through the torch maps."""
    ctx = None if context is None else torch.as_tensor(np.broadcast_to(context, (T, N, context.shape[-1])).copy())
    if layout == "velocity":
        return [torch.cat([m(states, ctx), (m.jacobian(states, ctx) @ commands.unsqueeze(-1)).squeeze(-1)], -1)
                for m in maps]
    spaces = task_space_states(maps, states, ctx)
    if layout == "state":
        return [z for z, _ in spaces]
    return [torch.cat([z, (J @ commands.unsqueeze(-1)).squeeze(-1)], -1) for z, J in spaces]


@pytest.mark.parametrize("layout", FEATURE_LAYOUTS)
@pytest.mark.parametrize("contexts", ["per sample", "shared", "none"])
def test_features_and_their_adjoint_match_the_torch_maps(layout, contexts):
    rng = np.random.default_rng(0)
    rotation = np.array([[0.6, -0.8], [0.8, 0.6]])
    maps = [IdentityMap(d), FixedFrameMap(rotation, np.array([0.3, -0.2]))]
    context = None
    if contexts != "none":
        maps.append(ObjectFrameMap(d))
        poses = planar_pose_context(torch.tensor(rng.uniform(-1, 1, (N, 2))), torch.tensor(rng.uniform(-3, 3, N)))
        context = poses.numpy() if contexts == "per sample" else poses[0].numpy()
    n = d if layout == "velocity" else 2 * d
    states = torch.tensor(rng.standard_normal((T, N, n)), requires_grad=True)
    commands = torch.tensor(rng.standard_normal((T, N, d)), requires_grad=True)
    Js, offsets = affine_terms(maps, context, N)
    assert all(J.shape == (N, d, d) for J in Js) and all(o.shape == (N, d) for o in offsets)
    compiled = [affine_features(states.detach().numpy(), commands.detach().numpy(), J, o, layout)
                for J, o in zip(Js, offsets)]
    reference = torch_features(maps, layout, states, commands, context)
    for a, b in zip(compiled, reference):
        np.testing.assert_allclose(a, b.detach().numpy(), rtol=0, atol=1e-14)
    weights = [torch.tensor(rng.standard_normal(z.shape)) for z in compiled]
    grads = torch.autograd.grad(sum((z * w).sum() for z, w in zip(reference, weights)), (states, commands),
                                allow_unused=True)
    grad_states, grad_commands = np.zeros(states.shape), np.zeros(commands.shape)
    for w, J in zip(weights, Js):
        add_affine_features_adjoint(w.numpy(), J, layout, grad_states, grad_commands)
    np.testing.assert_allclose(grad_states, grads[0].numpy(), rtol=0, atol=1e-13)
    expected_commands = np.zeros(commands.shape) if grads[1] is None else grads[1].numpy()
    np.testing.assert_allclose(grad_commands, expected_commands, rtol=0, atol=1e-13)
    if layout == "state":
        assert not grad_commands.any()


def test_only_affine_maps_are_affine():
    assert is_affine(IdentityMap(2)) and is_affine(ObjectFrameMap(2)) and is_affine(FixedFrameMap(np.eye(2), np.zeros(2)))
    assert not is_affine(PoseMap.__new__(PoseMap))
    with pytest.raises(ValueError, match="context"):
        affine_terms([ObjectFrameMap(2)], np.zeros((N, 5)), N)
