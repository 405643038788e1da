"""`gamp-drake panda-demo`: the Panda draws a letter on the table with a scripted policy."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..data import atomic_write, default_data_dir, lasa_names, load_lasa, load_letters
from ..systems.hardware import (build_hardware_diagram, executions_to_demonstrations,
                                reference_tip_position, run_hardware, run_hardware_many, scripted_letter_policy)
from ..systems.visualization import diagram_picture, draw_trace, export_html


@dataclass
class PandaDemoConfig:
    letter: str = "GShape"            # a LASA shape, or a letter with data_dir
    data_dir: str | None = None
    scale: float = 0.5                # letters at the paper's scale are ±0.35 m: halve them
    duration: float = 2.0
    contact: str = "point"
    seed: int = 0
    executions: int = 2


def run_panda_demo(config: PandaDemoConfig, out, log=print, executor=None) -> dict:
    """The first execution is recorded in Meshcat here; the others run on `executor`
    (gamp_drake.parallel; default a local pool of 2 processes)."""
    from pydrake.geometry import Meshcat
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = config.data_dir or default_data_dir()
    if data_dir is not None and len(config.letter) == 1:
        demos = load_letters(data_dir, config.letter)[config.letter]
    else:
        try:
            demos = load_lasa([config.letter])[config.letter]
        except FileNotFoundError:
            where = f"a PbDlib letter (one character) in {data_dir} nor " if data_dir is not None else ""
            raise FileNotFoundError(f"letter: {config.letter!r} is neither {where}a LASA shape "
                                    f"(LASA: {', '.join(lasa_names())})") from None
    path = demos.positions.mean(0) * config.scale
    path = path - path[0]  # start where the pen rests
    tip = reference_tip_position()
    policy, target = scripted_letter_policy(path, demos.dt, tip, tip[2])
    meshcat = Meshcat()
    hw = build_hardware_diagram(policy, demos.time_span, contact=config.contact, meshcat=meshcat)
    records = [run_hardware(hw, config.duration, seed=config.seed, record=True)]
    records += run_hardware_many(policy, config.seed + np.arange(1, config.executions), config.duration,
                                 policy_duration=demos.time_span, contact=config.contact, executor=executor)
    draw_trace(meshcat, "reference", target, rgba=(0.6, 0.6, 0.6, 1.0))
    draw_trace(meshcat, "pen", records[0].state[:, :3])
    html = export_html(meshcat, out / "panda_demo.html", frame=np.vstack([target, records[0].state[:, :3]]))
    picture = diagram_picture(hw.diagram, out / "diagram")
    executions = executions_to_demonstrations(records)
    executions.save(out / "executions.npz")
    _plot_trace(out / "pen_trace.png", target, records[0].state)
    err = np.linalg.norm(records[0].state[:, :2] - target[:len(records[0].state), :2], axis=1)
    summary = {"config": asdict(config), "realtime_factor": [r.realtime_factor for r in records],
               "tracking_error_mean_m": float(err.mean()), "tracking_error_max_m": float(err.max()),
               "files": {"html": html.name, "diagram": picture.name, "record": "executions.npz",
                         "trace_plot": "pen_trace.png"}}
    text = json.dumps(summary, indent=2).encode()
    atomic_write(out / "summary.json", lambda f: f.write(text))
    log(f"panda-demo: {config.letter}, RTF {summary['realtime_factor'][0]:.2f}, tracking error "
        f"{summary['tracking_error_mean_m'] * 100:.1f} cm mean; wrote {out}")
    return summary


def _plot_trace(path, target, state):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(target[:, 0], target[:, 1], color="0.5", lw=2, label="reference letter")
    ax.plot(state[:, 0], state[:, 1], color="tab:blue", lw=1.2, label="pen trace")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
