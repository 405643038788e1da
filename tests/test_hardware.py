"""The hardware-equivalent diagram: controllers, contact, logging, Meshcat export, browser."""

import shutil
import subprocess

import numpy as np
import pytest
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from gamp_drake.systems import Q_REFERENCE, TORQUE_LIMIT, add_panda
from gamp_drake.systems.controllers import JointAccelerationController
from gamp_drake.systems.hardware import (build_hardware_diagram, reference_tip_position,
                                         run_hardware, scripted_letter_policy)
from gamp_drake.systems.visualization import diagram_picture, draw_trace, export_html


def letter_path(demos, scale=0.5):
    path = demos.positions.mean(0) * scale
    return path - path[0]


@pytest.fixture(scope="module")
def lasa_g():
    from gamp_drake.data import load_lasa
    return load_lasa(["GShape"])["GShape"]


def test_pen_draws_the_letter_on_the_table(lasa_g):
    tip = reference_tip_position()
    policy, target = scripted_letter_policy(letter_path(lasa_g), lasa_g.dt, tip, tip[2])
    hw = build_hardware_diagram(policy, lasa_g.time_span)
    record = run_hardware(hw, 2.0, seed=0)
    assert record.state.shape == (200, 6) and record.control.shape == (200, 3)
    error = np.linalg.norm(record.state[:, :2] - target[:, :2], axis=1)
    assert error.mean() < 0.02 and error.max() < 0.04            # metres
    assert np.abs(record.state[:, 2] - tip[2]).max() < 0.002     # the tip stays on the paper
    np.testing.assert_allclose(record.control[5:, 2], -2.0 + 2000 * (tip[2] - record.state[5:, 2])
                               - 90 * record.state[5:, 5] + 2.0 * np.gradient(np.gradient(target[5:, 2])),
                               atol=0.5)  # the command is the tracker's law at the logged state


def test_hydroelastic_contact_runs(lasa_g):
    tip = reference_tip_position()
    policy, target = scripted_letter_policy(letter_path(lasa_g), lasa_g.dt, tip, tip[2])
    record = run_hardware(build_hardware_diagram(policy, lasa_g.time_span, contact="hydroelastic"), 0.5)
    error = np.linalg.norm(record.state[:, :2] - target[:50, :2], axis=1)
    assert error.mean() < 0.02
    # Compliant contact: the tip sinks a little into the table under the 2 N press.
    assert -2e-3 < (record.state[10:, 2] - tip[2]).min() < -1e-5
    with pytest.raises(ValueError, match="contact: expected one of"):
        build_hardware_diagram(policy, lasa_g.time_span, contact="soft")


def test_force_controller_holds_the_arm_still_without_contact(lasa_g):
    """Zero tip force: gravity compensation, orientation hold and posture damping keep the arm
    at rest (table lowered out of reach)."""
    tip = reference_tip_position()
    policy, _ = scripted_letter_policy(np.zeros((20, 2)), 0.01, tip, tip[2], kp=0.0, kv=0.0,
                                       press=0.0, mass=0.0)
    hw = build_hardware_diagram(policy, 0.19, table_height=0.0)
    record = run_hardware(hw, 0.5)
    assert np.abs(record.state[:, :3] - tip).max() < 1e-3


def test_only_the_pen_touches_the_scene_and_a_force_moves_the_tip_along_it():
    """A tip force along x or y moves the lifted tip along it, and no link but the pen ever
    touches the table (a table reaching under the base once pressed links 1-2 into it)."""
    from pydrake.systems.analysis import Simulator
    from gamp_drake.policies import LinearGaussianController
    from gamp_drake.systems.executions import arm_configuration_for_tip
    tip = reference_tip_position()
    q0 = arm_configuration_for_tip(tip + [0.0, 0.0, 0.03], np.random.default_rng(0), spread=0.0)
    for force in ([10.0, 0, 0], [0, -10.0, 0]):
        policy = LinearGaussianController(np.zeros((50, 3, 6)), np.tile(force, (50, 1)), np.zeros((50, 3, 3)))
        hw = build_hardware_diagram(policy, 0.5, force_controller={"q_ref": q0})
        sim = Simulator(hw.diagram)
        context = sim.get_mutable_context()
        plant_context = hw.plant.GetMyMutableContextFromRoot(context)
        hw.plant.SetPositions(plant_context, hw.panda.model, q0)
        sim.Initialize()
        sim.AdvanceTo(0.2)
        contacts = hw.plant.get_contact_results_output_port().Eval(plant_context)
        assert contacts.num_point_pair_contacts() == 0
        p = hw.plant.CalcRelativeTransform(plant_context, hw.plant.world_frame(),
                                           hw.panda.frames["pen_tip"]).translation()
        displacement = p - (tip + [0.0, 0.0, 0.03])
        assert displacement @ np.asarray(force) / 10.0 > 0.01  # more than 1 cm along the force


def test_inverse_dynamics_realizes_commanded_accelerations():
    builder = DiagramBuilder()
    plant = builder.AddSystem(MultibodyPlant(0.0))
    panda = add_panda(plant)
    plant.Finalize()
    model = MultibodyPlant(0.0)
    model_panda = add_panda(model)
    model.Finalize()
    acc = np.array([0.3, -0.2, 0.1, 0.4, -0.3, 0.2, 0.5])
    ctrl = builder.AddSystem(JointAccelerationController(model, model_panda.model))
    src = builder.AddSystem(ConstantVectorSource(acc))
    builder.Connect(plant.get_state_output_port(panda.model), ctrl.GetInputPort("robot_state"))
    builder.Connect(src.get_output_port(), ctrl.GetInputPort("acceleration"))
    builder.Connect(ctrl.GetOutputPort("torque"), plant.get_actuation_input_port(panda.model))
    diagram = builder.Build()
    sim = Simulator(diagram)
    context = plant.GetMyMutableContextFromRoot(sim.get_mutable_context())
    plant.SetPositions(context, Q_REFERENCE)
    sim.AdvanceTo(0.5)
    np.testing.assert_allclose(plant.GetPositions(context), Q_REFERENCE + 0.5 * acc * 0.25, atol=1e-5)
    tau = ctrl.GetOutputPort("torque").Eval(ctrl.GetMyContextFromRoot(sim.get_context()))
    assert np.all(np.abs(tau) <= TORQUE_LIMIT)


def test_meshcat_html_and_browser_screenshot(tmp_path, lasa_g):
    from pydrake.geometry import Meshcat
    tip = reference_tip_position()
    policy, target = scripted_letter_policy(letter_path(lasa_g), lasa_g.dt, tip, tip[2])
    meshcat = Meshcat()
    hw = build_hardware_diagram(policy, lasa_g.time_span, meshcat=meshcat)
    record = run_hardware(hw, 0.3, record=True)
    draw_trace(meshcat, "pen", record.state[:, :3])
    html = export_html(meshcat, tmp_path / "run.html")
    text = html.read_text()
    assert len(text) > 100_000 and "<script" in text and "http://" not in text.split("<script")[0]
    picture = diagram_picture(hw.diagram, tmp_path / "diagram")
    assert picture.suffix == (".svg" if shutil.which("dot") else ".dot") and picture.stat().st_size > 1000
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium is not installed (.ci/run installs Debian's chromium)")
    shot = tmp_path / "shot.png"
    subprocess.run(["timeout", "90", chromium, "--headless", "--no-sandbox", "--disable-gpu",
                    "--disable-background-networking", "--no-first-run", "--disable-component-update",
                    "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", "--window-size=640,480",
                    "--virtual-time-budget=8000", f"--screenshot={shot}", html.as_uri()],
                   check=True, capture_output=True)
    import matplotlib.image
    pixels = matplotlib.image.imread(shot)[..., :3]
    assert pixels.std() > 0.02                                   # not a blank page
    colours = np.unique((pixels * 15).astype(int).reshape(-1, 3), axis=0)
    assert len(colours) > 20                                     # robot, table, paper, trace


def test_panda_demo_cli(tmp_path):
    import json
    from gamp_drake.experiments.cli import main
    assert main(["panda-demo", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["tracking_error_mean_m"] < 0.02
    for name in summary["files"].values():
        assert (tmp_path / name).stat().st_size > 1000
    from gamp_drake.data import Demonstrations
    executions = Demonstrations.load(tmp_path / "executions.npz")
    assert executions.state.shape == (2, 200, 6)


@pytest.mark.slow
def test_panda_draw_cli_end_to_end(tmp_path, data_dir):
    """Algorithm 2 on the Drake Panda with tiny budgets: JSON structure, plots, Meshcat HTML."""
    import json
    from gamp_drake.experiments.cli import main
    out = tmp_path / "pd"
    assert main(["panda-draw", "--out", str(out), "--data-dir", str(data_dir), "--env", "push",
                 "--iterations", "2", "--ensemble", "2", "--executions", "3", "--policy-seconds", "60",
                 "--dynamics-seconds", "60", "--policy-iterations", "5", "--dynamics-iterations", "5",
                 "--single-inits", "1", "--no-progress", "--push-control", "--push-force", "12"]) == 0
    result = json.loads((out / "results.json").read_text())
    assert len(result["iterations"]) == 2
    for it in result["iterations"]:
        assert it["n_executions"] == 3 and set(it["real"]) == {"mse", "bd"}
        assert it["model_vs_real_bd_before"] > 0 and it["model_vs_real_bd_after"] > 0
        assert {"kp_mean", "kv_mean"} <= set(it["gains"]) and it["seconds"] > 0
        assert len(it["log_dq"]) == 3 and all(np.isfinite(it["log_dq"]))
    assert len(result["single_model"]["runs"]) == 1
    assert result["single_model"]["first_execution_bd_median"] > 0
    # The control: both branches train the same first policy (common random numbers, step caps)
    # and differ from the executions on.
    control = result["push_control"]
    assert control["push_force"] == 12.0 and control["policy_steps"] == 5
    without, with_ = control["without_pushes"], control["with_pushes"]
    assert without["first"] == with_["first"] and len(with_["first"]["kp_per_axis"]) == 3
    assert len(with_["next"]["std_per_axis"]) == 3 and min(with_["next"]["std_per_axis"]) > 0  # the policy's noise
    assert with_["real"]["bd"] != without["real"]["bd"]
    assert control["next_kp_mean_ratio"] == with_["next"]["kp_mean"] / without["next"]["kp_mean"]
    # The checkpoint: the last policy and the updated ensemble, rebuilt from it.
    from gamp_drake.dynamics import PerturbedPointMassEnsemble
    from gamp_drake.training import load_checkpoint
    policy, config, extra = load_checkpoint(out / "push_checkpoint.pt")
    assert config["environment"] == "push" and config["push_control"] is True
    assert policy.gains_summary(200)["kp_mean"] == pytest.approx(result["iterations"][-1]["gains"]["kp_mean"])
    assert json.loads((out / "push_checkpoint.json").read_text())["config"]["push_force"] == 12.0
    ensemble = PerturbedPointMassEnsemble.from_dict(extra["ensemble"], extra["ensemble_state"])
    np.testing.assert_allclose(ensemble.apparent_mass.detach().numpy(), result["iterations"][-1]["apparent_mass"])
    np.testing.assert_allclose(ensemble.force_noise_std.detach().numpy(), result["iterations"][-1]["force_noise_std"])
    for name in ("push_loop.png", "push_gains.png", "push_iteration_0.html", "push_iteration_1.html",
                 "push_control_gains.png"):
        assert (out / name).stat().st_size > 10_000


def test_free_box_rests_on_the_table_where_placed():
    """A free scene model placed at X_W (its base frame) keeps its parsed body offset: the box
    rests on the table instead of sinking half into it."""
    from pydrake.math import RigidTransform
    from pydrake.systems.analysis import Simulator
    from gamp_drake.policies import LinearGaussianController
    tip = reference_tip_position()
    policy = LinearGaussianController(np.zeros((30, 3, 6)), np.zeros((30, 3)), np.zeros((30, 3, 3)))
    table = tip[2] - 0.005
    hw = build_hardware_diagram(policy, 0.3, box_pose=RigidTransform([tip[0] + 0.15, 0.2, table]))
    sim = Simulator(hw.diagram)
    sim.AdvanceTo(0.3)
    pc = hw.plant.GetMyContextFromRoot(sim.get_context())
    centre = hw.plant.EvalBodyPoseInWorld(pc, hw.plant.GetBodyByName("box")).translation()
    np.testing.assert_allclose(centre, [tip[0] + 0.15, 0.2, table + 0.03], atol=1e-3)


def test_force_scale_is_the_largest_feasible_fraction():
    from gamp_drake.systems.controllers import force_scale
    rng = np.random.default_rng(0)
    limit = np.array([87.0] * 4 + [12.0] * 3)
    for _ in range(200):
        rest = rng.uniform(-0.9, 0.9, 7) * limit
        force = rng.normal(0.0, 30.0, 7)
        alpha = force_scale(rest, force, limit)
        assert 0.0 <= alpha <= 1.0
        assert np.all(np.abs(rest + alpha * force) <= limit + 1e-9)
        if alpha < 1.0:  # any larger fraction breaks a limit
            assert np.any(np.abs(rest + (alpha + 1e-6) * force) > limit)


def test_force_controller_decouples_the_wrist_and_keeps_orientation_torque_under_saturation():
    """With the decoupling moment, a tip force gives no angular acceleration of the pen (from
    rest, q̈ = M⁻¹ τ_f); without it, it spins the wrist. A force beyond the wrist's torque
    budget is scaled down, leaving the orientation and posture torques intact."""
    from gamp_drake.systems.controllers import CartesianForceController
    plant = MultibodyPlant(0.0)
    panda = add_panda(plant)
    plant.Finalize()
    pen = panda.frames["pen_tip"]
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, Q_REFERENCE)
    from pydrake.multibody.tree import JacobianWrtVariable
    J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, pen, np.zeros(3),
                                          plant.world_frame(), plant.world_frame())
    M = plant.CalcMassMatrix(context)
    f = np.array([20.0, -10.0, 5.0])
    angular = {}
    for decouple in (True, False):
        ctrl = CartesianForceController(plant, panda.model, pen, decouple_orientation=decouple)
        cc = ctrl.CreateDefaultContext()
        ctrl.GetInputPort("robot_state").FixValue(cc, np.concatenate([Q_REFERENCE, np.zeros(7)]))
        torques = []
        for force in (f, np.zeros(3)):
            ctrl.GetInputPort("force").FixValue(cc, force)
            torques.append(ctrl.GetOutputPort("torque").Eval(cc).copy())
        qdd = np.linalg.solve(M, torques[0] - torques[1])
        angular[decouple] = np.linalg.norm(J[:3] @ qdd)
        linear = J[3:] @ qdd
        assert linear @ f > 0  # the tip accelerates along the force
    assert angular[True] < 1e-8 * angular[False] + 1e-9 and angular[False] > 1.0
    ctrl = CartesianForceController(plant, panda.model, pen)
    cc = ctrl.CreateDefaultContext()
    ctrl.GetInputPort("robot_state").FixValue(cc, np.concatenate([Q_REFERENCE, np.zeros(7)]))
    ctrl.GetInputPort("force").FixValue(cc, np.zeros(3))
    rest = ctrl.GetOutputPort("torque").Eval(cc).copy()
    ctrl.GetInputPort("force").FixValue(cc, 1e4 * f)  # far beyond every limit
    saturated = ctrl.GetOutputPort("torque").Eval(cc)
    assert np.all(np.abs(saturated) <= TORQUE_LIMIT + 1e-9)
    tau_force = saturated - rest  # α τ_f: parallel to the unsaturated force's torque
    ctrl.GetInputPort("force").FixValue(cc, f)
    direction = ctrl.GetOutputPort("torque").Eval(cc) - rest
    cos = tau_force @ direction / (np.linalg.norm(tau_force) * np.linalg.norm(direction))
    assert cos > 1 - 1e-9 and np.any(np.isclose(np.abs(saturated), TORQUE_LIMIT))


def test_exploration_noise_is_held_for_the_model_step():
    """The policy's noise source is redrawn every noise_period (default: the 10 ms record
    period), not every 1 ms policy update; a period below the policy's is refused."""
    from gamp_drake.systems.hardware import scripted_letter_policy
    tip = reference_tip_position()
    path = np.zeros((20, 2))
    policy, _ = scripted_letter_policy(path, 0.01, tip, tip[2] + 0.05)
    hw = build_hardware_diagram(policy, 0.2)
    sim = Simulator(hw.diagram)
    ctx = sim.get_mutable_context()
    from pydrake.common import RandomGenerator
    hw.diagram.SetRandomContext(ctx, RandomGenerator(3))
    noise = hw.diagram.GetSubsystemByName("policy_noise")
    sim.Initialize()
    samples = []
    for t in (0.0015, 0.0045, 0.0085, 0.0115, 0.0145):
        sim.AdvanceTo(t)
        samples.append(noise.get_output_port().Eval(noise.GetMyContextFromRoot(ctx)).copy())
    np.testing.assert_array_equal(samples[0], samples[1])
    np.testing.assert_array_equal(samples[1], samples[2])
    assert not np.allclose(samples[2], samples[3])
    np.testing.assert_array_equal(samples[3], samples[4])
    with pytest.raises(ValueError, match="noise_period"):
        build_hardware_diagram(policy, 0.2, noise_period=1e-4)


def test_panda_draw_config_names_bad_fields(data_dir):
    from gamp_drake.experiments.panda_draw import PandaDrawConfig, load_task
    with pytest.raises(ValueError, match="environment"):
        PandaDrawConfig(environment="moon")
    with pytest.raises(ValueError, match="push_force"):
        PandaDrawConfig(environment="push", push_force=-1.0)
    with pytest.raises(ValueError, match="push_control.*'push'"):
        PandaDrawConfig(environment="free", push_control=True)
    _, setup, _ = load_task(PandaDrawConfig(environment="push", push_force=30.0, push_duration=0.1,
                                            data_dir=str(data_dir)))
    assert setup.push == {"n_pushes": 2, "magnitude": 30.0, "duration": 0.1}


def test_panda_draw_single_model_seeds_are_apart_across_run_seeds():
    from gamp_drake.experiments.panda_draw import PandaDrawConfig
    singles = [PandaDrawConfig(seed=s).single_model_seed(k) for s in range(3) for k in range(3)]
    assert len(set(singles)) == 9 and min(singles) >= 1_000  # no two runs share an initialization
    assert PandaDrawConfig(seed=2).single_model_seed(0) == 1_002


@pytest.mark.slow
def test_simulation_in_the_loop_tutorial_runs_top_to_bottom(monkeypatch, tmp_path):
    import runpy
    from pathlib import Path
    monkeypatch.setenv("TUTORIAL_STEPS", "10")
    monkeypatch.setenv("TUTORIAL_EXECUTIONS", "3")
    monkeypatch.setenv("TUTORIAL_OUT", str(tmp_path / "loop.png"))
    ns = runpy.run_path(str(Path(__file__).resolve().parents[1] / "notebooks" / "03_simulation_in_the_loop.py"))
    assert ns["figures"]["n_used"] == 3 and ns["drake_samples"].shape == (3, 200, 6)
    assert (tmp_path / "loop.png").stat().st_size > 10_000


def test_panda_draw_commands_in_the_discriminator_on_the_paper(tmp_path, data_dir):
    """features="state_control": the policy update and the executions' monitor score [ξ, u] (the
    monitor follows the models' width) and every iteration reports the mean command per axis
    beside the demos' (on the paper the demos press with 8 N); a policy with a trajectory latent
    and the summed loss run through the same loop."""
    import json
    from gamp_drake.experiments.cli import main
    out = tmp_path / "pd"
    assert main(["panda-draw", "--out", str(out), "--data-dir", str(data_dir), "--env", "paper",
                 "--iterations", "1", "--ensemble", "2", "--executions", "3", "--heldout-executions", "0",
                 "--policy-iterations", "3", "--dynamics-iterations", "3", "--single-inits", "0", "--no-html",
                 "--no-progress", "--features", "state_control", "--n-latent", "2", "--time-reduction", "sum"]) == 0
    it = json.loads((out / "results.json").read_text())["iterations"][0]
    # The latent and the loss's reduction reach the policy Algorithm 2 trains and executes.
    from gamp_drake.policies.time_feedback import latent_size
    from gamp_drake.training import load_checkpoint
    policy, config, _ = load_checkpoint(out / "paper_checkpoint.pt")
    assert latent_size(policy) == 2 and config["n_latent"] == 2 and config["time_reduction"] == "sum"
    assert len(it["mean_command"]) == 3 and len(it["demo_mean_command"]) == 3
    assert abs(it["demo_mean_command"][2] + 8.0) < 0.5  # the press, added to the demos' commands
    assert len(it["log_dq"]) == 3 and all(np.isfinite(it["log_dq"]))
    from gamp_drake.experiments.panda_draw import PandaDrawConfig
    with pytest.raises(ValueError, match="features"):
        PandaDrawConfig(features="commands")
