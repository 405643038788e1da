"""Stochastic dynamics parameters θ_f and distributions p(θ_f) to draw them from (Algorithm 1)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np


@dataclass(frozen=True)
class DynamicsParameters:
    """θ_f of the double integrator: i.i.d. Gaussian noise on the applied force at every step
    (std, in N) and on the initial position (std, in m, added to p(ξ1)'s position covariance)."""

    force_noise_std: float = 0.0
    init_position_noise_std: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{f.name}: expected a finite value ≥ 0, got {value!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def per_axis_std(value, dim: int, field: str = "force_noise_std") -> np.ndarray:
    """A noise std given as one value for every axis or one per axis, as (dim,) (≥ 0, finite);
    the error names `field`."""
    sigma = np.asarray(value, float)
    if sigma.shape not in ((), (dim,)) or not np.all(np.isfinite(sigma) & (sigma >= 0)):
        raise ValueError(f"{field}: expected a value ≥ 0 or {dim} of them, got {value}")
    return np.broadcast_to(sigma, (dim,)).copy()


def stack_parameters(params) -> dict[str, np.ndarray]:
    """A list of DynamicsParameters → {field: (L,) array}, the batched form rollouts take."""
    params = list(params)
    return {f.name: np.array([getattr(p, f.name) for p in params], float)
            for f in fields(DynamicsParameters)}


class UniformParameterDistribution:
    """p(θ_f): each field independently uniform on [low, high].

    uniform_in="variance" draws each std s with s² ~ U[low², high²] instead: noise adds in
    variance, so this spreads the draws evenly in the quantity that sets the sample spread
    (under "std", E[s²] = (low² + low·high + high²)/3 sits below the midpoint of the range's
    variances and the policy is tuned towards the low-noise end).
    """

    def __init__(self, uniform_in: str = "std", **ranges):
        if uniform_in not in ("std", "variance"):
            raise ValueError(f"uniform_in: expected 'std' or 'variance', got {uniform_in!r}")
        self.uniform_in = uniform_in
        known = {f.name for f in fields(DynamicsParameters)}
        for name, (low, high) in ranges.items():
            if name not in known:
                raise ValueError(f"{name}: not a dynamics parameter (known: {sorted(known)})")
            if not (0 <= low <= high):
                raise ValueError(f"{name}: expected 0 ≤ low ≤ high, got ({low}, {high})")
        self.ranges = {k: (float(a), float(b)) for k, (a, b) in ranges.items()}

    def sample(self, n: int, rng: np.random.Generator) -> list[DynamicsParameters]:
        if self.uniform_in == "variance":
            draws = {k: np.sqrt(rng.uniform(a * a, b * b, size=n)) for k, (a, b) in self.ranges.items()}
        else:
            draws = {k: rng.uniform(a, b, size=n) for k, (a, b) in self.ranges.items()}
        return [DynamicsParameters(**{k: float(v[i]) for k, v in draws.items()}) for i in range(n)]

    def to_dict(self) -> dict:
        return {"kind": "uniform", "uniform_in": self.uniform_in,
                "ranges": {k: list(v) for k, v in self.ranges.items()}}


class FixedParameterSets:
    """A fixed list of θ_f (an ensemble). `sample(n)` returns the list in order when n equals its
    length, else n draws with replacement."""

    def __init__(self, sets):
        self.sets = [s if isinstance(s, DynamicsParameters) else DynamicsParameters(**s) for s in sets]
        if not self.sets:
            raise ValueError("sets: expected at least one DynamicsParameters")

    def sample(self, n: int, rng: np.random.Generator) -> list[DynamicsParameters]:
        if n == len(self.sets):
            return list(self.sets)
        return [self.sets[i] for i in rng.integers(0, len(self.sets), size=n)]

    def to_dict(self) -> dict:
        return {"kind": "fixed", "sets": [s.to_dict() for s in self.sets]}


def distribution_from_dict(data: dict):
    if data["kind"] == "uniform":
        return UniformParameterDistribution(data.get("uniform_in", "std"),
                                            **{k: tuple(v) for k, v in data["ranges"].items()})
    if data["kind"] == "fixed":
        return FixedParameterSets(data["sets"])
    raise ValueError(f"kind: unknown parameter distribution {data['kind']!r}")
