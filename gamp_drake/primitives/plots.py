"""Plots of a model: demonstrations against samples, and the training loss. The caller picks the
matplotlib backend (Agg in scripts and tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data import atomic_write


def draw_demos_and_samples(ax, demos, samples, coordinates=(0, 1), color="tab:red") -> None:
    """Samples' paths (translucent, below) and the demonstrations (dark, thin, on top, so they
    stay visible under many samples) in the plane of two position coordinates; 1-D tasks
    against time."""
    demo_pos = demos.positions
    if demo_pos.shape[-1] == 1:
        t = np.arange(demos.n_steps) * demos.dt
        for path in np.asarray(samples)[..., 0]:
            ax.plot(t, path, color=color, lw=0.7, alpha=0.45, zorder=1)
        for path in demo_pos[..., 0]:
            ax.plot(t, path, color="0.15", lw=0.9, zorder=3)
        return
    i, j = coordinates
    for path in np.asarray(samples):
        ax.plot(path[:, i], path[:, j], color=color, lw=0.7, alpha=0.45, zorder=1)
    for path in demo_pos:
        ax.plot(path[:, i], path[:, j], color="0.15", lw=0.9, zorder=3)
    ax.set_aspect("equal")


def frame_on_demos(ax, demos, coordinates=(0, 1), pad: float = 0.35) -> None:
    """Limits around the demonstrations (diverging samples leave the frame rather than shrink
    the demos)."""
    pos = demos.positions[..., list(coordinates)]
    low, high = pos.min(axis=(0, 1)), pos.max(axis=(0, 1))
    margin = pad * np.maximum(high - low, 1e-9)
    ax.set_xlim(low[0] - margin[0], high[0] + margin[0])
    ax.set_ylim(low[1] - margin[1], high[1] + margin[1])


def plot_samples(path, demos, samples: dict, title: str = "") -> Path:
    """One panel per entry of samples {label: states (n, T, n_ξ)}: samples over the demos."""
    import matplotlib.pyplot as plt
    labels = list(samples)
    fig, axes = plt.subplots(1, len(labels), figsize=(3.6 * len(labels), 3.6), squeeze=False)
    for ax, label in zip(axes[0], labels):
        draw_demos_and_samples(ax, demos, samples[label])
        if demos.positions.shape[-1] > 1:
            frame_on_demos(ax, demos)
        ax.set_title(label)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_loss(path, loss, title: str = "training loss") -> Path:
    """The generator loss per iteration, with a running mean."""
    import matplotlib.pyplot as plt
    loss = np.asarray(loss, float)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(loss, color="0.7", lw=0.8, label="per iteration")
    if len(loss) >= 10:
        w = max(len(loss) // 50, 5)
        ax.plot(np.arange(w - 1, len(loss)), np.convolve(loss, np.ones(w) / w, mode="valid"), color="tab:blue",
                lw=1.5, label=f"mean of {w}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("−log D_q (generator loss)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    import io
    import matplotlib.pyplot as plt
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=100, format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)
    atomic_write(Path(path), lambda f: f.write(buffer.getvalue()))
    return Path(path)
