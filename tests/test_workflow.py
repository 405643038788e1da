"""The user's own workflow on the command line: import → train → simulate → refine, with the
files the README names, and their errors."""

import json

import numpy as np
import pytest
import torch

import gamp_drake as gd
from gamp_drake.experiments.cli import build_parser, main
from gamp_drake.taskspaces import planar_pose_context


def figure_eight(n=6, T=120, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, T)
    return np.stack([np.stack([0.2 * a * np.sin(t + p), 0.1 * a * np.sin(2 * (t + p))], -1) + rng.normal(0, 0.005, 2)
                     for a, p in zip(rng.uniform(0.9, 1.1, n), rng.uniform(-0.05, 0.05, n))])


def test_help_shows_every_default():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name in ("import", "train", "simulate", "refine"):
        text = " ".join(sub.choices[name].format_help().split())
        options = [a for a in sub.choices[name]._actions if a.option_strings and a.dest != "help"]
        assert text.count("(default:") >= len(options), name


def test_import_sources(tmp_path, data_dir):
    pos = figure_eight()
    np.save(tmp_path / "f8.npy", pos)
    for i, demo in enumerate(pos[:3]):
        np.savetxt(tmp_path / f"d{i}.csv", demo, delimiter=",", header="x,y", comments="")
    assert main(["import", "--npy", str(tmp_path / "f8.npy"), "--dt", "0.01", "--out", str(tmp_path / "a.npz")]) == 0
    assert main(["import", "--csv", *(str(tmp_path / f"d{i}.csv") for i in range(3)), "--dt", "0.01",
                 "--out", str(tmp_path / "b.npz")]) == 0
    a, b = gd.Demonstrations.load(tmp_path / "a.npz"), gd.Demonstrations.load(tmp_path / "b.npz")
    np.testing.assert_allclose(a.positions[:3], b.positions, atol=1e-12)
    assert main(["import", "--lasa", "GShape", "--plane", "panda", "--out", str(tmp_path / "p.npz")]) == 0
    panda = gd.Demonstrations.load(tmp_path / "p.npz")
    assert panda.state_dim == 6 and np.ptp(panda.positions[..., 2]) == 0.0
    mat = sorted((data_dir / "letters2d").glob("G.mat"))[0]
    assert main(["import", "--mat", str(mat), "--out", str(tmp_path / "g.npz")]) == 2  # no --scale
    assert main(["import", "--mat", str(mat), "--scale", "0.01", "--out", str(tmp_path / "g.npz")]) == 0
    g30 = gd.load_letters(data_dir, "G")["G"]
    np.testing.assert_allclose(gd.Demonstrations.load(tmp_path / "g.npz").positions, g30.positions * 0.3, rtol=1e-12)
    assert main(["import", "--npy", str(tmp_path / "f8.npy"), "--out", str(tmp_path / "c.npz")]) == 2  # no --dt
    np.save(tmp_path / "flat.npy", pos[0])
    assert main(["import", "--npy", str(tmp_path / "flat.npy"), "--dt", "0.01", "--out", str(tmp_path / "c.npz")]) == 2
    np.save(tmp_path / "ctx.npy", np.zeros((2, 6)))
    assert main(["import", "--npy", str(tmp_path / "f8.npy"), "--dt", "0.01", "--context", str(tmp_path / "ctx.npy"),
                 "--out", str(tmp_path / "c.npz")]) == 2  # one context per demo expected


@pytest.mark.slow
def test_train_simulate_refine_on_own_data(tmp_path, capsys):
    np.save(tmp_path / "f8.npy", figure_eight())
    assert main(["import", "--npy", str(tmp_path / "f8.npy"), "--dt", "0.01", "--out", str(tmp_path / "f8.npz")]) == 0
    run = tmp_path / "run"
    assert main(["train", "--demos", str(tmp_path / "f8.npz"), "--iterations", "200", "--seed", "0",
                 "--out", str(run), "--no-progress"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iterations"] == 200 and summary["setup_seconds"] >= 0 and summary["train_seconds"] > 0
    assert set(summary["metrics"]) == {"theta1", "theta2", "theta3"} and summary["metrics"]["theta1"]["bd"] < 3
    for name in ("samples.png", "loss.png"):
        assert (run / name).stat().st_size > 10_000
    sim = tmp_path / "sim"
    assert main(["simulate", "--model", str(run / "model.gamp"), "--out", str(sim), "--executions", "4"]) == 0
    report = json.loads((sim / "simulation.json").read_text())
    assert report["n_used"] == 4 and gd.Demonstrations.load(sim / "executions.npz").n_demos == 4
    html = (sim / "simulation.html").read_text()
    assert len(html) > 100_000 and "<script" in html
    assert main(["simulate", "--model", str(run / "model.gamp"), "--out", str(tmp_path / "bad"),
                 "--robot", "panda"]) == 2  # a 2-D model on the Panda: a clear error
    assert "3-D" in capsys.readouterr().err
    refined = tmp_path / "refined"
    assert main(["refine", "--model", str(run / "model.gamp"), "--robot", "pointmass", "--mass", "2",
                 "--policy-iterations", "60", "--dynamics-iterations", "60", "--executions", "6",
                 "--out", str(refined), "--no-progress"]) == 0
    report = json.loads((refined / "refine.json").read_text())
    assert report["robot"] == "pointmass" and report["real_mass"] == 2.0
    assert report["final"]["policy_iterations"] == 60
    assert gd.load(refined / "model.gamp").is_ensemble and (refined / "refine.png").stat().st_size > 10_000


def test_simulate_a_product_model_at_the_demos_poses(tmp_path):
    rng = np.random.default_rng(1)
    poses = [(rng.uniform(-0.2, 0.2, 2), rng.uniform(-1, 1)) for _ in range(4)]
    t = np.linspace(0, 1, 40)
    rot = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    local = np.stack([0.1 * t, 0.05 * np.sin(np.pi * t)], -1)
    pos = np.stack([p + local @ rot(a).T + rng.normal(0, 0.003, (40, 2)).cumsum(0) * 0.1 for p, a in poses])
    np.save(tmp_path / "pos.npy", pos)
    np.save(tmp_path / "ctx.npy", np.stack([planar_pose_context(p, a) for p, a in poses]))
    assert main(["import", "--npy", str(tmp_path / "pos.npy"), "--dt", "0.02", "--context", str(tmp_path / "ctx.npy"),
                 "--out", str(tmp_path / "d.npz")]) == 0
    model = gd.fit(gd.Demonstrations.load(tmp_path / "d.npz"), iterations=3, policy="product", hidden=(8,),
                   imitation_iterations=5, progress=False)
    model.save(tmp_path / "m.gamp")
    assert main(["simulate", "--model", str(tmp_path / "m.gamp"), "--out", str(tmp_path / "sim"),
                 "--executions", "4", "--deterministic"]) == 0
    # Default samples of a context model: each demo's pose with its own start.
    x, _ = model.sample(4, deterministic=True)
    np.testing.assert_array_equal(x[:, 0], model.demos.state[:, 0])


def test_refine_warns_about_identical_executions(tmp_path):
    demos = gd.Demonstrations.from_positions(figure_eight(T=60), 0.02)
    model = gd.fit(demos, iterations=5, progress=False)
    frozen = demos.state[0]

    def execute(m, n, seed):  # a user bug: the same buffer returned n times
        return gd.Demonstrations(np.repeat(frozen[None], n, 0), np.zeros((n, m.n_steps, 2)), m.dt)
    with pytest.warns(UserWarning, match="identical"):
        gd.refine(model, execute, executions=3, policy_iterations=2, dynamics_iterations=2, n_members=2,
                  progress=False)


def test_evaluate_of_a_refined_model_skips_the_force_noise_environment(tmp_path):
    demos = gd.Demonstrations.from_positions(figure_eight(T=60), 0.02)
    model = gd.fit(demos, iterations=5, progress=False)
    refined = model.with_policy(model.policy, dynamics=gd.PerturbedPointMassEnsemble(
        2, 2, model.dt, 1.0, (8,), 0.1, demos.state, 0.1, seed=0))
    metrics = refined.evaluate()
    assert "skipped" in metrics["theta2"] and "bd" in metrics["theta1"] and "bd" in metrics["theta3"]


def test_several_seeds_give_their_mean_and_each_run(tmp_path, data_dir):
    import json
    from gamp_drake.experiments.cli import main
    out = tmp_path / "r.json"
    assert main(["letters", "--data-dir", str(data_dir), "--letters", "G", "--seconds", "5", "--iterations", "20",
                 "--methods", "gamp,promp", "--eval-samples", "5", "--seeds", "0,1", "--out", str(out),
                 "--no-progress"]) == 0
    combined = json.loads(out.read_text())
    runs = [json.loads((tmp_path / f"r.seed{s}.json").read_text()) for s in (0, 1)]
    assert combined["seeds"] == [0, 1] and [r["config"]["seed"] for r in combined["per_seed"]] == [0, 1]
    bd = [r["letters"]["G"]["gamp"]["theta2"]["bd"] for r in runs]
    assert bd[0] != bd[1]
    assert combined["letters"]["G"]["gamp"]["theta2"]["bd"] == pytest.approx(np.mean(bd))
    assert combined["iterations"]["G"] == 20 and combined["config"]["letters"] == ["G"]
    assert main(["letters", "--data-dir", str(data_dir), "--letters", "G", "--seeds", "1,1", "--iterations", "5",
                 "--out", str(tmp_path / "x.json")]) == 2


def test_letters_cli_starts_the_latent_as_asked(tmp_path, data_dir, capsys):
    from gamp_drake.experiments.letters import LettersConfig, build_gamp, load_dataset
    out = tmp_path / "demos.json"
    assert main(["letters", "--data-dir", str(data_dir), "--letters", "G", "--iterations", "5", "--methods", "gamp",
                 "--eval-samples", "5", "--latent-init", "demos", "--out", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["config"]["latent_init"] == "demos"
    demos = load_dataset(LettersConfig(data_dir=str(data_dir), letters=["G"]))["G"]
    weights = {}
    for init in ("zero", "demos"):
        config = LettersConfig(data_dir=str(data_dir), letters=["G"], iterations=5, latent_init=init)
        weights[init] = float(build_gamp(demos, config).policy.latent_weights.detach().abs().max())
    assert weights["zero"] == 0.0 < weights["demos"]
    # after behaviour cloning the latent is the one its gains hold, not the initial gains'
    policy = build_gamp(demos, LettersConfig(data_dir=str(data_dir), letters=["G"], iterations=5, latent_init="demos",
                                             bc_init=True)).policy
    after_bc = policy.latent_weights.detach().clone()
    policy.initialize_latent(demos)
    torch.testing.assert_close(policy.latent_weights.detach(), after_bc, rtol=0, atol=1e-12)
    assert LettersConfig(letters=["G"], iterations=5).latent_init == "zero"
    # the config is the one validator: exit 2 and the field's name, before any work
    assert main(["letters", "--data-dir", str(data_dir), "--letters", "G", "--iterations", "5",
                 "--latent-init", "pca", "--out", str(tmp_path / "x.json")]) == 2
    assert "latent_init" in capsys.readouterr().err and not (tmp_path / "x.json").exists()


def test_mean_over_seeds_keeps_the_structure():
    from gamp_drake.experiments.common import mean_over_seeds
    runs = [{"a": 1.0, "b": [1, 2], "c": "x", "d": {"e": None, "f": 2}, "g": [1], "flag": True},
            {"a": 3.0, "b": [3, 4], "c": "y", "d": {"e": 4.0, "f": 4}, "g": [1, 2], "flag": False}]
    out = mean_over_seeds(runs)
    assert out["a"] == 2.0 and out["b"] == [2.0, 3.0] and out["c"] == "x" and out["g"] == [1] and out["flag"] is True
    assert np.isnan(out["d"]["e"]) and out["d"]["f"] == 3.0
