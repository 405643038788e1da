"""The top-level API: fit → sample → save/load for every model kind, the one file format (no
code runs on load, corruption caught), warm-up outside the budget, gain-bound reports, Drake
(add_policy on the user's own LinearSystem, start_time) and refine against a user's system."""

import pickle
import time
import warnings

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LinearSystem, VectorLogSink

import gamp_drake as gd
from gamp_drake.primitives.serialization import ArtifactError, read_artifact, write_artifact
from gamp_drake.systems import add_policy
from gamp_drake.taskspaces import planar_pose_context
from gamp_drake.training import load_checkpoint, save_checkpoint
from gamp_drake.training.loop import TrainingLoop


@pytest.fixture(scope="module")
def shape():
    return gd.load_lasa(["GShape"])["GShape"]


@pytest.fixture(scope="module")
def model(shape):
    return gd.fit(shape, iterations=150, seed=0, progress=False)


def object_demos(n=6, T=60, seed=0):
    """Planar demos that circle an object whose pose (position, rotation) is each demo's context."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, T)
    pos, ctx = [], []
    for _ in range(n):
        p, a = rng.uniform(-0.2, 0.2, 2), rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        local = np.stack([0.1 * np.cos(np.pi * t), 0.1 * np.sin(np.pi * t)], -1)
        pos.append(p + local @ R.T)
        ctx.append(planar_pose_context(p, a))
    return gd.Demonstrations.from_positions(np.stack(pos), 0.02, context=np.stack(ctx), name="around")


def test_api_block_as_written(shape, tmp_path):
    """The README's API block, budgets shrunk; after save/load the samples are bit-identical."""
    demos = gd.Demonstrations.from_positions(shape.positions, dt=0.01)
    model = gd.fit(demos, seconds=1.0, seed=0, progress=False)
    assert model.history["iterations"] > 20 and model.history["train_seconds"] < 1.5
    model = gd.fit(demos, iterations=60, seed=0, force_noise_std=(0.0, 14.0),
                   init_position_noise_std=(0.0, 0.035), progress=False)
    assert model.history["iterations"] == 60
    x, u = model.sample(20, seed=0)
    assert x.shape == (20, demos.n_steps, 4) and u.shape == (20, demos.n_steps, 2)
    x10, _ = model.sample(20, seed=0, force_noise_std=10.0)
    # A 10 N force noise widens the end-point spread.
    assert x10[:, -1, :2].std(0).mean() > 1.5 * x[:, -1, :2].std(0).mean()
    x0 = demos.state[0, 0]
    xd, ud = model.sample(1, deterministic=True, initial_state=x0)
    np.testing.assert_array_equal(xd[0, 0], x0)
    xd2, _ = model.sample(1, deterministic=True, initial_state=x0, seed=5)
    np.testing.assert_array_equal(xd, xd2)  # no noise at all
    path = tmp_path / "f8.gamp"
    model.save(path)
    loaded = gd.load(path)
    for a, b in zip(model.sample(20, seed=0), loaded.sample(20, seed=0)):
        np.testing.assert_array_equal(a, b)
    assert loaded.history["iterations"] == 60 and loaded.config["seed"] == 0


def test_same_seed_same_model(shape):
    a = gd.fit(shape, iterations=30, seed=3, progress=False)
    b = gd.fit(shape, iterations=30, seed=3, progress=False)
    c = gd.fit(shape, iterations=30, seed=4, progress=False)
    np.testing.assert_array_equal(a.sample(5, seed=1)[0], b.sample(5, seed=1)[0])
    assert not np.array_equal(a.sample(5, seed=1)[0], c.sample(5, seed=1)[0])


@pytest.mark.parametrize("kind", ["mlp", "product"])
def test_time_independent_kinds_round_trip_and_adapt(kind, tmp_path):
    demos = object_demos()
    model = gd.fit(demos, iterations=15, seed=0, policy=kind, imitation_iterations=60, progress=False,
                   hidden=(32, 32))
    assert model.kind == kind and model.history["imitation"]["iterations"] == 60
    x, u = model.sample(4, seed=2)
    assert x.shape == (4, demos.n_steps, 4) and np.isfinite(x).all()
    model.save(tmp_path / "m.gamp")
    loaded = gd.load(tmp_path / "m.gamp")
    for a, b in zip(model.sample(4, seed=2), loaded.sample(4, seed=2)):
        np.testing.assert_array_equal(a, b)
    # Adaptation: the mean motion follows the object pose given as the context.
    c0, c1 = planar_pose_context([0.0, 0.0], 0.0), planar_pose_context([0.3, 0.0], 0.0)
    start = demos.state[0, 0]
    m0, _ = loaded.sample(1, deterministic=True, initial_state=start, context=c0)
    m1, _ = loaded.sample(1, deterministic=True, initial_state=start, context=c1)
    assert not np.allclose(m0, m1)
    with pytest.raises(ValueError, match="context"):
        loaded.sample(1, context=np.zeros(3))


def test_refined_ensemble_model_round_trip(model, tmp_path):
    refined = model.with_policy(model.policy, dynamics=gd.PerturbedPointMassEnsemble(
        3, 2, model.dt, 1.0, (8, 8), 0.5, model.demos.state, 0.3, seed=1))
    assert refined.is_ensemble
    x, _ = refined.sample(7, seed=0)
    assert x.shape == (7, model.n_steps, 4)
    refined.save(tmp_path / "r.gamp")
    loaded = gd.load(tmp_path / "r.gamp")
    np.testing.assert_array_equal(x, loaded.sample(7, seed=0)[0])
    with pytest.raises(ValueError, match="force_noise_std"):
        loaded.sample(2, force_noise_std=1.0)


def test_checkpoint_round_trip_every_policy_kind(tmp_path):
    """MLP, product and painting (time-dependent product over joint and pose spaces) policies
    reload through the one checkpoint format with identical outputs."""
    from gamp_drake.systems.painting import painting_task_maps
    from gamp_drake.policies import MLPGaussianPolicy, ProductOfPolicies, TimeProductOfPolicies
    from gamp_drake.data.painting import build_painting_dataset
    from gamp_drake.taskspaces import FixedFrameMap, ObjectFrameMap
    torch.manual_seed(0)
    painting = build_painting_dataset(2, seed=0)
    policies = {
        "mlp": MLPGaussianPolicy(4, 2, context_dim=6, hidden=(8,)),
        "product": ProductOfPolicies.with_mlp_experts([FixedFrameMap(np.eye(2), np.zeros(2)), ObjectFrameMap(2)],
                                                      2, context_dim=6, hidden=(8,)),
        "painting": TimeProductOfPolicies.from_demonstrations(painting_task_maps(), painting, n_basis=5),
    }
    rng = np.random.default_rng(0)
    for name, policy in policies.items():
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(0.1 * torch.randn_like(p))
        path = save_checkpoint(tmp_path / f"{name}.pt", policy, {"name": name}, extra={"a": np.arange(3)})
        loaded, config, extra = load_checkpoint(path)
        assert config == {"name": name} and extra["a"].tolist() == [0, 1, 2]
        state = torch.as_tensor(rng.standard_normal(policy.state_dim))
        if name == "painting":
            ctx = torch.as_tensor(painting.context[0])
            terms = policy.terms(np.array([0.3]))
            out = [policy.gaussian(state, [tuple(x[0] for x in t) for t in terms], ctx)[0],
                   loaded.gaussian(state, [tuple(x[0] for x in t) for t in loaded.terms(np.array([0.3]))], ctx)[0]]
        else:
            ctx = torch.as_tensor(planar_pose_context([0.1, -0.2], 0.4))
            out = [policy(state, ctx)[0], loaded(state, ctx)[0]]
        torch.testing.assert_close(out[0], out[1], rtol=0, atol=0)
    with pytest.raises(ValueError, match=".json"):
        save_checkpoint(tmp_path / "x.json", policies["mlp"])


def test_file_format_runs_no_code_and_catches_corruption(model, tmp_path):
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))
    evil = tmp_path / "evil.gamp"
    torch.save({"format": "gamp_drake", "x": Payload()}, evil)
    with pytest.raises(ArtifactError, match="not a gamp_drake file"):
        gd.load(evil)
    assert not marker.exists()
    # A pickle-based inner payload (the checksum matches) does not run either.
    import hashlib
    import io
    data = pickle.dumps(Payload())
    buffer = io.BytesIO()
    torch.save({"format": "gamp_drake", "version": 2, "kind": "model", "payload": data,
                "sha256": hashlib.sha256(data).hexdigest()}, buffer)
    evil.write_bytes(buffer.getvalue())
    with pytest.raises(Exception):
        gd.load(evil)
    assert not marker.exists()
    # Flipped bytes in the weights: the checksum catches them, naming the file.
    path = model.save(tmp_path / "m.gamp")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2: len(raw) // 2 + 40] = bytes(b ^ 0xFF for b in raw[len(raw) // 2: len(raw) // 2 + 40])
    path.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match=str(path.name)):
        gd.load(path)
    path.write_bytes(b"")
    with pytest.raises(ArtifactError, match="not a gamp_drake file"):
        gd.load(path)
    with pytest.raises(FileNotFoundError, match="no such file"):
        gd.load(tmp_path / "missing.gamp")
    write_artifact(tmp_path / "c.pt", "checkpoint", {"a": 1})
    with pytest.raises(ArtifactError, match="expected a 'model'"):
        gd.load(tmp_path / "c.pt")
    assert read_artifact(tmp_path / "c.pt") == {"a": 1}


def test_writers_refuse_non_regular_targets(model, tmp_path):
    import os
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="not a regular file"):
        model.save(fifo)
    (tmp_path / "link").symlink_to("/dev/null")
    with pytest.raises(ValueError, match="not a regular file"):
        model.save(tmp_path / "link")


class _CompilingTrainer(TrainingLoop):
    """A trainer whose first step in the process costs `compile_seconds` (like numba's first
    call); later steps cost 1 ms."""

    compiled = False

    def __init__(self, compile_seconds):
        self.compile_seconds, self.iteration = compile_seconds, 0
        self.history = {"loss": [], "seconds": []}

    def step(self):
        if not _CompilingTrainer.compiled:
            time.sleep(self.compile_seconds)
            _CompilingTrainer.compiled = True
        time.sleep(0.001)
        self.iteration += 1
        self.history["loss"].append(0.0)
        return 0.0


def test_wall_clock_budget_excludes_warm_up():
    _CompilingTrainer.compiled = False
    trainer = _CompilingTrainer(0.5)
    trainer.train(seconds=0.4, progress=False)
    # Without the warm-up the 0.5 s compile would eat the whole budget (1 iteration).
    assert trainer.iteration > 100
    assert trainer.history["warmup_seconds"][0] >= 0.5 and trainer.history["seconds"][0] < 0.5
    with pytest.raises(ValueError, match="seconds"):
        trainer.train(seconds=float("nan"))
    with pytest.raises(ValueError, match="iterations"):
        trainer.train(iterations=-5)


def test_gain_bounds_scale_with_mass_and_dt_and_are_reported(shape):
    cfg = gd.FitConfig(iterations=1, mass=3.0)
    assert cfg.gain_bounds(0.01) == pytest.approx((3000.0, 450.0))
    assert cfg.gain_bounds(0.02) == pytest.approx((750.0, 225.0))
    with pytest.warns(UserWarning, match="kv_max"):
        tight = gd.fit(shape, iterations=5, seed=0, kv_max_factor=0.05, progress=False)
    bounds = tight.history["gain_bounds"]
    assert bounds["kv_max"] == pytest.approx(5.0) and min(bounds["kv_at_bound_fraction"]) > 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loose = gd.fit(shape, iterations=5, seed=0, progress=False)
    assert max(loose.history["gain_bounds"]["kv_at_bound_fraction"]) < 0.5


def test_demos_for_another_mass_are_rescaled(shape):
    heavy = shape.with_mass(2.0)
    np.testing.assert_allclose(heavy.control, 2.0 * shape.control)
    assert heavy.with_mass(2.0) is heavy
    model = gd.fit(shape, iterations=5, seed=0, mass=2.0, progress=False)
    np.testing.assert_allclose(model.demos.control, heavy.control)
    assert model.dynamics.mass == 2.0 and model.policy.kp_max == pytest.approx(2000.0)


@pytest.mark.parametrize("field, value, message", [
    ("seconds", float("nan"), "seconds"), ("iterations", 0, "iterations"), ("policy", "rnn", "policy"),
    ("force_noise_std", (3.0, 1.0), "force_noise_std"), ("mass", -1.0, "mass"),
    ("init_position_noise_std", (0.0, float("inf")), "init_position_noise_std"), ("seed", -1, "seed"),
    ("noise_std_init", 0.0, "noise_std_init"), ("kp_init", float("nan"), "kp_init"),
])
def test_fit_validates_before_work(shape, field, value, message):
    options = {"iterations": 1, field: value}
    with pytest.raises(ValueError, match=message):
        gd.fit(shape, **{"progress": False, **options})


def test_fit_rejects_unknown_options_and_bad_demos(shape):
    with pytest.raises(TypeError, match="learning_rat"):
        gd.fit(shape, iterations=1, learning_rat=0.1)
    with pytest.raises(TypeError, match="Demonstrations"):
        gd.fit(shape.state, iterations=1)
    with pytest.raises(ValueError, match="budget"):
        gd.fit(shape)


def _double_integrator(builder, dim, dt, mass=1.0):
    A = np.block([[np.eye(dim), dt * np.eye(dim)], [np.zeros((dim, dim)), np.eye(dim)]])
    B = np.vstack([dt ** 2 / (2 * mass) * np.eye(dim), dt / mass * np.eye(dim)])
    return builder.AddSystem(LinearSystem(A, B, np.eye(2 * dim), np.zeros((2 * dim, dim)), time_period=dt))


def _run_user_diagram(model, x0, start_time=0.0, deterministic=True, seed=0, mass=1.0, policy_start=None):
    """The user's diagram run from context time start_time; the policy's phase counted from
    policy_start (default: start_time)."""
    from pydrake.common import RandomGenerator
    builder = DiagramBuilder()
    plant = _double_integrator(builder, model.control_dim, model.dt, mass)
    policy = add_policy(builder, model, deterministic=deterministic,
                        start_time=start_time if policy_start is None else policy_start)
    builder.Connect(plant.get_output_port(), policy.GetInputPort("state"))
    builder.Connect(policy.GetOutputPort("command"), plant.get_input_port())
    log = builder.AddSystem(VectorLogSink(model.state_dim, model.dt))
    builder.Connect(plant.get_output_port(), log.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    context.SetTime(start_time)
    diagram.SetRandomContext(context, RandomGenerator(seed))
    plant.GetMyMutableContextFromRoot(context).SetDiscreteState(x0)
    simulator.AdvanceTo(start_time + (model.n_steps - 1) * model.dt + 0.5 * model.dt)
    return log.FindLog(context).data().T[:model.n_steps]


def test_add_policy_on_a_user_linear_system_equals_the_model(model):
    """The user's own pydrake LinearSystem (ZOH, the model's dt, unit mass) driven through
    add_policy follows model.sample's mean motion (1 mm RMS target; it is exact), also when
    the diagram starts at t = 1 s with start_time=1."""
    x0 = model.demos.state[3, 0]
    reference, _ = model.sample(1, deterministic=True, initial_state=x0)
    for start in (0.0, 1.0):
        drake = _run_user_diagram(model, x0, start_time=start)
        err = drake[:, :2] - reference[0, :, :2]
        assert np.sqrt((err ** 2).sum(-1).mean()) < 1e-3
        np.testing.assert_allclose(drake, reference[0], atol=1e-9)
    # Without start_time the policy started at t = 1 s plays the end of its phase: far off.
    late = _run_user_diagram(model, x0, start_time=1.0)
    shifted = _run_user_diagram(model, x0, start_time=1.0, policy_start=0.0)
    assert np.sqrt(((shifted[:, :2] - late[:, :2]) ** 2).sum(-1).mean()) > 1e-2


def test_add_policy_noise_is_the_models_noise(model):
    """With its noise source at the model's dt, the Drake executions spread like the model's
    samples (end-point std within 25 %, 60 runs each); noise redrawn every 1 ms would not."""
    x0 = model.demos.state[0, 0]
    drake = np.stack([_run_user_diagram(model, x0, deterministic=False, seed=s) for s in range(60)])
    samples, _ = model.sample(60, seed=0, initial_state=x0)
    ratio = drake[:, -1, :2].std(0) / samples[:, -1, :2].std(0)
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio


@pytest.mark.slow
def test_refine_against_a_heavier_user_system(shape):
    """gd.refine with the user's own execute (their LinearSystem, twice the model's mass, and
    add_policy): the refined policy's executions are closer to the demos than the first's."""
    # The force range of the measured scenario (README): the model is overdamped for the heavier system.
    model = gd.fit(shape, iterations=300, seed=0, progress=False, force_noise_std=(0.0, 14.0))

    def execute(m, n, seed):
        rng = np.random.default_rng(seed)
        starts = m.demos.state[rng.integers(0, m.demos.n_demos, n), 0]
        runs = [_run_user_diagram(m, x0, deterministic=False, seed=seed + i, mass=2.0) for i, x0 in enumerate(starts)]
        return gd.Demonstrations(np.stack(runs), np.zeros((n, m.n_steps, m.control_dim)), m.dt)

    refined, report = gd.refine(model, execute, iterations=1, executions=10, seed=0, progress=False,
                                policy_iterations=150, dynamics_iterations=150, n_members=3)
    first, final = report["iterations"][0]["real"]["bd"], report["final"]["real"]["bd"]
    assert final < 0.8 * first, (first, final)
    assert refined.is_ensemble and max(refined.dynamics.apparent_mass.detach().numpy().ravel()) > 1.3
    assert len(report["iterations"]) == 1 and report["final"]["n_used"] == 10


def test_refine_reports_the_model_on_held_out_executions(model):
    """With n_heldout_executions, every iteration asks for M + H executions, updates and selects
    the ensemble on the first M only and reports the model-vs-real BD on the last H as well."""
    from gamp_drake.systems.simulation import point_mass_executor
    calls = []
    heavy = point_mass_executor(2.0)

    def execute(m, n, seed):
        calls.append(n)
        return heavy(m, n, seed)
    _, report = gd.refine(model, execute, iterations=1, executions=6, seed=0, progress=False,
                          policy_iterations=20, dynamics_iterations=60, n_members=2, n_heldout_executions=4,
                          final_update=False)
    it = report["iterations"][0]
    assert calls[0] == 10 and it["n_executions"] == 6 and it["n_heldout"] == 4 and it["n_heldout_used"] == 4
    for key in ("heldout_model_vs_real_bd_before", "heldout_model_vs_real_bd_after"):
        assert np.isfinite(it[key]) and it[key] > 0
    assert it["heldout_model_vs_real_bd_after"] != it["model_vs_real_bd_after"]  # other executions
    with pytest.raises(ValueError, match="n_heldout_executions"):
        gd.Algorithm2Config(n_heldout_executions=1)


def test_force_noise_follows_the_demonstrations_forces(shape):
    """force_noise_std="auto": p(θ_f)'s force noise reaches 2.5 control stds of the demos, so a
    data set with forces twice as large gets twice the noise; the model records the range."""
    from gamp_drake.primitives.fit import FORCE_NOISE_PER_CONTROL_STD
    cfg = gd.FitConfig(iterations=1)
    assert cfg.force_noise_std == "auto"
    low, high = cfg.resolved_for(shape).force_noise_std
    assert low == 0.0 and high == pytest.approx(FORCE_NOISE_PER_CONTROL_STD * shape.control.std(axis=(0, 1)).mean())
    heavier = shape.with_mass(2.0)
    assert cfg.resolved_for(heavier).force_noise_std[1] == pytest.approx(2 * high)
    model = gd.fit(shape, iterations=5, seed=0, progress=False)
    assert tuple(model.config["force_noise_std"]) == pytest.approx((0.0, high))
    assert gd.FitConfig(iterations=1, force_noise_std=(0.0, 3.0)).resolved_for(shape).force_noise_std == (0.0, 3.0)
    with pytest.raises(ValueError, match="force_noise_std"):
        gd.FitConfig(iterations=1, force_noise_std="big")
    with pytest.raises(ValueError, match="resolved"):
        cfg.parameter_distribution()
