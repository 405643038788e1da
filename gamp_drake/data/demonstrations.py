"""The demonstrations type: time-aligned states and controls, with a versioned on-disk format."""

from __future__ import annotations

import glob
import json
import os
import stat
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1
#: The largest |value| accepted in states and controls (SI units: a robot's positions are metres,
#: its forces newtons); larger values are a unit mistake, and the fits lose precision on them.
MAX_MAGNITUDE = 1e6


class DemonstrationsError(ValueError):
    """Bad demonstration data; the message names the field and what was expected."""


@dataclass(frozen=True)
class Demonstrations:
    """Time-aligned demonstrations.

    state:   (n_demos, n_steps, state_dim) array, ξ_t. For double-integrator tasks ξ = [x, ẋ].
    control: (n_demos, n_steps, control_dim) array, u_t (forces for unit mass = accelerations).
    dt:      time step in seconds (> 0).
    context: optional (n_demos, context_dim) array, e.g. an object pose per demonstration.
    name:    a label (letter, task name).
    """

    state: np.ndarray
    control: np.ndarray
    dt: float
    context: np.ndarray | None = None
    name: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "state", _as_float_array(self.state, "state"))
        object.__setattr__(self, "control", _as_float_array(self.control, "control"))
        if self.context is not None:
            object.__setattr__(self, "context", _as_float_array(self.context, "context"))
        if not isinstance(self.name, str):
            raise DemonstrationsError(f"name: expected a string, got {type(self.name).__name__}")
        if not isinstance(self.metadata, dict) or not all(isinstance(k, str) for k in self.metadata):
            raise DemonstrationsError("metadata: expected a dictionary with string keys")
        validate(self)

    # Shapes -------------------------------------------------------------------------------
    def step_context(self):
        """The context repeated over the steps (n_demos, n_steps, c) as a read-only view, or
        None: what a time-independent policy or a task map sees at every step of a demo."""
        if self.context is None:
            return None
        return np.broadcast_to(self.context[:, None], (self.n_demos, self.n_steps, self.context.shape[1]))

    @property
    def n_demos(self) -> int:
        return self.state.shape[0]

    @property
    def n_steps(self) -> int:
        return self.state.shape[1]

    @property
    def state_dim(self) -> int:
        return self.state.shape[2]

    @property
    def control_dim(self) -> int:
        return self.control.shape[2]

    @property
    def duration(self) -> float:
        return self.dt * self.n_steps

    @property
    def time_span(self) -> float:
        """Time from the first to the last step, (n_steps − 1) · dt: step k is at phase
        k / (n_steps − 1) = t_k / time_span."""
        return self.dt * (self.n_steps - 1)

    # Double-integrator views --------------------------------------------------------------
    @property
    def velocity_commanded(self) -> bool:
        """Demonstrations of a point commanded in velocity (state x, control ẋ)."""
        return self.metadata.get("control") == "velocity"

    @property
    def positions(self) -> np.ndarray:
        """(n_demos, n_steps, d) positions: the first half of ξ = [x, ẋ] (all of ξ = x for
        velocity-commanded demonstrations)."""
        return self.state if self.velocity_commanded else self.state[..., : self._half()]

    @property
    def velocities(self) -> np.ndarray:
        return self.control if self.velocity_commanded else self.state[..., self._half():]

    def velocity_control(self) -> "Demonstrations":
        """The demonstrations of a point commanded in velocity (paper, eqs. 13–14): state x,
        control u_t = (x_{t+1} − x_t) / dt (the last step repeats the one before), which the
        simple integrator x_{t+1} = x_t + dt u_t replays exactly. Metadata "control": "velocity"."""
        if self.velocity_commanded:
            return self
        x = self.positions
        u = np.diff(x, axis=1) / self.dt
        u = np.concatenate([u, u[:, -1:]], axis=1)
        return Demonstrations(x.copy(), u, self.dt, self.context, self.name, {**self.metadata, "control": "velocity"})

    def _half(self) -> int:
        if self.state_dim % 2:
            raise DemonstrationsError(
                f"state: positions/velocities need ξ = [x, ẋ] with an even width, got {self.state_dim}")
        return self.state_dim // 2

    @classmethod
    def from_positions(cls, positions, dt, *, velocities=None, accelerations=None, mass=1.0,
                       context=None, name="", metadata=None) -> "Demonstrations":
        """Build ξ = [x, ẋ] and u = mass · ẍ from positions (n_demos, n_steps, d).

        Missing velocities and accelerations are the time gradients (second-order central
        differences) of positions and velocities.
        """
        positions = _as_float_array(positions, "positions")
        if positions.ndim != 3:
            raise DemonstrationsError(
                f"positions: expected shape (n_demos, n_steps, d), got {positions.shape}")
        _check_dt(dt)
        if positions.shape[1] < 3:
            raise DemonstrationsError(f"positions: need at least 3 time steps, got {positions.shape[1]}")
        if velocities is None:
            velocities = np.gradient(positions, dt, axis=1)
        if accelerations is None:
            accelerations = np.gradient(np.asarray(velocities, float), dt, axis=1)
        velocities = _as_float_array(velocities, "velocities")
        accelerations = _as_float_array(accelerations, "accelerations")
        for label, arr in (("velocities", velocities), ("accelerations", accelerations)):
            if arr.shape != positions.shape:
                raise DemonstrationsError(
                    f"{label}: expected the shape of positions {positions.shape}, got {arr.shape}")
        return cls(state=np.concatenate([positions, velocities], axis=-1),
                   control=mass * accelerations, dt=float(dt), context=context, name=name,
                   metadata={**dict(metadata or {}), "mass": float(mass)})

    def with_mass(self, mass: float) -> "Demonstrations":
        """The same demonstrations with controls for a point mass of `mass` (metadata "mass":
        the mass the controls were computed for, 1 if not recorded)."""
        if isinstance(mass, bool) or not np.isfinite(mass) or mass <= 0:
            raise DemonstrationsError(f"mass: expected a positive number, got {mass!r}")
        old = float(self.metadata.get("mass", 1.0))
        if float(mass) == old:
            return self
        return Demonstrations(self.state, self.control * (float(mass) / old), self.dt, self.context,
                              self.name, {**self.metadata, "mass": float(mass)})

    def subset(self, index) -> "Demonstrations":
        index = np.asarray(index)
        return Demonstrations(self.state[index], self.control[index], self.dt,
                              None if self.context is None else self.context[index],
                              self.name, dict(self.metadata))

    # Persistence --------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write a versioned .npz atomically (a failed write leaves an existing file intact)."""
        path = Path(path)
        arrays = dict(format_version=np.int64(FORMAT_VERSION), state=self.state,
                      control=self.control, dt=np.float64(self.dt), name=np.str_(self.name),
                      # numpy's strings drop trailing NULs; JSON's escapes keep every character
                      name_json=np.str_(json.dumps(self.name)),
                      metadata_json=np.str_(json.dumps(self.metadata, default=str)))
        if self.context is not None:
            arrays["context"] = self.context

        def write(f):
            np.savez(f, **arrays)
        atomic_write(path, write, suffix=".npz")
        return path

    @classmethod
    def load(cls, path) -> "Demonstrations":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"demonstrations file not found: {path}")
        try:
            return cls._load(path)
        except DemonstrationsError:
            raise
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            raise DemonstrationsError(f"{path}: not a readable gamp_drake .npz ({type(exc).__name__}: {exc})") from None

    @classmethod
    def _load(cls, path: Path) -> "Demonstrations":
        with np.load(path, allow_pickle=False) as f:
            if "format_version" not in f:
                raise DemonstrationsError(f"format_version: missing in {path}; not a gamp_drake file")
            version = int(f["format_version"])
            if version != FORMAT_VERSION:
                raise DemonstrationsError(
                    f"format_version: {path} has version {version}, this gamp_drake reads "
                    f"version {FORMAT_VERSION}")
            for key in ("state", "control", "dt"):
                if key not in f:
                    raise DemonstrationsError(f"{key}: missing in {path}")
            if "metadata_json" in f:
                metadata = json.loads(str(f["metadata_json"]))
                if not isinstance(metadata, dict):
                    raise DemonstrationsError(f"metadata_json: {path} holds no dictionary")
            elif "metadata_keys" in f:  # files written before the typed metadata
                keys, values = f["metadata_keys"].tolist(), f["metadata_values"].tolist()
                if len(keys) != len(values):
                    raise DemonstrationsError(f"metadata_keys: {path} has {len(keys)} keys and {len(values)} values")
                metadata = dict(zip(keys, values))
            else:
                metadata = {}
            if "name_json" in f:
                name = json.loads(str(f["name_json"]))
            else:  # files written before the JSON name
                name = str(f["name"]) if "name" in f else ""
            return cls(state=f["state"], control=f["control"], dt=float(f["dt"]),
                       context=f["context"] if "context" in f else None, name=name, metadata=metadata)


def atomic_write(path: Path, write, suffix: str = "") -> None:
    """Write through a temporary file in the same folder, then rename over `path`.

    `write` gets a binary file object. If it raises, the old file is untouched; if the process is
    killed, `path` is the old or the new complete file, and the next write to `path` removes the
    killed write's temporary file (one writer per path). Only a new name or an existing regular
    file is written: never a device, FIFO, folder or symlink.
    """
    path = refuse_non_regular(Path(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}."
    for stale in path.parent.glob(f"{glob.escape(prefix)}*.tmp"):  # left by a killed write
        try:
            stale.unlink()
        except OSError:
            pass
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=suffix + ".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def refuse_non_regular(path: Path) -> Path:
    """`path` unless it exists as something other than a regular file (a device, FIFO, folder or
    symlink), which no writer here replaces."""
    if path.is_symlink() or (path.exists() and not stat.S_ISREG(os.stat(path).st_mode)):
        raise ValueError(f"{path}: exists and is not a regular file; refusing to write over it")
    return path


def validate(demos: Demonstrations) -> None:
    """Raise DemonstrationsError naming the first bad field."""
    state, control = demos.state, demos.control
    if state.ndim != 3:
        raise DemonstrationsError(
            f"state: expected rank 3 (n_demos, n_steps, state_dim), got shape {state.shape}")
    if control.ndim != 3:
        raise DemonstrationsError(
            f"control: expected rank 3 (n_demos, n_steps, control_dim), got shape {control.shape}")
    n, t, d = state.shape
    if n < 2:
        raise DemonstrationsError(f"state: need at least 2 demonstrations, got {n}")
    if t < 2:
        raise DemonstrationsError(f"state: need at least 2 time steps, got {t}")
    if d < 1 or control.shape[2] < 1:
        raise DemonstrationsError(
            f"state/control: widths must be ≥ 1, got state_dim={d}, control_dim={control.shape[2]}")
    if control.shape[:2] != (n, t):
        raise DemonstrationsError(
            f"control: expected (n_demos, n_steps) = ({n}, {t}) like state, got {control.shape[:2]}")
    for label, arr in (("state", state), ("control", control)):
        bad = ~np.isfinite(arr)
        if bad.any():
            demo, step, dim = np.argwhere(bad)[0]
            raise DemonstrationsError(
                f"{label}: non-finite value (NaN or inf) at demo {demo}, step {step}, dim {dim}")
        big = np.abs(arr) > MAX_MAGNITUDE
        if big.any():
            demo, step, dim = np.argwhere(big)[0]
            raise DemonstrationsError(
                f"{label}: |value| {abs(arr[demo, step, dim]):.3g} > {MAX_MAGNITUDE:g} at demo {demo}, step {step}, "
                f"dim {dim}; expected SI units (metres, m/s, newtons): rescale the data")
    _check_dt(demos.dt)
    if demos.context is not None:
        ctx = demos.context
        if ctx.ndim != 2 or ctx.shape[0] != n:
            raise DemonstrationsError(
                f"context: expected shape (n_demos={n}, context_dim), got {ctx.shape}")
        if not np.isfinite(ctx).all():
            raise DemonstrationsError("context: non-finite value (NaN or inf)")


def _check_dt(dt) -> None:
    if isinstance(dt, (bool, np.bool_)) or not isinstance(dt, (int, float, np.integer, np.floating)):
        raise DemonstrationsError(f"dt: expected a positive number of seconds, got {dt!r} ({type(dt).__name__})")
    value = float(dt)
    if not np.isfinite(value) or value <= 0:
        raise DemonstrationsError(f"dt: expected a positive number of seconds, got {dt!r}")


def _as_float_array(value, label: str) -> np.ndarray:
    if isinstance(value, (list, tuple)):
        lengths = {np.shape(v)[:1] for v in value}
        if len(lengths) > 1:
            raise DemonstrationsError(
                f"{label}: ragged demonstrations (lengths {sorted(l[0] for l in lengths if l)}); "
                "time-align or resample them to a common number of steps first")
    if np.iscomplexobj(value):
        raise DemonstrationsError(f"{label}: complex values; expected real numbers")
    raw = np.asarray(value) if not isinstance(value, np.ndarray) else value
    if raw.dtype.kind not in "biuf" and raw.dtype != object:
        raise DemonstrationsError(f"{label}: expected real numbers, got dtype {raw.dtype}")
    if raw.dtype.kind == "b":
        raise DemonstrationsError(f"{label}: expected real numbers, got booleans")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DemonstrationsError(f"{label}: not a numeric array ({exc})") from None
    return arr
