"""Learned dynamics for Algorithm 2: an ensemble of point-mass models with state-dependent
perturbation forces given by small MLPs (paper, section 3), batched over members."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .double_integrator import DoubleIntegrator, PositionVelocityDimensions
from .parameters import per_axis_std


class PerturbedPointMassEnsemble(PositionVelocityDimensions, nn.Module):
    """L models of a point mass m in `dim` dimensions, ξ = [p, ṗ], command f (force):

        ξ_{t+1} = A ξ_t + B M_j⁻¹ m (f_t + g_j(ξ_t)),   j = 1 … L,

    plus force noise diag(σ_j) η_t (σ_j = exp(log_force_noise_std[j]) per axis, learned too)
    (A, B: the exact zero-order-hold double integrator) with g_j an MLP (`hidden` tanh layers,
    linear output) on the standardized state. All members run in one batched product per layer
    (weights (L, in, out)); their parameters are the θ_f of Algorithm 2. The output layer is
    scaled at construction so that each member's perturbation has `perturbation_std` (N) standard
    deviation over `reference_states` (e.g. the demonstrations): a prior of unknown forces of the
    right size, and an ensemble whose spread expresses that ignorance.

    M_j = m · diag(exp(ℓ_j)): each member's apparent mass per axis. With learn_mass=False it
    stays m (the plain point mass); with learn_mass=True it is learned with the rest: a robot's
    task-space inertia is neither m nor isotropic, and a force that scales with the command is
    what a state-dependent g_j cannot express. ℓ_j = log(r) tanh(w_j / log(r)) keeps the mass
    within [m / r, m r] (r = max_mass_ratio; an axis the executions hardly move would otherwise
    drift to any mass), with w_j ~ N(0, mass_spread²) at the start. mass_axes (dim booleans,
    default all) says which axes learn theirs; the others keep m.
    """

    def __init__(self, n_members: int, dim: int = 3, dt: float = 0.01, mass: float = 3.0,
                 hidden=(20, 20), perturbation_std: float = 5.0, reference_states=None,
                 force_noise_std: float = 1.0, surface=None, inputs: str = "state",
                 reference_commands=None, learn_mass: bool = False, mass_spread: float = 0.0,
                 max_mass_ratio: float = 8.0, mass_axes=None, seed: int = 0):
        super().__init__()
        if n_members < 1:
            raise ValueError(f"n_members: expected ≥ 1, got {n_members}")
        if not (dt > 0 and mass > 0):
            raise ValueError(f"dt, mass: expected > 0, got {dt}, {mass}")
        self.n_members, self.dim, self.dt, self.mass = int(n_members), int(dim), float(dt), float(mass)
        # Optional known contact: a horizontal surface at height h below which a spring-damper
        # pushes up, f_z = max(0, k (h − z) − d ż) (the table under the pen; friction is left
        # to the learned perturbation). (h, k, d) or None.
        if surface is not None:
            if dim != 3 or len(surface) != 3 or surface[1] <= 0 or surface[2] < 0:
                raise ValueError(f"surface: expected (height, stiffness > 0, damping ≥ 0) in 3-D, got {surface}")
            surface = tuple(float(v) for v in surface)
        self.surface = surface
        # inputs="state": g_j(ξ), the paper's model; "state_command": g_j(ξ, u), which can also
        # express a mismatched, anisotropic response to the command (a real arm's task-space
        # inertia is not 3 kg along every axis).
        if inputs not in ("state", "state_command"):
            raise ValueError(f"inputs: expected 'state' or 'state_command', got {inputs!r}")
        self.inputs = inputs
        self.hidden = tuple(hidden)
        nominal = DoubleIntegrator(dim, dt, mass)  # the point mass: its exact ZOH A, B
        self.A, self.B = nominal.A, nominal.B
        self._A_t, self._B_t = torch.as_tensor(self.A.T), torch.as_tensor(self.B.T)
        g = torch.Generator().manual_seed(seed)
        n_in = 2 * dim + (dim if inputs == "state_command" else 0)
        widths = (n_in,) + self.hidden + (dim,)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(widths[:-1], widths[1:]):
            w = torch.randn((n_members, a, b), generator=g, dtype=torch.float64) / np.sqrt(a)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(0.1 * torch.randn((n_members, 1, b), generator=g, dtype=torch.float64)))
        # The aleatoric part: i.i.d. Gaussian force noise per member and axis, learned with the
        # rest. Per axis because a robot's unmodelled stochasticity is not isotropic: the pushes
        # and the pen's chatter show along the height, which a letter in a plane holds still,
        # far more than along the letter's axes, where the policy's own exploration dominates.
        log_sigma = np.log(np.maximum(per_axis_std(force_noise_std, dim), 1e-6))
        self.log_force_noise_std = nn.Parameter(torch.as_tensor(np.tile(log_sigma, (n_members, 1)),
                                                                dtype=torch.float64))
        if mass_spread < 0 or (mass_spread > 0 and not learn_mass):
            raise ValueError(f"mass_spread: expected ≥ 0 and only with learn_mass=True, got {mass_spread}")
        if not max_mass_ratio > 1:
            raise ValueError(f"max_mass_ratio: expected > 1, got {max_mass_ratio}")
        self.learn_mass, self.max_mass_ratio = bool(learn_mass), float(max_mass_ratio)
        mask = np.ones(dim, bool) if mass_axes is None else np.asarray(mass_axes, bool)
        if mask.shape != (dim,):
            raise ValueError(f"mass_axes: expected {dim} booleans, got {mass_axes}")
        self.mass_axes = tuple(bool(a) for a in mask)
        self.register_buffer("mass_mask", torch.as_tensor(mask, dtype=torch.float64))
        w = float(mass_spread) * torch.randn((n_members, dim), generator=g, dtype=torch.float64) * self.mass_mask
        if self.learn_mass:
            self.mass_parameter = nn.Parameter(w)
        else:
            self.register_buffer("mass_parameter", w)
        # Standardization of the MLP's input [ξ] or [ξ, u].
        self.register_buffer("input_mean", torch.zeros(n_in, dtype=torch.float64))
        self.register_buffer("input_scale", torch.ones(n_in, dtype=torch.float64))
        if reference_states is not None:
            self.calibrate(reference_states, perturbation_std, reference_commands)

    def calibrate(self, reference_states, perturbation_std: float,
                  reference_commands=None) -> "PerturbedPointMassEnsemble":
        """Standardize inputs by reference_states (..., 2·dim) (and reference_commands (..., dim)
        with inputs="state_command") and rescale each member's output layer to
        `perturbation_std` N of perturbation over them (0: no perturbation)."""
        x = torch.as_tensor(np.asarray(reference_states, float)).reshape(-1, 2 * self.dim)
        u = None
        if self.inputs == "state_command":
            if reference_commands is None:
                raise ValueError("reference_commands: inputs='state_command' standardizes the commands too")
            u = torch.as_tensor(np.asarray(reference_commands, float)).reshape(-1, self.dim)
        with torch.no_grad():
            z = x if u is None else torch.cat([x, u], -1)
            self.input_mean.copy_(z.mean(0))
            self.input_scale.copy_(z.std(0).clamp_min(1e-6))
            g = self.perturbation(x.expand(self.n_members, -1, -1),
                                  None if u is None else u.expand(self.n_members, -1, -1))
            std = g.std(dim=(1, 2)).clamp_min(1e-12).reshape(-1, 1, 1)
            self.weights[-1].mul_(perturbation_std / std)
            self.biases[-1].mul_(perturbation_std / std)
        return self

    @property
    def force_noise_std(self) -> torch.Tensor:
        """Each member's force noise std per axis (L, dim), N."""
        return torch.exp(self.log_force_noise_std)

    @property
    def log_mass_ratio(self) -> torch.Tensor:
        """ℓ_j = log(M_j / m) per member and axis (L, dim), bounded by ± log(max_mass_ratio)."""
        bound = float(np.log(self.max_mass_ratio))
        return bound * torch.tanh(self.mass_parameter / bound) * self.mass_mask

    @property
    def inverse_mass_ratio(self) -> torch.Tensor:
        """m / M_j per member and axis (L, dim): what scales each member's total force."""
        return torch.exp(-self.log_mass_ratio)

    @property
    def apparent_mass(self) -> torch.Tensor:
        """Each member's apparent mass per axis (L, dim), kg."""
        return self.mass * torch.exp(self.log_mass_ratio)

    def perturbation(self, state, command=None):
        """g_j(ξ) or g_j(ξ, u) (L, N, dim) for states (L, N, 2·dim) and commands (L, N, dim)
        (member j on row j)."""
        z = torch.as_tensor(state, dtype=torch.float64)
        if self.inputs == "state_command":
            if command is None:
                raise ValueError("command: this ensemble's perturbation depends on the command")
            z = torch.cat([z, torch.as_tensor(command, dtype=torch.float64)], -1)
        h = (z - self.input_mean) / self.input_scale
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w)
            if i < len(self.weights) - 1:
                h = torch.tanh(h)
        return h

    def surface_force(self, state):
        """The surface's contact force (L, N, dim) (zero without a surface)."""
        h, k, d = self.surface
        fz = torch.relu(k * (h - state[..., 2]) - d * state[..., 5]) * (state[..., 2] < h)
        return torch.stack([torch.zeros_like(fz), torch.zeros_like(fz), fz], -1)

    def step(self, state, force, command=None):
        """ξ_{t+1} (L, N, 2·dim) from ξ_t (L, N, 2·dim) and the applied force (L, N, dim);
        command (default: the force) is what a command-dependent perturbation reads."""
        total = force + self.perturbation(state, force if command is None else command)
        if self.surface is not None:
            total = total + self.surface_force(state)
        return state @ self._A_t + (total * self.inverse_mass_ratio[:, None, :]) @ self._B_t

    def snapshot(self, j: int) -> "EnsembleMemberSnapshot":
        """Member j as a numpy model for Drake (see EnsembleMemberSnapshot)."""
        return EnsembleMemberSnapshot(self, j)

    def member(self, j: int) -> "PerturbedPointMassEnsemble":
        """A one-member ensemble holding copies of member j's parameters."""
        single = PerturbedPointMassEnsemble.from_dict({**self.to_dict(), "n_members": 1})
        with torch.no_grad():
            for dst, src in zip(list(single.weights) + list(single.biases), list(self.weights) + list(self.biases)):
                dst.copy_(src[j:j + 1])
            single.log_force_noise_std.copy_(self.log_force_noise_std[j:j + 1])
            single.mass_parameter.copy_(self.mass_parameter[j:j + 1])
            single.input_mean.copy_(self.input_mean)
            single.input_scale.copy_(self.input_scale)
        return single

    def to_dict(self) -> dict:
        """The constructor's structural arguments (from_dict + load_state_dict rebuild the
        ensemble; the weights, noise, masses and input standardization are in the state dict)."""
        return {"n_members": self.n_members, "dim": self.dim, "dt": self.dt, "mass": self.mass,
                "hidden": list(self.hidden), "surface": self.surface, "inputs": self.inputs, "learn_mass": self.learn_mass,
                "mass_axes": list(self.mass_axes),
                "max_mass_ratio": self.max_mass_ratio}

    @classmethod
    def from_dict(cls, data: dict, state_dict=None) -> "PerturbedPointMassEnsemble":
        """The ensemble of to_dict()'s `data`, with `state_dict`'s parameters where given."""
        args = dict(data)
        args["hidden"] = tuple(args["hidden"])
        ensemble = cls(**args)
        if state_dict is not None:
            ensemble.load_state_dict(state_dict)
        return ensemble


class EnsembleMemberSnapshot(PositionVelocityDimensions):
    """Member j of a PerturbedPointMassEnsemble frozen into numpy, for the Drake execution path
    (LearnedDynamicsSystem): step(ξ (2·dim,), force (dim,), command) as the member's torch step,
    with the member's learned force noise std per axis in `force_noise_std`. A numpy MLP costs a fraction
    of a torch call inside a LeafSystem."""

    def __init__(self, ensemble: PerturbedPointMassEnsemble, j: int):
        if not 0 <= j < ensemble.n_members:
            raise ValueError(f"j: expected a member index in [0, {ensemble.n_members}), got {j}")
        with torch.no_grad():
            self.weights = [w[j].numpy().copy() for w in ensemble.weights]
            self.biases = [b[j, 0].numpy().copy() for b in ensemble.biases]
            self.input_mean = ensemble.input_mean.numpy().copy()
            self.input_scale = ensemble.input_scale.numpy().copy()
            self.inverse_mass_ratio = ensemble.inverse_mass_ratio[j].numpy().copy()
            self.force_noise_std = ensemble.force_noise_std[j].numpy().copy()
        self.A, self.B, self.dt, self.dim = ensemble.A, ensemble.B, ensemble.dt, ensemble.dim
        self.surface, self.inputs = ensemble.surface, ensemble.inputs

    def perturbation(self, state, command) -> np.ndarray:
        z = state if self.inputs == "state" else np.concatenate([state, command])
        h = (z - self.input_mean) / self.input_scale
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w + b
            if i < len(self.weights) - 1:
                h = np.tanh(h)
        return h

    def step(self, state, force, command=None) -> np.ndarray:
        """ξ_{t+1} from ξ_t and the applied force (command: what a command-dependent perturbation
        reads, default the force), as PerturbedPointMassEnsemble.step."""
        state, force = np.asarray(state, float), np.asarray(force, float)
        total = force + self.perturbation(state, force if command is None else np.asarray(command, float))
        if self.surface is not None:
            h, k, d = self.surface
            fz = k * (h - state[2]) - d * state[5]
            if state[2] < h and fz > 0:
                total[2] += fz
        return self.A @ state + self.B @ (total * self.inverse_mass_ratio)
