"""Faults and bad input: every case ends in an error that names the field or the path (or in a
counted, reported failure), in seconds; files are old or new and whole, never half-written;
opening a file runs no code."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import gamp_drake as gd
from gamp_drake.data import Demonstrations, DemonstrationsError, atomic_write
from gamp_drake.experiments.cli import main
from gamp_drake.primitives.serialization import ArtifactError
from gamp_drake.training import load_checkpoint, save_checkpoint

RNG = np.random.default_rng(0)
STATE = RNG.normal(size=(3, 20, 4))
CONTROL = RNG.normal(size=(3, 20, 2))


# Demonstrations -----------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, field", [
    ({"dt": "0.01"}, "dt"), ({"dt": True}, "dt"), ({"dt": 0.0}, "dt"), ({"dt": -0.01}, "dt"),
    ({"dt": float("nan")}, "dt"), ({"dt": float("inf")}, "dt"), ({"dt": None}, "dt"),
    ({"state": STATE + 1j}, "state"), ({"control": CONTROL.astype(complex)}, "control"),
    ({"state": STATE > 0}, "state"), ({"state": STATE * 1e30}, "state"),
    ({"state": np.where(STATE > 2, np.nan, STATE)}, "state"), ({"control": CONTROL[:, :10]}, "control"),
    ({"state": STATE[0]}, "state"), ({"state": STATE[:1], "control": CONTROL[:1]}, "state"),
    ({"context": np.zeros((2, 3))}, "context"), ({"context": np.full((3, 2), np.inf)}, "context"),
    ({"name": 3}, "name"), ({"metadata": {1: "a"}}, "metadata"), ({"metadata": "abc"}, "metadata"),
    ({"state": [[[0.0] * 4] * 20, [[0.0] * 4] * 19, [[0.0] * 4] * 20]}, "state"),
    ({"state": np.array([["a"] * 4] * 20 * 3).reshape(3, 20, 4)}, "state"),
])
def test_demonstrations_reject_bad_fields(kwargs, field):
    args = {"state": STATE, "control": CONTROL, "dt": 0.01, **kwargs}
    with pytest.raises(DemonstrationsError, match=f"^{field}"):
        Demonstrations(**args)


@pytest.mark.parametrize("positions, dt, field", [
    (np.zeros((3, 2, 2)), 0.01, "positions"), (np.zeros((3, 10)), 0.01, "positions"),
    (np.zeros((3, 10, 2)), "x", "dt"), (np.zeros((3, 10, 2)) + 1j, 0.01, "positions"),
])
def test_from_positions_reject(positions, dt, field):
    with pytest.raises(DemonstrationsError, match=f"^{field}"):
        Demonstrations.from_positions(positions, dt)


def test_metadata_round_trip_is_typed(tmp_path):
    demos = Demonstrations(STATE, CONTROL, 0.01, metadata={"n": 3, "scale": 0.5, "axes": [1, 2], "ok": True})
    loaded = Demonstrations.load(demos.save(tmp_path / "d.npz"))
    assert loaded.metadata == demos.metadata


def test_a_file_without_the_json_name_still_loads_its_name(tmp_path):
    """Files written before name_json hold the name as a plain numpy string."""
    path = tmp_path / "old.npz"
    np.savez(path, format_version=np.int64(1), state=STATE, control=CONTROL, dt=np.float64(0.01), name=np.str_("G"),
             metadata_json=np.str_("{}"))
    assert Demonstrations.load(path).name == "G"


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", b"not a zip at all"])
def test_unreadable_demonstration_files_name_the_path(tmp_path, content):
    path = tmp_path / "bad.npz"
    path.write_bytes(content)
    with pytest.raises(DemonstrationsError, match="bad.npz"):
        Demonstrations.load(path)


def test_truncated_demonstration_file_names_the_path(tmp_path):
    path = Demonstrations(STATE, CONTROL, 0.01).save(tmp_path / "d.npz")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DemonstrationsError, match="d.npz"):
        Demonstrations.load(path)
    assert main(["train", "--demos", str(path), "--iterations", "1", "--out", str(tmp_path / "o")]) == 2


finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(2, 4), T=st.integers(2, 6), d=st.integers(1, 3), c=st.integers(0, 2),
       dt=st.floats(1e-4, 1.0), seed=st.integers(0, 2 ** 16),
       name=st.text(max_size=8), meta=st.dictionaries(st.text(min_size=1, max_size=5),
                                                      st.one_of(st.integers(-10, 10), finite, st.text(max_size=5)),
                                                      max_size=3))
@example(n=2, T=2, d=1, c=0, dt=1.0, seed=0, name="a\x00", meta={"k\x00": "v\x00"})  # trailing NULs
def test_demonstrations_round_trip_property(tmp_path, n, T, d, c, dt, seed, name, meta):
    rng = np.random.default_rng(seed)
    demos = Demonstrations(rng.uniform(-1e3, 1e3, (n, T, 2 * d)), rng.uniform(-1e3, 1e3, (n, T, d)), dt,
                           rng.normal(size=(n, c)) if c else None, name, meta)
    loaded = Demonstrations.load(demos.save(tmp_path / "p.npz"))
    np.testing.assert_array_equal(loaded.state, demos.state)
    np.testing.assert_array_equal(loaded.control, demos.control)
    assert loaded.dt == demos.dt and loaded.name == name and loaded.metadata == meta
    assert (loaded.context is None) == (c == 0)
    if c:
        np.testing.assert_array_equal(loaded.context, demos.context)


# Writers under SIGKILL ---------------------------------------------------------------------
WRITER = textwrap.dedent("""
    import sys, numpy as np, gamp_drake as gd
    from gamp_drake.experiments.common import write_json
    kind, path = sys.argv[1], sys.argv[2]
    demos = gd.load_lasa(["GShape"])["GShape"]
    model = gd.fit(demos, iterations=1, progress=False) if kind == "model" else None
    print("ready", flush=True)
    i = 0
    while True:
        i += 1
        if kind == "model":
            model.history["i"] = i
            model.save(path)
        elif kind == "demos":
            gd.Demonstrations(demos.state + i, demos.control, demos.dt, metadata={"i": i}).save(path)
        else:
            write_json(path, {"i": i, "payload": list(range(20000))})
""")


def _read(kind, path):
    if kind == "model":
        return gd.load(path).history["i"]
    if kind == "demos":
        return Demonstrations.load(path).metadata["i"]
    return json.loads(path.read_text())["i"]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["model", "demos", "json"])
def test_sigkill_during_a_writer_leaves_a_whole_file(tmp_path, kind):
    path = tmp_path / {"model": "m.gamp", "demos": "d.npz", "json": "r.json"}[kind]
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    seen = []
    for k in range(6):
        proc = subprocess.Popen([sys.executable, str(script), kind, str(path)], stdout=subprocess.PIPE)
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(0.05 + 0.07 * k)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if path.exists():
            seen.append(_read(kind, path))  # whole: it loads (old or new complete file)
    assert seen and all(i >= 1 for i in seen)
    # The next save removes what a killed save left.
    if kind == "demos":
        Demonstrations(STATE, CONTROL, 0.01).save(path)
    elif kind == "json":
        from gamp_drake.experiments.common import write_json
        write_json(path, {"i": 0})
    else:
        gd.fit(gd.load_lasa(["GShape"])["GShape"], iterations=1, progress=False).save(path)
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.parametrize("target", ["fifo", "dir", "symlink_to_dev", "dev_null"])
def test_writers_never_write_over_non_regular_files(tmp_path, target):
    path = {"fifo": tmp_path / "fifo", "dir": tmp_path / "dir", "symlink_to_dev": tmp_path / "link",
            "dev_null": None}[target]
    if target == "fifo":
        os.mkfifo(path)
    elif target == "dir":
        path.mkdir()
    elif target == "symlink_to_dev":
        path.symlink_to("/dev/null")
    else:
        from pathlib import Path
        path = Path("/dev/null")
    with pytest.raises(ValueError, match="not a regular file"):
        atomic_write(path, lambda f: f.write(b"x"))
    assert main(["import", "--lasa", "GShape", "--out", str(path)]) == 2
    if target == "dev_null":
        assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")


def test_outputs_checked_before_training(tmp_path):
    (tmp_path / "ro").mkdir()
    os.chmod(tmp_path / "ro", 0o500)
    demos = gd.load_lasa(["GShape"])["GShape"].save(tmp_path / "d.npz")
    start = time.perf_counter()
    if os.geteuid() != 0:  # root writes anywhere
        assert main(["train", "--demos", str(demos), "--seconds", "30", "--out", str(tmp_path / "ro" / "x")]) == 2
    (tmp_path / "file").write_text("x")
    assert main(["train", "--demos", str(demos), "--seconds", "30", "--out", str(tmp_path / "file" / "x")]) == 2
    for bad in (["--latent-init", "pca"], ["--latent-init", "demos", "--policy", "mlp"]):  # reaches FitConfig
        assert main(["train", "--demos", str(demos), "--seconds", "30", "--out", str(tmp_path / "o"), *bad]) == 2
    assert not (tmp_path / "o" / "model.gamp").exists()
    assert time.perf_counter() - start < 10


# Checkpoints -------------------------------------------------------------------------------
def test_malicious_checkpoint_runs_nothing(tmp_path):
    marker = tmp_path / "created"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))
    path = tmp_path / "c.pt"
    torch.save({"format": "gamp_drake", "version": 2, "kind": "checkpoint", "payload": Evil()}, path)
    with pytest.raises(ArtifactError, match="c.pt"):
        load_checkpoint(path)
    assert not marker.exists()


def test_checkpoint_is_one_file_with_a_derived_json(tmp_path):
    policy = gd.fit(gd.load_lasa(["GShape"])["GShape"], iterations=2, progress=False).policy
    path = save_checkpoint(tmp_path / "p.pt", policy, {"a": 1})
    (tmp_path / "p.json").unlink()  # the readable copy is not needed to load
    loaded, config, _ = load_checkpoint(path)
    assert config == {"a": 1} and torch.equal(loaded.weights, policy.weights)
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(ArtifactError, match="p.pt"):
        load_checkpoint(path)


# Budgets and configs -----------------------------------------------------------------------
@pytest.mark.parametrize("make", [
    lambda: gd.FitConfig(seconds=float("nan")), lambda: gd.FitConfig(seconds=float("inf")),
    lambda: gd.FitConfig(iterations=-5), lambda: gd.FitConfig(seconds=1, kp_init=float("nan")),
    lambda: gd.FitConfig(seconds=1, noise_std_init=0.0), lambda: gd.FitConfig(seconds=1, mass=0.0),
    lambda: __import__("gamp_drake.experiments.letters", fromlist=["x"]).LettersConfig(seconds=float("inf")),
    lambda: __import__("gamp_drake.experiments.letters", fromlist=["x"]).LettersConfig(iterations=-5),
    lambda: __import__("gamp_drake.experiments.high_dim", fromlist=["x"]).HighDimConfig(imitation_seconds=float("nan")),
    lambda: __import__("gamp_drake.experiments.high_dim", fromlist=["x"]).HighDimConfig(eval_times_s=(10.0, float("nan"))),
    lambda: __import__("gamp_drake.experiments.moving_object", fromlist=["x"]).MovingObjectConfig(
        adversarial_seconds=float("nan")),
    lambda: __import__("gamp_drake.experiments.painting", fromlist=["x"]).PaintingConfig(gamp_seconds=float("nan")),
    lambda: __import__("gamp_drake.experiments.painting", fromlist=["x"]).PaintingConfig(gamp_iterations=0),
    lambda: gd.Algorithm2Config(policy_seconds=-1.0),
])
def test_bad_budgets_fail_at_construction(make):
    start = time.perf_counter()
    with pytest.raises(ValueError):
        make()
    assert time.perf_counter() - start < 1


@pytest.mark.parametrize("argv", [
    ["letters", "--seconds", "inf", "--letters", "GShape"], ["letters", "--seconds", "nan"],
    ["letters", "--iterations", "-5"], ["high-dim", "--imitation-seconds", "nan"],
    ["high-dim", "--eval-times", "nan"], ["moving-object", "--adversarial-seconds", "nan"],
    ["train", "--demos", "missing.npz", "--iterations", "3", "--out", "o"],
    ["train", "--demos", "missing.npz", "--out", "o"], ["simulate", "--model", "missing.gamp", "--out", "o"],
    ["import", "--lasa", "NoSuchShape", "--out", "x.npz"], ["high-dim", "--dims", "abc"],
    ["high-dim", "--eval-times", "10,x"], ["panda-demo", "--letter", "ZZ", "--out", "o"],
    ["letters", "--letters", "GShape", "--iterations", "3", "--methods", "gamp,xyz"],
])
def test_cli_bad_input_exits_2_fast(tmp_path, monkeypatch, argv, capsys):
    monkeypatch.chdir(tmp_path)
    start = time.perf_counter()
    assert main(argv) == 2
    assert time.perf_counter() - start < 15
    assert "error:" in capsys.readouterr().err


# Training faults ---------------------------------------------------------------------------
@pytest.mark.parametrize("learning_rate", [1e3, 100.0])
def test_divergence_is_caught_and_named(learning_rate):
    demos = gd.load_lasa(["GShape"])["GShape"]
    config = gd.FitConfig(iterations=50, progress=False,
                          algorithm=gd.Algorithm1Config(features="state", q_data_shrinkage=0.3,
                                                        learning_rate=learning_rate))
    with pytest.raises(FloatingPointError, match="iteration .*learning rate"):
        gd.fit(demos, config=config)


def test_a_rejected_step_keeps_the_good_parameters():
    from gamp_drake.primitives.fit import build_time_feedback_trainer
    trainer = build_time_feedback_trainer(gd.load_lasa(["GShape"])["GShape"], gd.FitConfig(iterations=3))
    trainer.train(iterations=3, progress=False)
    good = trainer.policy.weights.detach().clone()
    loss = sum(p.sum() for p in trainer.parameters) * float("nan")
    assert math.isnan(trainer.descend(loss, trainer.parameters, 10.0))
    assert torch.equal(trainer.policy.weights, good) and trainer.iteration == 3
    assert trainer.history["rejected_steps"][-1][1] == "the loss is nan"


def test_identical_demos_are_refused():
    demos = gd.load_lasa(["GShape"])["GShape"]
    same = Demonstrations(np.repeat(demos.state[:1], 13, 0), np.repeat(demos.control[:1], 13, 0), demos.dt)
    with pytest.raises(ValueError, match="identical"):
        gd.fit(same, iterations=1)


def test_evaluation_counts_diverged_samples():
    from gamp_drake.metrics import evaluate_in_environments
    demos = gd.load_lasa(["GShape"])["GShape"]

    def sample(params, n, seed):
        x = np.repeat(demos.state[:1], n, 0).copy()
        x[: n // 2] = np.nan
        return x
    out = evaluate_in_environments(sample, demos, {"e": gd.DynamicsParameters()}, n_samples=10)
    assert out["e"]["diverged"] == 5 and np.isfinite(out["e"]["bd"])


def test_json_results_stay_valid_json(tmp_path):
    from gamp_drake.experiments.common import write_json
    write_json(tmp_path / "r.json", {"a": float("nan"), "b": [float("inf"), 1.0], "c": np.float64("nan")})
    assert json.loads((tmp_path / "r.json").read_text()) == {"a": None, "b": [None, 1.0], "c": None}


# Drake faults ------------------------------------------------------------------------------
def test_a_failing_execution_is_reported_not_hung():
    from gamp_drake.systems.executions import ExecutionSetup, execute_many
    from gamp_drake.systems.hardware import reference_tip_position
    from gamp_drake.systems.hardware import scripted_letter_policy
    policy, _ = scripted_letter_policy(np.zeros((200, 2)), 0.01, reference_tip_position(), 0.0)
    start = time.perf_counter()
    unreachable = reference_tip_position() + np.array([5.0, 0.0, 0.0])  # no arm configuration reaches it
    records = execute_many(policy, [unreachable, reference_tip_position()], [0, 1], ExecutionSetup(), executor=2)
    assert len(records) == 2 and time.perf_counter() - start < 60
    assert "no arm configuration" in records[0].stopped and len(records[0].state) == 0
    assert records[1].stopped is None and len(records[1].state) == 200
    with pytest.raises(ValueError, match="duration"):
        ExecutionSetup(duration=-1.0)


def test_policy_system_names_a_non_finite_state():
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource
    from gamp_drake.systems import add_policy
    model = gd.fit(gd.load_lasa(["GShape"])["GShape"], iterations=2, progress=False)
    builder = DiagramBuilder()
    policy = add_policy(builder, model, deterministic=True)
    source = builder.AddSystem(ConstantVectorSource(np.array([np.nan, 0.0, 0.0, 0.0])))
    builder.Connect(source.get_output_port(), policy.GetInputPort("state"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    with pytest.raises(RuntimeError, match="non-finite state"):
        policy.GetOutputPort("command").Eval(policy.GetMyContextFromRoot(context))


# Results as they complete -------------------------------------------------------------------
def test_letters_keep_finished_units_and_resume(tmp_path, data_dir, capsys):
    letters = tmp_path / "letters2d"
    letters.mkdir()
    (letters / "G.mat").symlink_to(data_dir / "letters2d" / "G.mat")
    (letters / "Z.mat").write_bytes(b"not a MATLAB file")  # a bad file after a good one
    out = tmp_path / "r.json"
    argv = ["letters", "--data-dir", str(letters), "--letters", "G,Z", "--iterations", "20", "--methods", "gamp,bc",
            "--out", str(out), "--no-progress"]
    assert main(argv) == 1  # one unit failed: non-zero exit, the other's results kept
    results = json.loads(out.read_text())
    assert set(results["letters"]) == {"G"} and "Z" in results["failed"] and results["complete"]
    assert "not a MATLAB file" in results["failed"]["Z"] and results["config_hash"]
    g = results["letters"]["G"]
    assert main(argv + ["--resume"]) == 1
    assert "G: kept from the earlier run" in capsys.readouterr().out
    assert json.loads(out.read_text())["letters"]["G"] == g
    changed = [a if a != "20" else "21" for a in argv]
    assert main(changed + ["--resume"]) == 2  # another config: refused, the file untouched
    assert json.loads(out.read_text())["letters"]["G"] == g


def test_a_step_that_makes_a_parameter_non_finite_is_undone():
    from gamp_drake.primitives.fit import build_time_feedback_trainer
    trainer = build_time_feedback_trainer(gd.load_lasa(["GShape"])["GShape"], gd.FitConfig(iterations=3))
    trainer.train(iterations=2, progress=False)
    good = [p.detach().clone() for p in trainer.parameters]
    for group in trainer.optimizer.param_groups:
        group["lr"] = float("inf")  # the next step sends every parameter to ±inf
    loss = sum((p ** 2).sum() for p in trainer.parameters)
    assert math.isnan(trainer.descend(loss, trainer.parameters, 10.0))
    assert all(torch.equal(p, g) for p, g in zip(trainer.parameters, good))
    assert trainer.history["rejected_steps"][-1][1] == "the step made a parameter non-finite"


def test_high_dim_resume_keeps_units_and_replays_their_draws(tmp_path, data_dir):
    out = tmp_path / "hd.json"
    base = ["high-dim", "--data-dir", str(data_dir), "--out", str(out), "--concatenations", "1",
            "--imitation-seconds", "5", "--imitation-iterations", "3", "--eval-times", "5",
            "--iterations-per-eval", "3", "--no-progress"]
    assert main(base + ["--dims", "2,4"]) == 0
    full = json.loads(out.read_text())
    # A run of the same settings that stops after d = 2 (its file kept), then resumed.
    partial = dict(full, dims={"2": full["dims"]["2"]}, complete=False)
    out.write_text(json.dumps(partial))
    assert main(base + ["--dims", "2,4", "--resume"]) == 0
    resumed = json.loads(out.read_text())
    assert resumed["complete"] and resumed["dims"]["2"] == full["dims"]["2"]
    assert resumed["dims"]["4"]["runs"][0]["letters"] == full["dims"]["4"]["runs"][0]["letters"]


@pytest.mark.parametrize("field, value", [("learning_rate", float("inf")), ("learning_rate", float("nan")),
                                          ("q_reg", 0.0), ("q_data_shrinkage", 1.5), ("grad_clip", float("nan"))])
def test_trainer_settings_are_validated(field, value):
    with pytest.raises(ValueError, match=f"^{field}"):
        gd.Algorithm1Config(**{field: value})
    from gamp_drake.training import ChunkedConfig
    if field in ("learning_rate", "q_reg", "grad_clip"):
        with pytest.raises(ValueError, match=f"^{field}"):
            ChunkedConfig(**{field: value})


def test_a_unit_that_fails_half_way_is_rerun_on_resume(tmp_path):
    from gamp_drake.experiments.common import run_units
    results = {"units": {}}

    def half_way():
        results["units"]["a"] = {"partial": True}
        raise RuntimeError("plotting failed")
    run_units({"a": half_way, "b": lambda: results["units"].update(b={"ok": 1})}, results, "units",
              tmp_path / "r.json", log=lambda *_: None)
    assert "a" not in results["units"] and "a" in results["failed"] and results["units"]["b"] == {"ok": 1}
    saved = json.loads((tmp_path / "r.json").read_text())
    assert "a" not in saved["units"] and "a" in saved["failed"]


def test_letters_summary_reads_null_figures_back():
    from gamp_drake.experiments.letters import summarize
    rows = {"G": {"gamp": {"theta1": {"mse": None, "bd": None}}}, "S": {"gamp": {"theta1": {"mse": 0.1, "bd": 0.5}}}}
    summary = summarize(rows)["gamp"]["theta1"]
    assert math.isnan(summary["bd_mean"])  # an all-diverged letter stays visible, it does not crash a resume
