"""A local process pool that always returns: one result per item in input order, a failure
(its message) in place of an item that raised, exceeded its time limit or whose worker died."""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import wait

from tqdm.auto import tqdm


@dataclass(frozen=True)
class TaskFailure:
    """An item that did not produce a result: why (the exception, the time limit, a dead
    worker), and its index in the input."""

    index: int
    message: str


def _worker(connection, fn, items) -> None:
    import torch
    torch.set_num_threads(1)  # the pool's processes share the cores
    while True:
        try:
            index = connection.recv()
        except EOFError:
            return
        if index is None:
            return
        try:
            result = (index, True, fn(items[index]))
        except BaseException as exc:  # Drake's assertions raise SystemExit: report, never lose the task
            result = (index, False, f"{type(exc).__name__}: {exc}")
        try:
            connection.send(result)
        except Exception as exc:  # an unpicklable result
            connection.send((index, False, f"result not transferable: {type(exc).__name__}: {exc}"))


class LocalExecutor:
    """map(fn, items) over `workers` forked processes (fn and items are inherited, not pickled;
    results come back pickled). time_limit: seconds one item may take before its worker is killed
    and the item reported as failed; a worker that dies is replaced. workers ≤ 1 runs in this
    process (no time limit). An item whose worker dies while it runs is reported, not retried
    (it may be what killed the worker)."""

    def __init__(self, workers: int = 2, time_limit: float | None = None, progress: bool = False,
                 desc: str = "tasks"):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: expected an integer ≥ 1, got {workers!r}")
        if time_limit is not None and not (time_limit > 0 and time_limit < float("inf")):
            raise ValueError(f"time_limit: expected a finite number of seconds > 0, got {time_limit!r}")
        self.workers, self.time_limit, self.progress, self.desc = workers, time_limit, progress, desc

    def map(self, fn, items) -> list:
        items = list(items)
        bar = tqdm(total=len(items), desc=self.desc, disable=None if self.progress else True, leave=False)
        try:
            if self.workers <= 1:
                return [self._inline(fn, item, i, bar) for i, item in enumerate(items)]
            return self._pool(fn, items, bar)
        finally:
            bar.close()

    @staticmethod
    def _inline(fn, item, index, bar):
        try:
            return fn(item)
        except KeyboardInterrupt:
            raise
        except BaseException as exc:
            return TaskFailure(index, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}")
        finally:
            bar.update(1)

    def _pool(self, fn, items, bar) -> list:
        context = multiprocessing.get_context("fork")
        results: list = [None] * len(items)
        pending = list(range(len(items)))[::-1]
        busy = {}  # connection → (process, index, start time)
        idle = []

        def start_worker():
            parent, child = context.Pipe()
            process = context.Process(target=_worker, args=(child, fn, items), daemon=True)
            process.start()
            child.close()
            return parent, process

        workers = [start_worker() for _ in range(min(self.workers, len(items)))]
        idle = list(workers)
        done = 0
        try:
            while done < len(items):
                while idle and pending:
                    connection, process = idle.pop()
                    index = pending.pop()
                    try:
                        connection.send(index)
                    except OSError:  # the worker died while idle: the item never ran
                        connection.close()
                        process.join(1.0)
                        pending.append(index)
                        idle.append(start_worker())
                        continue
                    busy[connection] = (process, index, time.monotonic())
                timeout = None
                if self.time_limit is not None:
                    now = time.monotonic()
                    timeout = max(0.0, min(start + self.time_limit - now for _, _, start in busy.values()))
                ready = wait(list(busy), timeout)
                for connection in ready:
                    process, index, _ = busy.pop(connection)
                    try:
                        got, ok, value = connection.recv()
                        results[got] = value if ok else TaskFailure(got, value)
                        idle.append((connection, process))
                    except (EOFError, OSError):  # the worker died mid-task
                        connection.close()
                        process.join(1.0)
                        results[index] = TaskFailure(index, f"worker died (exit code {process.exitcode})")
                        idle.append(start_worker())
                    done += 1
                    bar.update(1)
                if self.time_limit is not None:
                    now = time.monotonic()
                    for connection in [c for c, (_, _, start) in busy.items() if now - start > self.time_limit]:
                        process, index, _ = busy.pop(connection)
                        os.kill(process.pid, signal.SIGKILL)
                        process.join(1.0)
                        connection.close()
                        results[index] = TaskFailure(index, f"time limit exceeded ({self.time_limit:g} s)")
                        idle.append(start_worker())
                        done += 1
                        bar.update(1)
        finally:
            for connection, process in idle + [(c, p) for c, (p, _, _) in busy.items()]:
                try:
                    connection.send(None)
                except (OSError, ValueError):
                    pass
            for connection, process in idle + [(c, p) for c, (p, _, _) in busy.items()]:
                process.join(2.0)
                if process.is_alive():
                    process.kill()
                    process.join(1.0)
        return results
