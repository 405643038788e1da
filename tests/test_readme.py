"""The README's Python blocks run as written, in order, in a fresh folder (the API block
writes f8.gamp, which the Drake and refine blocks read)."""

import re

import numpy as np

import pytest

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def readme_blocks():
    text = (REPO / "README.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_has_the_api_drake_and_refine_blocks():
    blocks = readme_blocks()
    assert len(blocks) == 4
    assert "gd.fit(demos, seconds=10, seed=0)" in blocks[0] and "gd.load(\"f8.gamp\")" in blocks[0]
    assert "add_policy(builder, model)" in blocks[1] and "gd.refine(" in blocks[2]
    assert "RayExecutor(" in blocks[3]


@pytest.mark.slow
def test_readme_blocks_run_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace = {}
    for i, block in enumerate(readme_blocks()):
        exec(compile(block, f"README.md python block {i}", "exec"), namespace)
    model = namespace["model"]
    assert model.is_ensemble  # the refine block ran
    report = namespace["report"]
    first = report["iterations"][0]
    # What refine learns about the heavier system (the wall-clock budgets make the policy's own
    # figures vary run to run; test_api checks them with iteration caps).
    assert first["model_vs_real_bd_after"] < first["model_vs_real_bd_before"]
    assert np.mean(model.dynamics.apparent_mass.detach().numpy()) > 1.5  # the real mass is 2 kg, the model's 1
    assert np.isfinite(report["final"]["real"]["bd"]) and report["final"]["n_used"] == 10
    assert (tmp_path / "f8.gamp").is_file()
    runs = namespace["runs"]  # the cluster block: the refined model's runs on a local Ray, in order
    assert len(runs) == 8 and all(r.stopped is None for r in runs)
    np.testing.assert_array_equal(runs[3].state, namespace["execute"](model, 1, 3)[0].state)
