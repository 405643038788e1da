"""The executors beyond one process: Ray actors (a local 2-CPU Ray) against the local pool and
this process, value for value; lost workers, failures and time limits; sweeps on both."""

import json
import os
import pickle
import signal
import threading
import time

import numpy as np
import pytest
import torch

from gamp_drake.parallel import LocalExecutor, TaskFailure
from test_parallel import square_or_fail  # the same failing items as the local pool's tests

ray = pytest.importorskip("ray")
from gamp_drake.parallel import RayExecutor  # noqa: E402


@pytest.fixture(scope="module")
def ray_executor():
    executor = RayExecutor(2).start()
    yield executor
    executor.close()
    assert not ray.is_initialized()


def test_ray_results_in_order_with_failures_and_time_limits(ray_executor):
    start = time.monotonic()
    seen = []
    results = ray_executor.map(square_or_fail, [3, "raise", 4, "exit", "die", 5, "hang"], time_limit=3.0,
                               on_result=lambda i, r: seen.append(i))
    assert time.monotonic() - start < 40
    assert results[0] == 9 and results[2] == 16 and results[5] == 25
    assert "bad item" in results[1].message and "SystemExit" in results[3].message
    assert isinstance(results[4], TaskFailure) and "died 2 time(s)" in results[4].message  # retried once
    assert "time limit" in results[6].message
    assert sorted(seen) == list(range(7))
    assert ray_executor.map(square_or_fail, [2, 3]) == [4, 9]  # the replaced actors work


def test_a_killed_ray_worker_is_replaced_and_its_item_run_again(ray_executor):
    before = ray_executor.worker_pids()
    killer = threading.Timer(0.7, os.kill, (before[0], signal.SIGKILL))
    killer.start()
    seen = []
    results = ray_executor.map(square_or_fail, [1.5, 1.5, 0.2, 0.2], on_result=lambda i, r: seen.append(i))
    killer.join()
    assert results == [1.5, 1.5, 0.2, 0.2]
    assert sorted(seen) == [0, 1, 2, 3]  # nothing lost, nothing twice
    after = ray_executor.worker_pids()
    assert before[0] not in after and len(after) == 2


@pytest.fixture(scope="module")
def pen_policy():
    from gamp_drake.experiments.workflow import import_demonstrations
    from gamp_drake.policies import TimeFeedbackPolicy
    demos = import_demonstrations(lasa="GShape", plane="panda")
    torch.manual_seed(0)
    return TimeFeedbackPolicy.from_demonstrations(demos, n_basis=10, kp_init=300.0), demos


def test_executions_are_identical_in_process_on_the_pool_and_on_ray(pen_policy, ray_executor):
    from gamp_drake.discriminators import TimeGaussian
    from gamp_drake.systems import executions
    from gamp_drake.systems.executions import ExecutionSetup, execute, execute_many
    policy, demos = pen_policy
    starts, seeds = demos.state[:3, 0, :3], [5, 6, 7]
    setup = ExecutionSetup(environment="push", duration=1.0)
    q = TimeGaussian.fit(demos.state[:, :100], reg=1e-4)
    monitor = (q, TimeGaussian.fit(demos.state[::-1, :100], reg=1e-2))
    runs = {name: execute_many(policy, starts, seeds, setup, executor=ex, discriminator=monitor)
            for name, ex in (("in_process", 1), ("pool", LocalExecutor(2)), ("ray", ray_executor))}
    fresh = []
    for p, s in zip(starts, seeds):  # a diagram built for each run: what reuse must reproduce
        executions._DIAGRAMS.clear()
        fresh.append(execute(policy, p, s, setup, discriminator=monitor)[0])
    runs["fresh"] = fresh
    reference = runs.pop("in_process")
    assert all(r.stopped is None and len(r.state) == 100 for r in reference)
    for name, records in runs.items():
        for a, b in zip(reference, records):
            np.testing.assert_array_equal(a.state, b.state, err_msg=name)
            np.testing.assert_array_equal(a.control, b.control, err_msg=name)
            assert a.log_dq == b.log_dq, name
    # Different seeds push differently (the reused diagram's pushes are redrawn).
    assert np.abs(reference[0].state - reference[1].state).max() > 1e-3


def test_policies_travel_as_arrays_not_torch_modules():
    from gamp_drake.data.painting import build_painting_dataset
    from gamp_drake.experiments.painting import painting_task_maps
    from gamp_drake.policies import ProductOfPolicies, TimeProductOfPolicies
    from gamp_drake.systems.policy_system import FrozenPolicy
    from gamp_drake.taskspaces import FixedFrameMap, ObjectFrameMap
    demos = build_painting_dataset(3, seed=0)
    torch.manual_seed(0)
    painting = TimeProductOfPolicies.from_demonstrations(painting_task_maps(), demos, n_basis=6, kp_init=50.0,
                                                         kp_max=400.0, kv_max=40.0, full_noise=False)
    moving = ProductOfPolicies.with_mlp_experts([FixedFrameMap(np.eye(2), np.zeros(2)), ObjectFrameMap(2)], 2,
                                                context_dim=6, hidden=(8, 8))
    rng = np.random.default_rng(0)
    for policy, state_dim, context in ((painting, 14, demos.context[0]),
                                       (moving, 4, np.r_[0.1, 0.2, np.eye(2).ravel()])):
        frozen = FrozenPolicy(policy, 0.01, 2.0)
        data = pickle.dumps(frozen)
        assert b"torch" not in data  # arrays and configs only
        copy = pickle.loads(data)
        for t in (0.0, 0.5, 1.7):
            x, e = rng.standard_normal(state_dim), rng.standard_normal(policy.control_dim)
            np.testing.assert_array_equal(copy.table(t, x, e, context), frozen.table(t, x, e, context))


def letters_sweep(out, executor, log=lambda *_: None):
    from gamp_drake.experiments.sweep import sweep
    return sweep("letters", out, seeds=[0, 1], items=["GShape", "Sshape"], iterations=30, data_dir="lasa",
                 settings={"methods": [["gamp", "promp"]], "n_eval_samples": [5]}, executor=executor, log=log)


def test_a_sweep_is_the_same_on_ray_and_local_and_survives_a_killed_worker(tmp_path, ray_executor):
    local = letters_sweep(tmp_path / "local.json", LocalExecutor(2))
    assert local["complete"] and len(local["units"]) == 4
    pids = ray_executor.worker_pids()
    killer = threading.Timer(1.0, os.kill, (pids[1], signal.SIGKILL))
    killer.start()
    lines = []
    remote = letters_sweep(tmp_path / "ray.json", ray_executor, log=lines.append)
    killer.join()
    assert remote["complete"] and set(remote["units"]) == set(local["units"])
    assert sum("done" in line for line in lines) == 4  # each unit once
    assert remote["table"] == local["table"]  # value for value
    assert (tmp_path / "ray.csv").read_text() == (tmp_path / "local.csv").read_text()
    row = next(r for r in local["table"] if r["letter"] == "GShape" and r["metric"] == "gamp/theta1/bd")
    values = [local["units"][f"letter=GShape,methods=['gamp', 'promp'],n_eval_samples=5,seed={s}"]["metrics"]
              ["gamp/theta1/bd"] for s in (0, 1)]
    assert row["values"] == values and row["mean"] == pytest.approx(np.mean(values))
    assert row["std"] == pytest.approx(np.std(values)) and row["n"] == 2
    assert local["units"][next(iter(local["units"]))]["metrics"]["gamp/iterations"] == 30


def test_a_sweep_resumes_and_refuses_another_spec(tmp_path):
    from gamp_drake.experiments.sweep import sweep
    out = tmp_path / "s.json"
    first = letters_sweep(out, LocalExecutor(1))
    data = json.loads(out.read_text())
    del data["units"][next(iter(data["units"]))]  # as if the run had stopped there
    out.write_text(json.dumps(data))
    lines = []
    again = letters_sweep(out, LocalExecutor(1), log=lines.append)
    assert any("3 of 4 units kept" in line for line in lines) and sum("done" in line for line in lines) == 1
    assert again["table"] == first["table"]
    with pytest.raises(ValueError, match="another sweep"):
        sweep("letters", out, seeds=[0], items=["GShape"], iterations=30, data_dir="lasa", executor=LocalExecutor(1))
