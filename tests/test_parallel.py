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
