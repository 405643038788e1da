"""Flow-field plots of time-independent policies in several object poses (moving-object experiment)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..data.moving_object import N_PER_SITUATION
from ..training import rollout_time_independent


def plot_flow_fields(path, policies: dict, dynamics, train, test, rollouts: dict, title: str = "",
                     situations=(0, 1), grid: int = 10, flow_steps: int = 120) -> None:
    """Rows: the policies (dict name → policy); columns: training and testing situations. Each
    panel: the flow of the policy mean (grey: mean rollouts from a grid of rest states), the
    situation's demos (blue), the rollouts from the demos' initial states (red; rollouts[name] =
    (train positions, test positions), each (n, T, 2)), and the object frame (x axis red, y green)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    columns = [("train", train, s) for s in situations] + [("test", test, s) for s in situations]
    everything = np.concatenate([train.positions, test.positions]).reshape(-1, 2)
    lo, hi = everything.min(0), everything.max(0)
    pad = 0.15 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], grid), np.linspace(lo[1], hi[1], grid))
    starts = np.zeros((grid * grid, dynamics.state_dim))  # at rest (double integrator: zero velocity)
    starts[:, 0], starts[:, 1] = gx.ravel(), gy.ravel()
    fig, axes = plt.subplots(len(policies), len(columns), figsize=(3.2 * len(columns), 3.0 * len(policies)),
                             squeeze=False)
    for i, (name, policy) in enumerate(policies.items()):
        for j, (split, demos, s) in enumerate(columns):
            ax = axes[i, j]
            idx = slice(s * N_PER_SITUATION, (s + 1) * N_PER_SITUATION)
            context = demos.context[s * N_PER_SITUATION]
            with torch.no_grad():
                flow, _ = rollout_time_independent(policy, dynamics, starts, flow_steps,
                                                   np.broadcast_to(context, (len(starts), 6)), noise_scale=0.0)
            flow = flow.numpy()[..., :2]
            for k in range(flow.shape[1]):
                ax.plot(flow[:, k, 0], flow[:, k, 1], color="0.7", lw=0.6, zorder=1)
                ax.plot(flow[-1, k, 0], flow[-1, k, 1], ".", color="0.5", ms=2, zorder=1)
            for demo in demos.positions[idx]:
                ax.plot(demo[:, 0], demo[:, 1], color="tab:blue", lw=0.8, alpha=0.6, zorder=2)
            for r in rollouts[name][0 if split == "train" else 1][idx]:
                ax.plot(r[:, 0], r[:, 1], color="tab:red", lw=0.8, alpha=0.8, zorder=3)
            p, R = context[:2], context[2:].reshape(2, 2)
            for axis, color in ((R[:, 0], "red"), (R[:, 1], "green")):
                ax.annotate("", p + 0.12 * axis, p, arrowprops=dict(arrowstyle="->", color=color, lw=1.5), zorder=4)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"{split} situation {s}", fontsize=9)
            if j == 0:
                ax.set_ylabel(name)
    fig.suptitle(f"{title}: flow of the policy mean (grey), demos (blue), rollouts (red)", fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
