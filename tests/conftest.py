import os
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path | None:
    """The real demonstration data: $GAMP_DATA_DIR, else ../shared/data beside the checkout."""
    candidates = [os.environ.get("GAMP_DATA_DIR"), REPO.parent / "shared" / "data"]
    for c in candidates:
        if c and (Path(c) / "letters2d").is_dir():
            return Path(c)
    return None


@pytest.fixture(scope="session")
def data_dir():
    path = shared_data_dir()
    if path is None:
        pytest.skip("real letters data not found (set GAMP_DATA_DIR to the folder holding letters2d/)")
    return path


@pytest.fixture(scope="session")
def letter_g(data_dir):
    from gamp_drake.data import load_letters
    return load_letters(data_dir, "G")["G"]


@pytest.fixture
def synthetic_demos():
    """Smooth 2-D curves with random offsets and amplitude (unit tests only)."""
    from gamp_drake.data import Demonstrations
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 100)
    pos = np.stack([np.stack([0.2 * np.sin(2 * np.pi * t) * (1 + 0.1 * rng.standard_normal()),
                              0.2 * np.cos(2 * np.pi * t) + 0.01 * rng.standard_normal()], -1)
                    for _ in range(8)])
    return Demonstrations.from_positions(pos, 0.01, name="synthetic")


@pytest.fixture(scope="session")
def painting_demos():
    """Three painting demonstrations (seed 0) and the painting's task maps, shared by the tests
    of the painting and of its compiled rollout."""
    from gamp_drake.data.painting import build_painting_dataset
    return build_painting_dataset(3, seed=0)


@pytest.fixture(scope="session")
def painting_maps():
    from gamp_drake.systems.painting import painting_task_maps
    return painting_task_maps()
