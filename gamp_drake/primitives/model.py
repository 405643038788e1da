"""A trained movement primitive: everything sampling, evaluation, Drake and refinement need."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..data import Demonstrations
from ..discriminators import BatchedGMM, TimeGaussian
from ..dynamics import (DoubleIntegrator, DynamicsParameters, GaussianInitialState,
                        PerturbedPointMassEnsemble, RolloutNoise, distribution_from_dict)
from ..metrics import distribution_metrics
from ..policies import MLPGaussianPolicy, ProductOfPolicies, TimeFeedbackPolicy
from .serialization import (dynamics_from_spec, dynamics_spec, module_spec, policy_from_spec,
                            read_artifact, to_numpy, write_artifact)

MODEL_KIND = "model"
#: The most values one sample() call returns (n · T · (n_ξ + d_u)): 8 GB of float64.
MAX_SAMPLE_VALUES = 1e9

#: The paper's three test environments (letters' units: metres, newtons, unit mass): nominal
#: dynamics, a force noise of std 10 N on every step, an initial-position noise of std 3.5 cm.
TEST_ENVIRONMENTS = {
    "theta1": DynamicsParameters(),                              # deterministic dynamics
    "theta2": DynamicsParameters(force_noise_std=10.0),          # force noise, std 10 N
    "theta3": DynamicsParameters(init_position_noise_std=0.035), # initial-position noise, 3.5 cm
}


@dataclass
class GampModel:
    """A policy with the dynamics it was trained on, p(ξ1), p(θ_f), q_data, the demonstrations,
    the fit's settings and its training history. `dynamics` is the double integrator of the fit,
    or the learned ensemble after `refine`.

    kind: "time_feedback" (eq. 15, time-dependent), "mlp" (time-independent MLP Gaussian) or
    "product" (a product of MLP policies in a fixed frame and an object's frame, which adapts to
    the object pose in the context).
    """

    policy: object
    dynamics: object
    initial_state: GaussianInitialState
    parameter_distribution: object
    demos: Demonstrations
    q_data: object = None
    config: dict = field(default_factory=dict)
    history: dict = field(default_factory=dict)

    @classmethod
    def untrained(cls, demos: Demonstrations, policy, mass: float = 1.0) -> "GampModel":
        """A model of `policy` (e.g. initialized from the demos) on a point mass, with p(ξ1) from
        the demos and the nominal dynamics as p(θ_f): what Algorithm 2 starts from when no
        trained model is given."""
        from ..dynamics import FixedParameterSets
        return cls(policy, DoubleIntegrator(demos.control_dim, demos.dt, mass), GaussianInitialState.fit(demos),
                   FixedParameterSets([DynamicsParameters()]), demos)

    # Shape ---------------------------------------------------------------------------------
    @property
    def kind(self) -> str:
        if isinstance(self.policy, TimeFeedbackPolicy):
            return "time_feedback"
        if isinstance(self.policy, ProductOfPolicies):
            return "product"
        if isinstance(self.policy, MLPGaussianPolicy):
            return "mlp"
        raise TypeError(f"policy: no model kind for {type(self.policy).__name__}")

    @property
    def dt(self) -> float:
        return self.demos.dt

    @property
    def n_steps(self) -> int:
        return self.demos.n_steps

    @property
    def time_span(self) -> float:
        return self.demos.time_span

    @property
    def state_dim(self) -> int:
        return self.demos.state_dim

    @property
    def control_dim(self) -> int:
        return self.demos.control_dim

    @property
    def context_dim(self) -> int:
        return int(getattr(self.policy, "context_dim", 0))

    @property
    def is_ensemble(self) -> bool:
        return isinstance(self.dynamics, PerturbedPointMassEnsemble)

    def with_policy(self, policy, dynamics=None, history: dict | None = None) -> "GampModel":
        """A copy with another policy (and dynamics); the rest is shared."""
        return GampModel(policy, self.dynamics if dynamics is None else dynamics, self.initial_state,
                         self.parameter_distribution, self.demos, self.q_data, dict(self.config),
                         dict(self.history if history is None else history))

    # Sampling ------------------------------------------------------------------------------
    def sample(self, n: int, seed: int = 0, *, force_noise_std: float = 0.0,
               init_position_noise_std: float = 0.0, deterministic: bool = False,
               initial_state=None, context=None):
        """States (n, T, n_ξ) and commands (n, T, d_u) of the policy through the model's dynamics.

        force_noise_std, init_position_noise_std: a test environment θ_f (std of a force noise
        on every step, N; of an extra initial-position noise, m). deterministic: no policy, force
        or initial-state noise (the mean motion). initial_state: ξ1 (n_ξ,) or (n, n_ξ) instead
        of draws from p(ξ1). context (c,) or (n, c): the object pose for policies that take one
        (default: the demonstrations' contexts in turn, each with its demo's start). After
        `refine`, samples go through the learned ensemble's members in turn, with their learned
        force noise (force_noise_std must then be 0).
        """
        from .fit import _check_number, check_seed
        n = _positive_int(n, "n")
        if n * self.n_steps * (self.state_dim + self.control_dim) > MAX_SAMPLE_VALUES:
            raise ValueError(f"n: {n} samples of {self.n_steps} steps exceed {MAX_SAMPLE_VALUES:g} values; sample "
                             "in batches")
        seed = check_seed(seed)
        for name, value in (("force_noise_std", force_noise_std), ("init_position_noise_std", init_position_noise_std)):
            _check_number(value, name, low=0.0)
        if not isinstance(deterministic, bool):
            raise ValueError(f"deterministic: expected True or False, got {deterministic!r}")
        params = DynamicsParameters(float(force_noise_std), float(init_position_noise_std))
        x0 = None if initial_state is None else self._initial_states(initial_state, n)
        generator = torch.Generator().manual_seed(int(seed))
        if self.kind == "time_feedback":
            return self._sample_time_dependent(n, params, generator, deterministic, x0, context)
        return self._sample_time_independent(n, params, generator, deterministic, x0, context)

    def _initial_states(self, initial_state, n: int) -> np.ndarray:
        try:
            x0 = np.asarray(initial_state, float)
        except (TypeError, ValueError):
            raise ValueError(f"initial_state: expected numbers, got {initial_state!r}") from None
        if x0.shape == (self.state_dim,):
            x0 = np.broadcast_to(x0, (n, self.state_dim))
        if x0.shape != (n, self.state_dim) or not np.isfinite(x0).all():
            raise ValueError(f"initial_state: expected finite ({self.state_dim},) or ({n}, {self.state_dim}), "
                             f"got shape {np.shape(initial_state)}")
        return x0

    def generator(self):
        """The training generator of a time-dependent model (compiled rollout, or the
        ensemble's)."""
        from ..training import EnsembleTrajectoryGenerator, TrajectoryGenerator
        if self.is_ensemble:
            return EnsembleTrajectoryGenerator(self.policy, self.dynamics, self.initial_state, self.n_steps)
        return TrajectoryGenerator(self.policy, self.dynamics, self.initial_state, self.n_steps)

    def _sample_time_dependent(self, n, params, generator, deterministic, x0, context):
        if context is not None:
            raise ValueError("context: a time_feedback model takes no context")
        gen = self.generator()
        L = self.dynamics.n_members if self.is_ensemble else 1
        if self.is_ensemble and params.force_noise_std > 0:
            raise ValueError("force_noise_std: a refined model's members carry their own learned force "
                             "noise; sample it with force_noise_std=0")
        M = -(-n // L)
        noise = gen.noise(L, M, generator)
        if deterministic:
            for part in (noise.initial, noise.policy, noise.force):
                part.zero_()
        if x0 is not None:  # member-interleaved order, as the samples are returned
            x0 = np.resize(x0, (M * L, x0.shape[1])).reshape(M, L, -1).transpose(1, 0, 2).reshape(M * L, -1)
        with torch.no_grad():
            states, controls = _split(gen, gen.rollout_time_major([params] * L, noise, x0), L)
        # (L, M, T, ·) → member-interleaved (M·L, T, ·), first n.
        pick = lambda a: np.ascontiguousarray(a.transpose(1, 0, 2, 3).reshape((M * L,) + a.shape[2:])[:n])
        return pick(states), pick(controls)

    def _sample_time_independent(self, n, params, generator, deterministic, x0, context):
        from ..training import rollout_time_independent
        contexts = self._contexts(context, n)
        if x0 is None:
            z = torch.randn((1, n, self.state_dim), generator=generator, dtype=torch.float64)
            if deterministic:
                z.zero_()
            if self.context_dim and context is None:
                # Each demo's start with its own object pose (the start depends on the pose), plus
                # the environment's initial-position noise.
                x0 = self.demos.state[np.arange(n) % self.demos.n_demos, 0].copy()
                x0[:, :self.control_dim] += params.init_position_noise_std * z[0, :, :self.control_dim].numpy()
            else:
                x0 = self.initial_state.sample(z, [params.init_position_noise_std])[0]
        with torch.no_grad():
            states, controls = rollout_time_independent(
                self.policy, self.dynamics, torch.as_tensor(np.array(x0, float)), self.n_steps, contexts,
                noise_scale=0.0 if deterministic else 1.0, generator=generator,
                force_noise_std=0.0 if deterministic else params.force_noise_std)
        return (np.ascontiguousarray(states.numpy().transpose(1, 0, 2)),
                np.ascontiguousarray(controls.numpy().transpose(1, 0, 2)))

    def _contexts(self, context, n: int):
        if not self.context_dim:
            if context is not None:
                raise ValueError("context: this model's policy takes no context")
            return None
        if context is None:
            if self.demos.context is None:
                raise ValueError("context: give the object pose (the demos have no contexts)")
            return self.demos.context[np.arange(n) % self.demos.n_demos]
        try:
            c = np.asarray(context, float)
        except (TypeError, ValueError):
            raise ValueError(f"context: expected numbers, got {context!r}") from None
        if c.shape == (self.context_dim,):
            c = np.broadcast_to(c, (n, self.context_dim))
        if c.shape != (n, self.context_dim) or not np.isfinite(c).all():
            raise ValueError(f"context: expected finite ({self.context_dim},) or ({n}, {self.context_dim}), "
                             f"got shape {np.shape(context)}")
        return np.ascontiguousarray(c)

    # Evaluation ----------------------------------------------------------------------------
    def evaluate(self, environments=None, n_samples: int = 20, seed: int = 1) -> dict:
        """MSE of means and Bhattacharyya distance between the demos' states and samples in each
        test environment (default: the paper's three, TEST_ENVIRONMENTS: theta1 nominal, theta2
        a 10 N force noise, theta3 a 3.5 cm initial-position noise; {name: DynamicsParameters}),
        with the number of diverged samples where some left the finite range. The BD compares
        Gaussians per step: it needs about ten samples or more to mean anything."""
        from ..metrics import evaluate_in_environments
        environments = environments or TEST_ENVIRONMENTS
        if not isinstance(environments, dict) or not all(isinstance(p, DynamicsParameters)
                                                         for p in environments.values()):
            raise ValueError("environments: expected {name: DynamicsParameters}")
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 2:
            raise ValueError(f"n_samples: expected an integer ≥ 2 (the BD fits a Gaussian per step), got {n_samples!r}")
        skipped = {}
        if self.is_ensemble:  # its members carry their own learned force noise
            skipped = {k: {"skipped": "a refined model's members carry their own learned force noise"}
                       for k, p in environments.items() if p.force_noise_std > 0}
            environments = {k: p for k, p in environments.items() if k not in skipped}

        def sample(params, m, s):
            states, _ = self.sample(m, s, force_noise_std=params.force_noise_std,
                                    init_position_noise_std=params.init_position_noise_std)
            return states
        return {**evaluate_in_environments(sample, self.demos, environments, n_samples, seed), **skipped}

    def gain_bounds_report(self) -> dict | None:
        """For eq.-15 policies: the gain bounds and, per axis, the fraction of steps on which
        each gain sits at ≥ 95 % of its bound (a bound active on most steps limits the fit)."""
        if not isinstance(self.policy, TimeFeedbackPolicy):
            return None
        with torch.no_grad():
            kp, kv, *_ = self.policy.terms(self.policy.step_phase(self.n_steps))
        p = self.policy
        return {"kp_max": p.kp_max, "kv_max": p.kv_max,
                "kp_at_bound_fraction": (kp >= 0.95 * p.kp_max).double().mean(0).tolist(),
                "kv_at_bound_fraction": (kv >= 0.95 * p.kv_max).double().mean(0).tolist()}

    # Files ---------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """One versioned file (weights, structure, demos, q_data, config, history; checksummed),
        written atomically; `gamp_drake.load` reads it back without running code."""
        payload = {
            "policy": module_spec(self.policy), "dynamics": dynamics_spec(self.dynamics),
            "initial_state": self.initial_state.to_dict(),
            "parameter_distribution": self.parameter_distribution.to_dict(),
            "demos": {"state": self.demos.state, "control": self.demos.control, "dt": self.demos.dt,
                      "context": self.demos.context, "name": self.demos.name,
                      "metadata": {str(k): str(v) for k, v in self.demos.metadata.items()}},
            "q_data": _q_data_spec(self.q_data), "config": self.config, "history": self.history}
        return write_artifact(path, MODEL_KIND, payload)

    @classmethod
    def load(cls, path) -> "GampModel":
        data = read_artifact(path, MODEL_KIND)
        try:
            demos = to_numpy(data["demos"])
            return cls(policy=policy_from_spec(data["policy"]), dynamics=dynamics_from_spec(data["dynamics"]),
                       initial_state=GaussianInitialState.from_dict(to_numpy(data["initial_state"])),
                       parameter_distribution=distribution_from_dict(data["parameter_distribution"]),
                       demos=Demonstrations(demos["state"], demos["control"], float(demos["dt"]),
                                            demos["context"], demos["name"], dict(demos.get("metadata", {}))),
                       q_data=_q_data_from_spec(data["q_data"]), config=data["config"],
                       history=to_numpy(data["history"]))
        except (KeyError, TypeError, RuntimeError, ValueError, AttributeError) as exc:
            raise ValueError(f"{path}: incomplete or inconsistent model file ({type(exc).__name__}: {exc})") from None

    def copy(self) -> "GampModel":
        return copy.deepcopy(self)


def load(path) -> GampModel:
    """Read a model written by GampModel.save (or `gamp-drake train`)."""
    return GampModel.load(path)


def _split(gen, trajectory, L):
    from ..dynamics import batch_major, split_trajectory
    states, controls = split_trajectory(trajectory, gen.dynamics.state_dim)
    return batch_major(states, L).numpy(), batch_major(controls, L).numpy()


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: expected an integer ≥ 1, got {value!r}")
    return int(value)


def _q_data_spec(q_data):
    if q_data is None:
        return None
    if isinstance(q_data, TimeGaussian):
        return {"kind": "TimeGaussian", "state": q_data.state_dict()}
    return {"kind": "BatchedGMM", "models": [{"log_weights": m.log_weights, "means": m.means,
                                              "covs": m.covs, "reg": m.reg} for m in q_data]}


def _q_data_from_spec(spec):
    if spec is None:
        return None
    spec = to_numpy(spec)
    if spec["kind"] == "TimeGaussian":
        return TimeGaussian.from_state_dict(spec["state"])
    return [BatchedGMM(m["log_weights"], m["means"], m["covs"], m["reg"]) for m in spec["models"]]
