"""A product of Gaussian policies defined in several task spaces (PoGP, paper section 2.1.1).

Each expert p is a time-independent Gaussian policy over the task-space state [y_p, ẏ_p]
(y_p = T_p(x, c), ẏ_p = J_p ẋ) that outputs a distribution of task-space accelerations ÿ_p. The
experts are fused in closed form into one Gaussian over the robot's command (eqs. 3–4, appendix A):
an acceleration, or a force through the mass matrix. A frame attached to a moving object (pose in
the context c) makes that expert invariant to the object's pose by construction.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..taskspaces.maps import task_space_accelerations, task_space_states
from .mlp import MLPGaussianPolicy
from .product import GaussianExpert, control_map, product_log_prob, product_of_experts, sample_product
from .time_feedback import TimeFeedbackPolicy, latent_size


class ProductOfPolicies(nn.Module):
    """π(u | ξ, c) ∝ Π_p N(A_p u + b_p; μ_p([y_p, ẏ_p]), Σ_p([y_p, ẏ_p])) for ξ = [x, ẋ].

    task_maps: TaskMap objects (y_p = T_p(x, c), Jacobian J_p); experts: Gaussian policies with
    forward([y_p, ẏ_p]) → (mean (..., d_p), Cholesky factor (..., d_p, d_p)), e.g.
    MLPGaussianPolicy(2 d_p, d_p). control: "acceleration" (u = ẍ) or "force" (u = M ẍ for a
    constant mass matrix `mass` · I, the point-mass robot) for states ξ = [x, ẋ]; or "velocity"
    (u = ẋ, paper eqs. 13–14) for states ξ = x, with experts over y_p alone that output ẏ_p
    (MLPGaussianPolicy(d_p, d_p)). All maps read the same context vector, of width context_dim.
    """

    def __init__(self, task_maps, experts, state_dim: int, control: str = "acceleration",
                 mass: float = 1.0, context_dim: int = 0, prior_precision: float = 1e-9):
        super().__init__()
        if len(task_maps) != len(experts) or not task_maps:
            raise ValueError(f"task_maps, experts: expected the same number (≥ 1), got "
                             f"{len(task_maps)} and {len(experts)}")
        if control not in ("acceleration", "force", "velocity"):
            raise ValueError(f"control: expected 'acceleration', 'force' or 'velocity', got {control!r}")
        if control != "velocity" and state_dim % 2:
            raise ValueError(f"state_dim: expected [x, ẋ] of even width, got {state_dim}")
        self.task_maps = list(task_maps)
        self.experts = nn.ModuleList(experts)
        self.control_dim = state_dim if control == "velocity" else state_dim // 2
        self.state_dim, self.context_dim = state_dim, context_dim
        self.control, self.mass, self.prior_precision = control, float(mass), prior_precision

    @classmethod
    def with_mlp_experts(cls, task_maps, dim: int, context_dim: int = 0, hidden=(150, 150),
                         covariance: str = "expm", init_log_std: float = 0.0, **kwargs):
        """One MLPGaussianPolicy expert per task map, over [y_p, ẏ_p] (over y_p for velocity
        control)."""
        velocity = kwargs.get("control") == "velocity"
        experts = [MLPGaussianPolicy((1 if velocity else 2) * m.dim, m.dim, hidden=hidden, covariance=covariance,
                                     init_log_std=init_log_std) for m in task_maps]
        return cls(task_maps, experts, (1 if velocity else 2) * dim, context_dim=context_dim, **kwargs)

    def normalize_to_demonstrations(self, demos) -> "ProductOfPolicies":
        """Standardize each expert by the demos seen in its task space: inputs [y_p, ẏ_p],
        outputs ÿ_p = J_p ẍ + J̇_p ẋ (ẍ = u, or u / mass under force control); velocity control:
        inputs y_p, outputs ẏ_p = J_p u."""
        context = None if demos.context is None else torch.tensor(demos.step_context())
        if self.control == "velocity":
            with torch.no_grad():
                for (y, J), expert in zip(self.velocity_task_states(demos.state, context), self.experts):
                    expert.set_normalization(y, (J @ torch.as_tensor(demos.control).unsqueeze(-1)).squeeze(-1))
            return self
        acc = torch.as_tensor(demos.control) / (self.mass if self.control == "force" else 1.0)
        with torch.no_grad():
            for (z, ydd), expert in zip(task_space_accelerations(self.task_maps, demos.state, acc, context),
                                        self.experts):
                expert.set_normalization(z, ydd)
        return self

    def task_states(self, state, context=None):
        """[y_p, ẏ_p] per task space and the Jacobians J_p."""
        return task_space_states(self.task_maps, state, context)

    def velocity_task_states(self, state, context=None):
        """[(y_p, J_p)] for positions ξ = x (velocity control)."""
        x = torch.as_tensor(state, dtype=torch.float64)
        return [(m(x, context), m.jacobian(x, context)) for m in self.task_maps]

    def experts_at(self, state, context=None) -> list[GaussianExpert]:
        if self.control == "velocity":  # ẏ_p = J_p u: A_p = J_p, b_p = 0
            return [_expert(_expert_gaussian(expert, y), J, None)
                    for (y, J), expert in zip(self.velocity_task_states(state, context), self.experts)]
        experts = []
        for (z, J, jdot), expert in zip(task_space_states(self.task_maps, state, context, with_bias=True),
                                        self.experts):
            if self.control == "force":
                M = self.mass * torch.eye(self.control_dim, dtype=torch.float64)
                A, b = control_map("force", J, jdot, M.expand(J.shape[:-2] + M.shape))
            else:
                A, b = control_map("acceleration", J, jdot)
            experts.append(_expert(_expert_gaussian(expert, z), A, b))
        return experts

    def forward(self, state, context=None):
        """Mean (..., d_u) of the product and the Cholesky factor of its precision."""
        return product_of_experts(self.experts_at(state, context), self.prior_precision)

    def sample(self, state, noise, context=None):
        mean, L = self(state, context)
        return sample_product(mean, L, torch.as_tensor(noise, dtype=torch.float64))

    def log_prob(self, state, control, context=None):
        mean, L = self(state, context)
        return product_log_prob(torch.as_tensor(control, dtype=torch.float64), mean, L)

    def snapshot(self, period: float | None = None, duration: float | None = None) -> "ProductSnapshot":
        """Numpy copy for Drake systems (time-independent: period and duration are unused)."""
        return ProductSnapshot(self)

    def config(self) -> dict:
        return {"kind": "ProductOfPolicies", "task_maps": [m.config() for m in self.task_maps],
                "experts": [e.config() for e in self.experts], "state_dim": self.state_dim,
                "control": self.control, "mass": self.mass, "context_dim": self.context_dim,
                "prior_precision": self.prior_precision}

    @classmethod
    def from_config(cls, config: dict) -> "ProductOfPolicies":
        from ..taskspaces.maps import task_map_from_config
        from .registry import policy_from_config
        return cls([task_map_from_config(m) for m in config["task_maps"]],
                   [policy_from_config(e) for e in config["experts"]], config["state_dim"],
                   control=config["control"], mass=config["mass"], context_dim=config["context_dim"],
                   prior_precision=config["prior_precision"])


def _expert(gaussian, A, b) -> GaussianExpert:
    mean, chol, root = gaussian
    return GaussianExpert(mean, chol, A, b, precision_factor=root)


def _expert_gaussian(expert, z):
    """(mean, Cholesky factor of Σ_p or None, precision factor or None) of an expert at its
    task-space input: the precision factor where the expert has one (no factorization)."""
    if hasattr(expert, "precision_factor"):
        mean, root = expert.precision_factor(z)
        return mean, None, root
    mean, chol = expert(z)
    return mean, chol, None


class ProductSnapshot:
    """Numpy copy of a ProductOfPolicies (MLP experts, affine task maps) for per-step evaluation
    inside Drake systems: the experts' compiled MLPs, the task maps' (J, offset) cached per
    context, and the closed-form product of eqs. (3)–(4)."""

    def __init__(self, policy: ProductOfPolicies):
        self.experts = [e.snapshot() for e in policy.experts]
        self.task_maps = policy.task_maps
        self.state_dim, self.control_dim, self.context_dim = policy.state_dim, policy.control_dim, policy.context_dim
        self.scale = 1.0 / policy.mass if policy.control == "force" else 1.0  # A_p = J_p M⁻¹
        self.velocity = policy.control == "velocity"
        self.prior_precision = policy.prior_precision
        self._cached_context, self._maps = None, None

    def __getstate__(self) -> dict:
        # Shipped to other processes as data: the maps' configs, not torch modules.
        state = dict(self.__dict__, _cached_context=None, _maps=None)
        state["task_maps"] = [m.config() for m in self.task_maps]
        return state

    def __setstate__(self, state: dict) -> None:
        from ..taskspaces.maps import task_map_from_config
        self.__dict__.update(state)
        self.task_maps = [task_map_from_config(c) for c in state["task_maps"]]

    def _affine_maps(self, context):
        key = None if context is None else np.asarray(context, float)
        if self._maps is None or (key is not None and not np.array_equal(key, self._cached_context)):
            ctx = None if key is None else torch.as_tensor(key)
            self._maps = [m.affine(ctx) for m in self.task_maps]
            self._cached_context = None if key is None else key.copy()
        return self._maps

    def gaussian(self, state, context=None):
        """Mean of the product and the Cholesky factor L of its precision (Λ = L Lᵀ)."""
        xi = np.asarray(state, float)
        d = self.control_dim
        x, xdot = xi[:d], xi[d:]
        precision = self.prior_precision * np.eye(d)
        rhs = np.zeros(d)
        for (J, offset), expert in zip(self._affine_maps(context), self.experts):
            y = J @ x + offset
            mean, S = expert.gaussian(y if self.velocity else np.concatenate([y, J @ xdot]))
            A = self.scale * J
            W = np.linalg.solve(S, np.column_stack([A, mean]))  # S⁻¹ [A_p, μ_p] (b_p = 0: affine maps)
            precision += W[:, :-1].T @ W[:, :-1]
            rhs += W[:, :-1].T @ W[:, -1]
        L = np.linalg.cholesky(precision)
        return np.linalg.solve(precision, rhs), L

    def __call__(self, time, state, noise, context=None) -> np.ndarray:
        mean, L = self.gaussian(state, context)
        return mean + np.linalg.solve(L.T, np.asarray(noise, float))


class TimeProductOfPolicies(nn.Module):
    """π(u | ξ, t, c) ∝ Π_p N(J_p u + J̇_p ẋ; −K_p(t) z_p + k_p(t), S_p(t) S_p(t)ᵀ) for
    acceleration control (u = ẍ of a double integrator in x), with z_p = [y_p, ẏ_p] the state
    in task space p: a product of the paper's eq. (15) time-dependent feedback Gaussians
    (TimeFeedbackPolicy of width d_p = task_maps[p].dim), fused in closed form (eqs. 3–4).

    A joint-space expert (IdentityMap), an end-effector pose expert in the world
    (PoseMap) and one in an object's frame (PoseMap(in_object_frame=True), the object's pose in
    the context) give a policy that adapts to the object's pose: each expert's noise Σ_p(t) says
    how much it is trusted at each time.
    """

    def __init__(self, task_maps, experts, state_dim: int, context_dim: int = 0,
                 prior_precision: float = 1e-9):
        super().__init__()
        if len(task_maps) != len(experts) or not task_maps:
            raise ValueError(f"task_maps, experts: expected the same number (≥ 1), got "
                             f"{len(task_maps)} and {len(experts)}")
        for i, (m, e) in enumerate(zip(task_maps, experts)):
            if e.dim != m.dim:
                raise ValueError(f"experts[{i}]: width {e.dim} does not match task_maps[{i}].dim = {m.dim}")
            if latent_size(e):  # the product fuses per-step Gaussians (square factors)
                raise ValueError(f"experts[{i}]: expected n_latent = 0 in a product, got {latent_size(e)}")
        durations = {round(e.duration, 9) for e in experts}
        if len(durations) != 1:
            raise ValueError(f"experts: expected one duration, got {sorted(durations)}")
        self.task_maps = list(task_maps)
        self.experts = nn.ModuleList(experts)
        self.state_dim, self.control_dim, self.context_dim = state_dim, state_dim // 2, context_dim
        self.duration = experts[0].duration
        self.prior_precision = prior_precision

    @classmethod
    def from_demonstrations(cls, task_maps, demos, n_basis: int = 20, kp_init: float = 50.0,
                            kv_init: float | None = None, **kwargs) -> "TimeProductOfPolicies":
        """Each expert initialized (TimeFeedbackPolicy.from_demonstrations) on the demos mapped
        into its space: states [y_p, ẏ_p], accelerations ÿ_p = J_p ẍ + J̇_p ẋ."""
        from ..data import Demonstrations
        context = None if demos.context is None else torch.tensor(demos.step_context())
        experts = []
        with torch.no_grad():
            for z, ydd in task_space_accelerations(task_maps, demos.state, demos.control, context):
                space = Demonstrations(state=z.numpy(), control=ydd.numpy(), dt=demos.dt)
                experts.append(TimeFeedbackPolicy.from_demonstrations(
                    space, n_basis=n_basis, kp_init=kp_init, kv_init=kv_init, **kwargs))
        return cls(task_maps, experts, demos.state_dim,
                   context_dim=0 if demos.context is None else demos.context.shape[1])

    def step_phase(self, n_steps: int) -> np.ndarray:
        return self.experts[0].step_phase(n_steps)

    def phase(self, times) -> np.ndarray:
        return self.experts[0].phase(times)

    def terms(self, phase):
        """Per expert (K (T, d_p, 2d_p), k (T, d_p), S (T, d_p, d_p)) at the phases; evaluate
        once per rollout and index a step with `at`."""
        return [e.linear_gaussian(phase) for e in self.experts]

    @staticmethod
    def at(terms, t: int):
        return [(K[t], k[t], S[t]) for K, k, S in terms]

    def gaussian(self, state, terms, context=None):
        """Mean (..., d_u) and Cholesky factor of the precision of the product for states
        (..., n) with per-expert terms broadcastable to them (one step from `at`, or all steps
        (T, ·) against states (..., T, n))."""
        experts = []
        for (z, J, bias), (K, k, S) in zip(task_space_states(self.task_maps, state, context, with_bias=True),
                                           terms):
            mean = k - (K @ z.unsqueeze(-1)).squeeze(-1)
            A, b = control_map("acceleration", J, bias)
            experts.append(GaussianExpert(mean, S.expand(mean.shape + mean.shape[-1:]), A, b))
        return product_of_experts(experts, self.prior_precision)

    def sample(self, state, noise, terms, context=None):
        mean, L = self.gaussian(state, terms, context)
        return sample_product(mean, L, torch.as_tensor(noise, dtype=torch.float64))

    def log_prob(self, state, control, phase, context=None):
        """log π(u_t | ξ_t, t, c) for (..., T, ·) arrays → (..., T)."""
        mean, L = self.gaussian(state, self.terms(phase), context)
        return product_log_prob(torch.as_tensor(control, dtype=torch.float64), mean, L)

    def gains_summary(self, n_steps: int) -> dict:
        return {f"expert_{i}": e.gains_summary(n_steps) for i, e in enumerate(self.experts)}

    def config(self) -> dict:
        return {"kind": "TimeProductOfPolicies", "task_maps": [m.config() for m in self.task_maps],
                "experts": [e.config() for e in self.experts], "state_dim": self.state_dim,
                "context_dim": self.context_dim, "prior_precision": self.prior_precision}

    @classmethod
    def from_config(cls, config: dict) -> "TimeProductOfPolicies":
        from ..taskspaces.maps import task_map_from_config
        return cls([task_map_from_config(m) for m in config["task_maps"]],
                   [TimeFeedbackPolicy.from_config(e) for e in config["experts"]], config["state_dim"],
                   context_dim=config["context_dim"], prior_precision=config["prior_precision"])

    def snapshot(self, period: float, duration: float | None = None) -> "TimeProductSnapshot":
        return TimeProductSnapshot(self, period, duration)


class TimeProductSnapshot:
    """A TimeProductOfPolicies for per-step evaluation inside Drake systems: the experts' terms
    tabulated at the update times t_j = j · period, and the task maps evaluated by the same torch
    code (one batch-of-one call per update; at the policy's 50 Hz that is a fraction of the
    simulation's cost, and it keeps the two paths identical)."""

    def __init__(self, policy: TimeProductOfPolicies, period: float, duration: float | None = None):
        duration = policy.duration if duration is None else float(duration)
        n = int(round(duration / period)) + 1
        with torch.no_grad():
            self.terms = [tuple(x.clone() for x in term)
                          for term in policy.terms(policy.phase(np.arange(n) * period))]
        self.policy, self.period, self.n_updates = policy, float(period), n
        self.state_dim, self.control_dim, self.context_dim = policy.state_dim, policy.control_dim, policy.context_dim

    def __getstate__(self) -> dict:
        # Shipped to other processes as data: the policy's config and arrays, not torch modules.
        state = dict(self.__dict__)
        state["terms"] = [tuple(x.numpy() for x in term) for term in self.terms]
        state["policy"] = (self.policy.config(),
                           {k: v.detach().numpy() for k, v in self.policy.state_dict().items()})
        return state

    def __setstate__(self, state: dict) -> None:
        from .registry import policy_from_config
        self.__dict__.update(state)
        config, weights = state["policy"]
        self.policy = policy_from_config(config)
        self.policy.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
        self.terms = [tuple(torch.from_numpy(x) for x in term) for term in state["terms"]]

    def index(self, time: float) -> int:
        return min(max(int(time / self.period + 1e-9), 0), self.n_updates - 1)

    def __call__(self, time, state, noise, context=None) -> np.ndarray:
        with torch.no_grad():
            u = self.policy.sample(torch.as_tensor(np.asarray(state, float)),
                                   torch.as_tensor(np.asarray(noise, float)),
                                   TimeProductOfPolicies.at(self.terms, self.index(time)),
                                   None if context is None else torch.as_tensor(np.asarray(context, float)))
        return u.numpy()
