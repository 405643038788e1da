"""The user's own workflow behind `gamp-drake import / train / simulate / refine`: thin callers of
the public API that write files people open (models, JSON summaries, plots, Meshcat HTML)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

import gamp_drake as gd
from gamp_drake.data import (LASA_SCALE, LETTERS_DT, LETTERS_SCALE, executions_to_demonstrations, letters_in_plane,
                             load_lasa, load_letter_file)
from gamp_drake.metrics import distribution_metrics
from gamp_drake.primitives.plots import plot_loss, plot_samples
from gamp_drake.primitives.serialization import check_output_file
from gamp_drake.systems.executions import ExecutionSetup, execute, panda_executor
from gamp_drake.systems.hardware import reference_tip_position
from gamp_drake.systems.simulation import PointMassRunner, point_mass_executor, record_point_mass
from gamp_drake.systems.visualization import draw_trace, export_html

from .common import write_json

#: `--plane panda`: 2-D shapes drawn by the Panda's pen tip in a horizontal plane 5 cm above the
#: table, at half the letters' scale (as panda-draw).
PANDA_PLANE_HEIGHT = 0.05
PANDA_PLANE_SCALE = 0.5
PANDA_MASS = 3.0


# import ------------------------------------------------------------------------------------
def import_demonstrations(*, mat=None, lasa=None, npy=None, csv_files=None, dt=None, scale=None,
                          n_steps: int = 200, plane: str | None = None, mass: float | None = None,
                          name: str | None = None, context=None) -> gd.Demonstrations:
    """Demonstrations from one source: a PbDlib `.mat` letter (positions × `scale`, required:
    PbDlib files carry no unit), a LASA shape name (resampled to n_steps; `scale` default 0.01),
    a `.npy` array of positions (n_demos, n_steps, d) or `.csv` files of one demo each (rows:
    steps, columns: coordinates; a header row is skipped), both with `dt` given. plane="panda"
    places 2-D positions in the Panda's drawing plane (3-D, metres, PANDA_MASS kg controls).
    context: a .npy file of one context vector per demo (n_demos, c), e.g. the object pose
    [position (d), row-major rotation (d × d)] that a product policy adapts to."""
    sources = [s for s in (mat, lasa, npy, csv_files) if s]
    if len(sources) != 1:
        raise ValueError("source: give exactly one of --mat, --lasa, --npy, --csv")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"--scale: expected a finite number > 0, got {scale}")
    if dt is not None and not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"--dt: expected a finite number of seconds > 0, got {dt}")
    if n_steps < 3:
        raise ValueError(f"--n-steps: expected ≥ 3, got {n_steps}")
    if mass is not None and not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"--mass: expected a finite number of kg > 0, got {mass}")
    if mat:
        if scale is None:
            raise ValueError("scale: PbDlib .mat positions have no unit; give --scale (the paper's letters: "
                             f"{LETTERS_SCALE:.6g}, i.e. 1/30)")
        demos = load_letter_file(mat, scale=float(scale), dt=LETTERS_DT if dt is None else float(dt))
    elif lasa:
        demos = load_lasa([lasa], n_steps=n_steps, dt=LETTERS_DT if dt is None else float(dt),
                          scale=LASA_SCALE if scale is None else float(scale))[lasa]
    else:
        if dt is None:
            raise ValueError("dt: give the time step of the positions (--dt seconds)")
        positions = _load_npy(npy) if npy else np.stack(_load_csv_files(csv_files))
        positions = positions * (1.0 if scale is None else float(scale))
        source = npy or ",".join(map(str, csv_files))
        demos = gd.Demonstrations.from_positions(positions, dt, name=name or Path(str(source).split(",")[0]).stem,
                                                 metadata={"source": str(source)})
    if plane == "panda":
        tip = reference_tip_position()
        demos = letters_in_plane(demos, tip + np.array([0.0, 0.0, PANDA_PLANE_HEIGHT]), scale=PANDA_PLANE_SCALE,
                                 mass=PANDA_MASS if mass is None else mass, name=name or f"{demos.name}_panda")
    elif plane is not None:
        raise ValueError(f"plane: expected 'panda' or none, got {plane!r}")
    else:
        demos = demos.with_mass(1.0 if mass is None else mass)
    if context is not None:
        contexts = np.load(context, allow_pickle=False) if Path(context).is_file() else None
        if contexts is None:
            raise FileNotFoundError(f"{context}: no such file")
        if contexts.ndim != 2 or contexts.shape[0] != demos.n_demos:
            raise ValueError(f"{context}: expected one context per demo, shape ({demos.n_demos}, c), got "
                             f"{contexts.shape}")
        demos = gd.Demonstrations(demos.state, demos.control, demos.dt, contexts, demos.name, demos.metadata)
    return demos


def _load_npy(path) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"{path}: not a .npy array ({exc})") from None
    if not isinstance(arr, np.ndarray):
        arr.close()
        raise ValueError(f"{path}: a .npz archive, not a .npy array (for a gamp_drake .npz, use it directly)")
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{path}: expected real numbers, got dtype {arr.dtype}")
    if not np.isfinite(arr).all():
        i, t, k = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{path}: non-finite value at demo {i}, step {t}, coordinate {k}")
    if arr.ndim != 3:
        raise ValueError(f"{path}: expected positions (n_demos, n_steps, d), got shape {arr.shape}")
    return arr


def _load_csv_files(paths) -> list[np.ndarray]:
    demos = []
    for path in map(Path, paths):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file")
        try:
            with open(path, newline="", encoding="utf-8-sig") as f:  # -sig: a BOM is not data
                rows = [r for r in csv.reader(f) if r]
        except (UnicodeDecodeError, csv.Error) as exc:
            raise ValueError(f"{path}: not a text .csv file ({exc})") from None
        if not rows:
            raise ValueError(f"{path}: empty")
        try:
            float(rows[0][0])
        except (ValueError, IndexError):
            rows = rows[1:]  # a header
        try:
            arr = np.array([[float(v) for v in r] for r in rows])
        except ValueError as exc:
            raise ValueError(f"{path}: non-numeric value ({exc})") from None
        if arr.ndim != 2 or len(arr) < 3:
            raise ValueError(f"{path}: expected ≥ 3 rows of the same number of coordinates, got {arr.shape}")
        if not np.isfinite(arr).all():
            r, c = np.argwhere(~np.isfinite(arr))[0]
            raise ValueError(f"{path}: non-finite value in data row {r + 1}, column {c + 1}")
        demos.append(arr)
    if len({d.shape for d in demos}) > 1:
        raise ValueError(f"csv: the demos differ in shape {sorted({d.shape for d in demos})}; resample them "
                         "to a common number of steps")
    return demos


# train -------------------------------------------------------------------------------------
def train(demos_path, out, *, seconds=None, iterations=None, seed: int = 0, log=print, **options) -> dict:
    """gd.fit on a Demonstrations .npz; writes DIR/model.gamp, DIR/summary.json (iterations,
    training and set-up seconds, metrics against the demos in the three test environments, gain
    bounds), DIR/samples.png (demos under samples, nominal and θ2/θ3) and DIR/loss.png."""
    out = Path(out)
    for name in ("model.gamp", "summary.json", "samples.png", "loss.png"):
        check_output_file(out / name)
    demos = gd.Demonstrations.load(demos_path)
    model = gd.fit(demos, seconds=seconds, iterations=iterations, seed=seed, **options)
    model.save(out / "model.gamp")
    summary = model_summary(model)
    write_json(out / "summary.json", summary)
    environments = gd.TEST_ENVIRONMENTS
    samples = {env: model.sample(20, seed + 1, force_noise_std=p.force_noise_std,
                                 init_position_noise_std=p.init_position_noise_std)[0]
               for env, p in environments.items()}
    plot_samples(out / "samples.png", model.demos, samples, f"{demos.name}: demos (dark) and samples")
    plot_loss(out / "loss.png", model.history["loss"])
    h = model.history
    log(f"train: {demos.name} ({model.kind}): {h['iterations']} iterations in {h['train_seconds']:.1f} s "
        f"(set-up {h['setup_seconds']:.1f} s); BD " +
        ", ".join(f"{e} {m['bd']:.3f}" for e, m in summary["metrics"].items()) + f"; wrote {out}")
    return summary


def model_summary(model) -> dict:
    h = model.history
    return {"kind": model.kind, "demos": model.demos.name, "n_demos": model.demos.n_demos,
            "n_steps": model.n_steps, "dt": model.dt, "iterations": h.get("iterations"),
            "train_seconds": h.get("train_seconds"), "setup_seconds": h.get("setup_seconds"),
            "imitation": h.get("imitation"), "gain_bounds": h.get("gain_bounds"),
            "metrics": model.evaluate(), "config": model.config}


# simulate ----------------------------------------------------------------------------------
def simulate(model_path, out, *, robot: str = "pointmass", executions: int = 5, seed: int = 0,
             deterministic: bool = False, mass: float | None = None, meshcat: bool = False,
             log=print, executor=None) -> dict:
    """Run a model in a Drake diagram: a point mass (its LinearSystem under the policy's
    add_policy) or the hardware-equivalent Panda (the runs after the recorded one on `executor`,
    default a local pool of 2 processes); writes DIR/simulation.html (a self-contained
    Meshcat recording, camera on the task), DIR/executions.npz and DIR/simulation.json. With
    meshcat=True the live Meshcat URL is printed before the runs."""
    from pydrake.geometry import Meshcat
    from gamp_drake.primitives.fit import check_seed
    out = Path(out)
    for name in ("simulation.html", "executions.npz", "simulation.json"):
        check_output_file(out / name)
    if isinstance(executions, bool) or not isinstance(executions, int) or executions < 1:
        raise ValueError(f"--executions: expected an integer ≥ 1, got {executions!r}")
    check_seed(seed, "--seed")
    if mass is not None and not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"--mass: expected a finite number of kg > 0, got {mass}")
    if robot not in ("pointmass", "panda"):
        raise ValueError(f"robot: expected 'pointmass' or 'panda', got {robot!r}")
    model = gd.load(model_path)
    viewer = Meshcat()
    if meshcat:
        log(f"simulate: Meshcat at {viewer.web_url()}")
    if robot == "pointmass":
        starts = model.sample(executions, seed, deterministic=deterministic)[0][:, 0]
        if model.context_dim:  # run i at demo i's object pose (in turn), from that demo's start
            contexts = model.demos.context[np.arange(executions) % model.demos.n_demos]
            records = [PointMassRunner(model, mass, deterministic, c).run(seed + i, x0)
                       for i, (x0, c) in enumerate(zip(starts, contexts))]
        else:
            runner = PointMassRunner(model, mass, deterministic=deterministic)
            records = [runner.run(seed + i, x0) for i, x0 in enumerate(starts)]
        record_point_mass(viewer, model.demos, records, model.dt)
    else:
        if model.control_dim != 3:
            raise ValueError(f"robot: the Panda executes 3-D pen-tip force policies; this model is "
                             f"{model.control_dim}-D (import with --plane panda)")
        setup = ExecutionSetup()
        first, _ = execute(model.policy, model.demos.state[0, 0, :3], seed, setup, meshcat=viewer)
        records = [first] + (panda_executor(setup, executor)(model, executions - 1, seed + 1) if executions > 1 else [])
        for i, demo in enumerate(model.demos.positions):
            draw_trace(viewer, f"demos/{i}", demo, rgba=(0.55, 0.55, 0.55, 1.0), width=2.0)
        for i, record in enumerate(records[1:]):
            if len(record.state):
                draw_trace(viewer, f"executions/{i}", record.state[:, :3], rgba=(0.9, 0.5, 0.2, 0.7), width=1.5)
        draw_trace(viewer, "pen", first.state[:, :3])
        # The point-mass scene frames its camera itself (record_point_mass); here: the pen's task.
        viewer_frame = np.concatenate([model.demos.positions.reshape(-1, 3)] +
                                      [r.state[:, :3] for r in records if len(r.state)])
    html = export_html(viewer, out / "simulation.html", frame=viewer_frame if robot == "panda" else None)
    good = [r for r in records if r.stopped is None and len(r.state) >= model.n_steps]
    files, real = {"html": html.name}, None
    if len(good) >= 2:
        finished = executions_to_demonstrations(good, name="executions")
        finished.save(out / "executions.npz")
        files["executions"] = "executions.npz"
        real = distribution_metrics(model.demos.state, finished.state)
    summary = {"robot": robot, "n_executions": len(records), "n_used": len(good),
               "stopped": [r.stopped for r in records if r.stopped is not None], "real": real, "files": files}
    write_json(out / "simulation.json", summary)
    log(f"simulate: {robot}, {len(good)} of {len(records)} executions finished" +
        (f", BD to the demos {real['bd']:.3f}" if real else "") + f"; wrote {html}")
    return summary



# refine ------------------------------------------------------------------------------------
def refine(model_path, out, *, robot: str = "panda", iterations: int = 1, executions: int = 10, seed: int = 0,
           mass: float | None = None, progress: bool = True, log=print, executor=None, **options) -> dict:
    """gd.refine against the Panda (hardware-equivalent diagram; its executions on `executor`,
    default a local pool of 2 processes) or a Drake point mass of `mass` kg; writes DIR/model.gamp (the refined model), DIR/refine.json (the report) and
    DIR/refine.png (the demos under the first and the refined policy's executions)."""
    out = Path(out)
    for name in ("model.gamp", "refine.json", "refine.png"):
        check_output_file(out / name)
    if (out / "model.gamp").resolve() == Path(model_path).resolve():
        raise ValueError(f"--out: {out} holds the input model; give another folder for the refined one")
    if mass is not None and not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"--mass: expected a finite number of kg > 0, got {mass}")
    model = gd.load(model_path)
    if robot == "panda":
        execute_fn = panda_executor(executor=executor)
    elif robot == "pointmass":
        execute_fn = point_mass_executor(mass)
    else:
        raise ValueError(f"robot: expected 'panda' or 'pointmass', got {robot!r}")
    kept = {}

    def remember(model_, n, seed_):
        records = execute_fn(model_, n, seed_)
        kept.setdefault("first", records)
        kept["last"] = records
        return records
    refined, report = gd.refine(model, remember, iterations=iterations, executions=executions, seed=seed,
                                progress=progress, **options)
    panels = {}
    for label, key in (("first policy", "first"), ("refined policy", "last")):
        good = [r.state[:model.n_steps] for r in kept[key] if r.stopped is None and len(r.state) >= model.n_steps]
        if good:
            panels[f"{label} ({len(good)} of {len(kept[key])} finished)"] = np.stack(good)
    if panels:
        plot_samples(out / "refine.png", model.demos, panels, "executions (colour) over the demos (dark)")
    refined.save(out / "model.gamp")
    write_json(out / "refine.json", {"robot": robot, "real_mass": mass if robot == "pointmass" else None,
                                      "model": str(model_path), **report})
    first = report["iterations"][0].get("real")
    final = report["final"].get("real")
    log(f"refine: {robot}, {iterations} iteration(s): executions' BD to the demos "
        f"{first['bd'] if first else float('nan'):.3f} (first policy) → "
        f"{final['bd'] if final else float('nan'):.3f} (refined); wrote {out}")
    return report
