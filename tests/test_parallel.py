"""The local executor: results in input order, every item accounted for (an exception, a
SystemExit, a dead worker, a time limit), never a hang."""

import os
import signal
import time

import pytest

from gamp_drake.parallel import LocalExecutor, TaskFailure


def square_or_fail(x):
    if x == "raise":
        raise ValueError("bad item")
    if x == "exit":
        raise SystemExit("a Drake assertion")
    if x == "die":
        os.kill(os.getpid(), signal.SIGKILL)
    if x == "hang":
        time.sleep(60)
    if isinstance(x, float):  # a task of x seconds
        time.sleep(x)
        return x
    return x * x


@pytest.mark.parametrize("workers", [1, 2])
def test_results_in_order_with_failures_reported(workers):
    items = [3, "raise", 4, "exit", 5] + (["die"] if workers > 1 else [])
    results = LocalExecutor(workers).map(square_or_fail, items)
    assert results[0] == 9 and results[2] == 16 and results[4] == 25
    assert isinstance(results[1], TaskFailure) and "bad item" in results[1].message
    assert isinstance(results[3], TaskFailure) and "SystemExit" in results[3].message
    if workers > 1:
        assert isinstance(results[5], TaskFailure) and "worker died" in results[5].message


def test_an_item_over_its_time_limit_is_reported_and_the_map_returns():
    start = time.monotonic()
    results = LocalExecutor(2, time_limit=1.0).map(square_or_fail, [2, "hang", 3, "hang", 4])
    assert time.monotonic() - start < 10
    assert results[0] == 4 and results[2] == 9 and results[4] == 16
    assert all(isinstance(results[i], TaskFailure) and "time limit" in results[i].message for i in (1, 3))


def test_closures_are_inherited_not_pickled():
    offset = 10
    assert LocalExecutor(2).map(lambda x: x + offset, range(5)) == [10, 11, 12, 13, 14]


@pytest.mark.parametrize("kwargs", [{"workers": 0}, {"workers": 1.5}, {"time_limit": 0.0},
                                    {"time_limit": float("inf")}, {"time_limit": float("nan")}])
def test_bad_settings(kwargs):
    with pytest.raises(ValueError):
        LocalExecutor(**kwargs)


def test_a_single_item_keeps_its_time_limit():
    start = time.monotonic()
    (result,) = LocalExecutor(2, time_limit=0.5).map(square_or_fail, ["hang"])
    assert isinstance(result, TaskFailure) and "time limit" in result.message
    assert time.monotonic() - start < 5


def die_once(path):
    """Kills its worker the first time (a marker file remembers), returns the next time."""
    marker = f"{path}.seen"
    if not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return "ran"


def test_an_item_whose_worker_died_is_run_again_then_reported(tmp_path):
    seen = []
    results = LocalExecutor(2, retries=1).map(
        lambda x: die_once(x) if isinstance(x, str) and x.startswith("/") else square_or_fail(x),
        [str(tmp_path / "a"), 3, "die"], on_result=lambda i, r: seen.append(i))
    assert results[0] == "ran" and results[1] == 9
    assert isinstance(results[2], TaskFailure) and "2 time(s)" in results[2].message
    assert sorted(seen) == [0, 1, 2]  # every item reported once
    (result,) = LocalExecutor(2, retries=0).map(square_or_fail, ["die"])
    assert isinstance(result, TaskFailure) and "1 time(s)" in result.message


def test_results_are_handed_over_as_they_finish():
    order = []
    LocalExecutor(2).map(time.sleep, [1.0, 0.1, 0.1], on_result=lambda i, r: order.append(i))
    assert order[-1] == 0 and sorted(order) == [0, 1, 2]
    order.clear()
    LocalExecutor(1).map(square_or_fail, [1, 2, "raise"], on_result=lambda i, r: order.append((i, r)))
    assert [i for i, _ in order] == [0, 1, 2] and isinstance(order[2][1], TaskFailure)


def test_choosing_an_executor_by_name():
    from gamp_drake.parallel import RayExecutor, as_executor, make_executor
    assert isinstance(make_executor("local", workers=3), LocalExecutor) and make_executor("local").workers == 2
    assert isinstance(make_executor("ray", workers=2), RayExecutor)  # nothing starts before the first map
    with pytest.raises(ValueError, match="executor"):
        make_executor("dask")
    with pytest.raises(ValueError, match="ray_address"):
        make_executor("local", address="auto")
    with pytest.raises(ValueError, match="retries"):
        LocalExecutor(2, retries=-1)
    assert as_executor(None).workers == 2 and as_executor(1).workers == 1
    with pytest.raises(TypeError, match="executor"):
        as_executor("local")


def test_units_run_on_an_executor_are_merged_and_failures_recorded(tmp_path):
    import json
    from gamp_drake.experiments.common import run_units

    def unit(name, value):
        if value is None:
            raise ValueError(f"{name} is broken")
        return {"done": {name: value}, "extra": {name: value * 2}}
    units = {"a": lambda: unit("a", 1), "b": lambda: unit("b", None), "c": lambda: unit("c", 3),
             "d": lambda: None}  # on an executor a unit must return its part
    for executor in (LocalExecutor(2), None):
        results = {"done": {}}
        if executor is None:
            units.pop("d")
        run_units(units, results, "done", tmp_path / "r.json", log=lambda *_: None, executor=executor)
        assert results["done"] == {"a": 1, "c": 3} and results["extra"] == {"a": 2, "c": 6}
        assert "b is broken" in results["failed"]["b"] and results["complete"] is True
        if executor is not None:
            assert "must return" in results["failed"]["d"]
        assert json.loads((tmp_path / "r.json").read_text())["done"] == {"a": 1, "c": 3}


def test_sweep_command_line(tmp_path, capsys):
    import csv
    from gamp_drake.experiments.cli import main
    grid = tmp_path / "grid.toml"
    grid.write_text('[grid]\nkp_init = [50.0, 100.0]\n[fixed]\nmethods = ["gamp"]\nn_eval_samples = 4\n')
    out = tmp_path / "sweep.json"
    assert main(["sweep", "--experiment", "letters", "--data-dir", "lasa", "--letters", "GShape", "--seeds", "0,1",
                 "--iterations", "5", "--grid", str(grid), "--workers", "2", "--out", str(out)]) == 0
    rows = list(csv.DictReader((tmp_path / "sweep.csv").open()))
    bd = [r for r in rows if r["metric"] == "gamp/theta2/bd"]
    assert [r["kp_init"] for r in bd] == ["50.0", "100.0"] and all(r["n"] == "2" for r in bd)
    assert bd[0]["mean"] != bd[1]["mean"]  # the setting reaches the trainer
    for args, message in ((["--set", "kp_int=1,2"], "no setting 'kp_int'"),
                          (["--set", "n_basis=1"], "n_basis"),
                          (["--set", "seed=1"], "--seeds"),
                          (["--letters", "Nope"], "not LASA shapes"),
                          (["--seeds", "0,0"], "repeats")):
        assert main(["sweep", "--experiment", "letters", "--data-dir", "lasa", "--letters", "GShape",
                     "--iterations", "5", "--out", str(tmp_path / "bad.json"), *args]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "bad.json").exists()  # refused before any work
