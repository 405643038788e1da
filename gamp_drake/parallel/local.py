"""A local process pool that always returns: one result per item in input order, a failure
(its message) in place of an item that raised, exceeded its time limit or whose worker died."""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from multiprocessing.connection import wait

from tqdm.auto import tqdm

from .base import Executor, TaskFailure, check_retries, check_time_limit, check_workers, failure_message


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
            result = (index, False, failure_message(exc))
        try:
            connection.send(result)
        except Exception as exc:  # an unpicklable result
            connection.send((index, False, f"result not transferable: {type(exc).__name__}: {exc}"))


class LocalExecutor(Executor):
    """map(fn, items) over `workers` forked processes (fn and items are inherited, not pickled;
    results come back pickled). time_limit: seconds one item may take before its worker is killed
    and the item reported as failed; a worker that dies is replaced, and the item it was running
    is run again up to `retries` times (then reported: it may be what kills the workers).
    workers = 1 runs in this process (no time limit)."""

    def __init__(self, workers: int = 2, time_limit: float | None = None, progress: bool = False,
                 desc: str = "tasks", retries: int = 1):
        self.workers = check_workers(workers)
        self.time_limit = check_time_limit(time_limit)
        self.retries = check_retries(retries)
        self.progress, self.desc = progress, desc

    def map(self, fn, items, *, time_limit=..., desc: str | None = None, on_result=None) -> list:
        items = list(items)
        limit = self.time_limit if time_limit is ... else check_time_limit(time_limit)
        bar = tqdm(total=len(items), desc=desc or self.desc, disable=None if self.progress else True, leave=False)

        def finish(index, result):
            results[index] = result
            bar.update(1)
            if on_result is not None:
                on_result(index, result)
        results: list = [None] * len(items)
        try:
            if self.workers <= 1:
                for i, item in enumerate(items):
                    finish(i, self._inline(fn, item, i))
            else:
                self._pool(fn, items, limit, finish)
            return results
        finally:
            bar.close()

    @staticmethod
    def _inline(fn, item, index):
        try:
            return fn(item)
        except KeyboardInterrupt:
            raise
        except BaseException as exc:
            return TaskFailure(index, failure_message(exc))

    def _pool(self, fn, items, limit, finish) -> None:
        context = multiprocessing.get_context("fork")
        pending = list(range(len(items)))[::-1]
        attempts = [0] * len(items)
        busy = {}  # connection → (process, index, start time)

        def start_worker():
            parent, child = context.Pipe()
            process = context.Process(target=_worker, args=(child, fn, items), daemon=True)
            process.start()
            child.close()
            return parent, process

        idle = [start_worker() for _ in range(min(self.workers, len(items)))]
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
                if limit is not None:
                    now = time.monotonic()
                    timeout = max(0.0, min(start + limit - now for _, _, start in busy.values()))
                for connection in wait(list(busy), timeout):
                    process, index, _ = busy.pop(connection)
                    try:
                        got, ok, value = connection.recv()
                    except (EOFError, OSError):  # the worker died mid-task
                        connection.close()
                        process.join(1.0)
                        idle.append(start_worker())
                        attempts[index] += 1
                        if attempts[index] <= self.retries:
                            pending.append(index)
                            continue
                        got, ok, value = index, False, (f"worker died (exit code {process.exitcode}) "
                                                        f"{attempts[index]} time(s) running this item")
                    else:
                        idle.append((connection, process))
                    finish(got, value if ok else TaskFailure(got, value))
                    done += 1
                if limit is not None:
                    now = time.monotonic()
                    for connection in [c for c, (_, _, start) in busy.items() if now - start > limit]:
                        process, index, _ = busy.pop(connection)
                        os.kill(process.pid, signal.SIGKILL)
                        process.join(1.0)
                        connection.close()
                        idle.append(start_worker())
                        finish(index, TaskFailure(index, f"time limit exceeded ({limit:g} s)"))
                        done += 1
        finally:
            everyone = idle + [(c, p) for c, (p, _, _) in busy.items()]
            for connection, _ in everyone:
                try:
                    connection.send(None)
                except (OSError, ValueError):
                    pass
            for _, process in everyone:
                process.join(2.0)
                if process.is_alive():
                    process.kill()
                    process.join(1.0)
