"""The wheel is self-contained: it carries the robot/scene models (the repository's top-level models/,
mapped to gamp_drake/models in pyproject.toml), and a non-editable install loads the Panda from them."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# Runs in the fresh venv, from a folder outside the repository; prints what the parent asserts on.
CHILD = r"""
import json, sys
import gamp_drake
from gamp_drake.systems import MODELS_DIR, PANDA_URDF, add_panda, add_scene_model
from pydrake.multibody.plant import MultibodyPlant

plant = MultibodyPlant(0.0)
panda = add_panda(plant)
plant.Finalize()
plant2 = MultibodyPlant(0.0)
table = add_scene_model(plant2, "table")
plant2.Finalize()
print(json.dumps({
    "prefix": sys.prefix,
    "gamp_file": gamp_drake.__file__,
    "models_dir": str(MODELS_DIR),
    "urdf_is_file": PANDA_URDF.is_file(),
    "num_positions": plant.num_positions(),
    "num_actuated_dofs": plant.num_actuated_dofs(),
    "num_actuators": plant.num_actuators(),
    "pen_tip": panda.frames["pen_tip"].name(),
    "table_bodies": len(plant2.GetBodyIndices(table)),
    "editable_modules": sorted(m for m in sys.modules if m.startswith("__editable__")),
}))
"""


def run(cmd, **kwargs):
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=120, **kwargs)
    shown = " ".join(str(c) for c in cmd)[:160]
    assert proc.returncode == 0, f"{shown} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def source_of(name: str) -> Path:
    """Where a wheel entry comes from in the repository (gamp_drake/models/... is models/...)."""
    prefix = "gamp_drake/models/"
    return REPO / ("models/" + name[len(prefix):] if name.startswith(prefix) else name)


def test_wheel_ships_models_and_loads_panda_when_installed(tmp_path):
    # Build the wheel from the working tree, as `pip wheel .` would (in-tree: setuptools writes build/).
    build_dir_existed = (REPO / "build").exists()
    wheels = tmp_path / "wheels"
    try:
        run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", wheels, REPO])
    finally:
        if not build_dir_existed:  # leave the checkout as we found it
            shutil.rmtree(REPO / "build", ignore_errors=True)
    (wheel,) = wheels.glob("gamp_drake-*.whl")

    names = [n for n in zipfile.ZipFile(wheel).namelist() if not n.endswith("/")]
    models = sorted(p.name for p in (REPO / "models").iterdir() if p.is_file())
    assert "panda.urdf" in models
    for m in models:
        assert f"gamp_drake/models/{m}" in names, f"models/{m} missing from the wheel"
    # Nothing but the package and its metadata (no out/, build/, .venv, notebooks/, tests/ ...).
    assert {n.split("/")[0] for n in names} == {"gamp_drake", wheel.name.split("-py")[0] + ".dist-info"}
    packaged = {n for n in names if n.startswith("gamp_drake/")}
    sources = {p.relative_to(REPO).as_posix() for p in (REPO / "gamp_drake").rglob("*.py")
               if "__pycache__" not in p.parts}
    assert not sources - packaged, f"modules left out of the wheel (add their package to pyproject.toml): " \
                                   f"{sorted(sources - packaged)}"
    stale = sorted(n for n in packaged if not source_of(n).is_file())
    assert not stale, f"wheel holds files with no source (stale build/ folder?): {stale}"

    # A fresh venv holding only the wheel (non-editable); the dependencies come from this interpreter's
    # site-packages through a path line in a .pth, which adds the folder to sys.path without processing
    # the .pth files in it, so the editable gamp_drake finder installed there stays inactive.
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv])
    python = venv / "bin" / "python"
    run([sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", "--no-index", wheel])
    site_packages = Path(run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).strip())
    deps = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (site_packages / "_gamp_test_deps.pth").write_text("".join(f"{d}\n" for d in deps))

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env["PYTHONNOUSERSITE"] = "1"
    out = json.loads(run([python, "-c", CHILD], cwd=elsewhere, env=env).strip().splitlines()[-1])

    assert Path(out["prefix"]).resolve() == venv.resolve()
    assert out["editable_modules"] == []
    gamp_file, models_dir = Path(out["gamp_file"]).resolve(), Path(out["models_dir"]).resolve()
    site_packages = site_packages.resolve()
    assert gamp_file.is_relative_to(site_packages) and not gamp_file.is_relative_to(REPO)
    assert models_dir == site_packages / "gamp_drake" / "models"
    assert out["urdf_is_file"]
    assert out["num_positions"] == 7
    assert out["num_actuated_dofs"] == 7 and out["num_actuators"] == 7
    assert out["pen_tip"] == "pen_tip"
    assert out["table_bodies"] >= 1
