import numpy as np
import pytest
import scipy.io

from gamp_drake.data import (FORMAT_VERSION, Demonstrations, DemonstrationsError, load_lasa,
                             load_letter_file, load_letters)


def make(n=3, t=10, d=4, du=2, **kw):
    rng = np.random.default_rng(1)
    return dict(state=rng.standard_normal((n, t, d)), control=rng.standard_normal((n, t, du)),
                dt=0.01, **kw)


def test_round_trip(tmp_path):
    demos = Demonstrations(**make(context=np.arange(6.0).reshape(3, 2)), name="X",
                           metadata={"source": "test"})
    path = demos.save(tmp_path / "d.npz")
    back = Demonstrations.load(path)
    np.testing.assert_array_equal(back.state, demos.state)
    np.testing.assert_array_equal(back.control, demos.control)
    np.testing.assert_array_equal(back.context, demos.context)
    assert back.dt == demos.dt and back.name == "X" and back.metadata == {"source": "test"}


def test_round_trip_without_context(tmp_path):
    demos = Demonstrations(**make())
    back = Demonstrations.load(demos.save(tmp_path / "d.npz"))
    assert back.context is None and back.n_demos == 3 and back.n_steps == 10


@pytest.mark.parametrize("change, message", [
    (lambda k: k.update(state=k["state"][0]), "state: expected rank 3"),
    (lambda k: k.update(control=k["control"][0]), "control: expected rank 3"),
    (lambda k: k["state"].__setitem__((1, 2, 0), np.nan), "state: non-finite value .* demo 1, step 2, dim 0"),
    (lambda k: k["control"].__setitem__((0, 3, 1), np.inf), "control: non-finite value .* demo 0, step 3"),
    (lambda k: k.update(dt=0.0), "dt: expected a positive number"),
    (lambda k: k.update(dt=-1), "dt: expected a positive number"),
    (lambda k: k.update(state=k["state"][:1], control=k["control"][:1]), "need at least 2 demonstrations"),
    (lambda k: k.update(control=k["control"][:, :5]), r"control: expected \(n_demos, n_steps\) = \(3, 10\)"),
    (lambda k: k.update(context=np.zeros((2, 2))), r"context: expected shape \(n_demos=3"),
])
def test_bad_input_names_the_field(change, message):
    kwargs = make()
    change(kwargs)
    with pytest.raises(DemonstrationsError, match=message):
        Demonstrations(**kwargs)


def test_ragged_lists_rejected():
    with pytest.raises(DemonstrationsError, match="state: ragged demonstrations"):
        Demonstrations(state=[np.zeros((5, 2)), np.zeros((6, 2))], control=np.zeros((2, 5, 1)), dt=0.1)


def test_unknown_format_version(tmp_path):
    path = tmp_path / "d.npz"
    Demonstrations(**make()).save(path)
    with np.load(path) as f:
        arrays = dict(f)
    arrays["format_version"] = np.int64(FORMAT_VERSION + 1)
    np.savez(path, **arrays)
    with pytest.raises(DemonstrationsError, match="format_version: .* has version 2"):
        Demonstrations.load(path)


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "d.npz"
    good = Demonstrations(**make())
    good.save(path)
    before = path.read_bytes()

    def broken(*args, **kwargs):
        raise OSError("disk full")
    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="disk full"):
        Demonstrations(**make(n=4)).save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no temporary left behind


def test_from_positions_derivatives():
    t = np.linspace(0, 1, 101)
    pos = np.stack([np.stack([t ** 2, np.sin(t)], -1)] * 2)
    demos = Demonstrations.from_positions(pos, 0.01)
    # Interior points of central differences are exact for the quadratic.
    np.testing.assert_allclose(demos.velocities[0, 1:-1, 0], 2 * t[1:-1], atol=1e-10)
    np.testing.assert_allclose(demos.control[0, 2:-2, 0], 2.0, atol=1e-8)


def _write_letter(path, n=3, T=50, ragged=False):
    rng = np.random.default_rng(0)
    dtype = [("pos", "O"), ("vel", "O"), ("acc", "O")]
    demos = np.empty((1, n), dtype=dtype)
    for i in range(n):
        length = T + (i if ragged else 0)
        pos = rng.standard_normal((2, length)).cumsum(1)
        vel = np.gradient(pos, 0.01, axis=1)
        demos[0, i] = (pos, vel, np.gradient(vel, 0.01, axis=1))
    scipy.io.savemat(path, {"demos": demos})


def test_letter_loader_scale_and_subset(tmp_path):
    _write_letter(tmp_path / "Z.mat")
    _write_letter(tmp_path / "B.mat", n=4)
    raw = scipy.io.loadmat(tmp_path / "Z.mat")["demos"]
    letters = load_letters(tmp_path)
    assert sorted(letters) == ["B", "Z"]
    z = letters["Z"]
    np.testing.assert_allclose(z.positions[1], raw[0, 1]["pos"].T / 30)
    np.testing.assert_allclose(z.control[1], raw[0, 1]["acc"].T / 30)
    assert z.dt == 0.01 and z.state.shape == (3, 50, 4)
    assert list(load_letters(tmp_path, "B")) == ["B"]
    with pytest.raises(FileNotFoundError, match=r"letters \['Q'\] not in"):
        load_letters(tmp_path, "Q")


def test_letter_loader_errors(tmp_path):
    _write_letter(tmp_path / "R.mat", ragged=True)
    with pytest.raises(DemonstrationsError, match="ragged"):
        load_letter_file(tmp_path / "R.mat")
    (tmp_path / "bad.mat").write_text("not matlab")
    with pytest.raises(DemonstrationsError, match="not a MATLAB file"):
        load_letter_file(tmp_path / "bad.mat")
    scipy.io.savemat(tmp_path / "nodemos.mat", {"x": 1})
    with pytest.raises(DemonstrationsError, match="demos: .* has no 'demos'"):
        load_letter_file(tmp_path / "nodemos.mat")


def test_real_letters(data_dir):
    letters = load_letters(data_dir)
    assert len(letters) == 14
    g = letters["G"]
    assert g.state.shape == (13, 200, 4) and g.control.shape == (13, 200, 2)
    assert 0.2 < np.abs(g.positions).max() < 0.5  # the paper's scale, about ±0.35 m
    # Stored velocities are the time gradient of the positions at dt = 0.01 s.
    np.testing.assert_allclose(np.gradient(g.positions, 0.01, axis=1), g.velocities, atol=1e-9)


def test_lasa_resampled():
    shapes = load_lasa(["GShape"], n_steps=120, dt=0.02)
    g = shapes["GShape"]
    assert g.state.shape == (7, 120, 4) and g.dt == 0.02
    np.testing.assert_allclose(g.positions[:, -1], 0.0, atol=1e-9)  # LASA motions end at the origin
    with pytest.raises(FileNotFoundError, match="LASA shape 'Nope' not found"):
        load_lasa(["Nope"])
