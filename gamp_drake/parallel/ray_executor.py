"""The executor on a Ray cluster: long-lived actors (one CPU each) that keep what they built
(Drake diagrams, compiled kernels) between items and between maps, the item's function shipped
once per map through the object store, lost workers replaced and their items run again."""

from __future__ import annotations

import logging
import os
import time

from tqdm.auto import tqdm

from .base import Executor, TaskFailure, check_retries, check_time_limit, check_workers, failure_message

_ACTOR_CLASS = None


class _WorkerBody:
    """One Ray actor: runs items of the function it is handed, keeps the last functions it
    deserialized (a map's shared payload is fetched once per actor, not once per item)."""

    def __init__(self):
        import torch
        torch.set_num_threads(1)  # one CPU per actor
        self._functions: dict = {}

    def pid(self) -> int:
        return os.getpid()

    def run(self, boxed_function, item, index):
        import ray
        ref = boxed_function[0]  # boxed: Ray resolves only top-level references
        key = ref.hex()
        fn = self._functions.get(key)
        if fn is None:
            fn = ray.get(ref)
            if len(self._functions) >= 4:
                self._functions.pop(next(iter(self._functions)))
            self._functions[key] = fn
        try:
            return index, True, fn(item)
        except BaseException as exc:  # Drake's assertions raise SystemExit: report, never lose the task
            return index, False, failure_message(exc)


def _actor_class():
    global _ACTOR_CLASS
    if _ACTOR_CLASS is None:
        import ray
        _ACTOR_CLASS = ray.remote(num_cpus=1, max_restarts=0)(_WorkerBody)
    return _ACTOR_CLASS


def _ship_by_value(fn) -> None:
    """Functions of the user's own modules (scripts, tests: not installed on the workers) travel
    by value; installed packages' functions by reference, imported on the worker."""
    import sys
    from ray import cloudpickle
    name = getattr(fn, "__module__", None) or type(fn).__module__
    module = sys.modules.get(name)
    path = getattr(module, "__file__", None)
    top = name.split(".")[0]
    if module is None or path is None or name == "__main__" or top == "gamp_drake" or top in sys.stdlib_module_names:
        return
    if not any(part in ("site-packages", "dist-packages") for part in os.path.normpath(path).split(os.sep)):
        cloudpickle.register_pickle_by_value(module)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ImportError("executor: the ray executor needs Ray (pip install 'gamp_drake[cluster]', "
                          "ray==2.60.0)") from None
    return ray


class RayExecutor(Executor):
    """map(fn, items) over `workers` Ray actors (default: the cluster's CPUs). address: an
    existing cluster ("auto", "ray://host:10001", "host:6379"); None starts a local Ray with
    `workers` CPUs (or joins the one this process already initialized). fn and its captured data
    are serialized once per map (cloudpickle) and fetched once by each actor; items travel one by
    one. time_limit: seconds one item may take before its actor is killed and the item reported;
    an item whose actor dies is run again on a fresh actor up to `retries` times. Actors stay warm
    between maps until close(). startup_seconds: the Ray start-up and the actors' creation."""

    def __init__(self, workers: int | None = None, address: str | None = None,
                 time_limit: float | None = None, retries: int = 1, progress: bool = False,
                 desc: str = "tasks", runtime_env: dict | None = None):
        self.workers = None if workers is None else check_workers(workers)
        if address is not None and (not isinstance(address, str) or not address.strip()):
            raise ValueError(f"ray_address: expected a cluster address such as 'auto' or 'host:6379', got {address!r}")
        self.address, self.runtime_env = address, runtime_env
        self.time_limit = check_time_limit(time_limit)
        self.retries = check_retries(retries)
        self.progress, self.desc = progress, desc
        self._actors: list = []
        self._owns_ray = False
        self.startup_seconds = 0.0

    @property
    def parallel(self) -> bool:
        return True  # items always run in the actors

    def start(self) -> "RayExecutor":
        """Start (or join) Ray and create the actors, waiting until they are ready."""
        ray = _import_ray()
        start = time.perf_counter()
        if not ray.is_initialized():
            kwargs = {"include_dashboard": False, "logging_level": logging.WARNING}
            if self.runtime_env is not None:
                kwargs["runtime_env"] = self.runtime_env
            if self.address is None:
                kwargs["num_cpus"] = self.workers or os.cpu_count()
            else:
                kwargs["address"] = self.address
            ray.init(**kwargs)
            self._owns_ray = True
        if self.workers is None:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        missing = self.workers - len(self._actors)
        if missing > 0:
            self._actors += self._new_actors(missing)
        self.startup_seconds += time.perf_counter() - start
        return self

    def _new_actors(self, n: int) -> list:
        import ray
        actors = [_actor_class().remote() for _ in range(n)]
        ray.get([a.pid.remote() for a in actors])  # constructed: item time limits start from here
        return actors

    def worker_pids(self) -> list[int]:
        import ray
        self.start()
        return ray.get([a.pid.remote() for a in self._actors])

    def map(self, fn, items, *, time_limit=..., desc: str | None = None, on_result=None) -> list:
        items = list(items)
        limit = self.time_limit if time_limit is ... else check_time_limit(time_limit)
        if not items:
            return []
        self.start()
        ray = _import_ray()
        from ray.exceptions import RayError, RayTaskError
        results: list = [None] * len(items)
        bar = tqdm(total=len(items), desc=desc or self.desc, disable=None if self.progress else True, leave=False)
        _ship_by_value(fn)
        boxed = [ray.put(fn)]
        pending = list(range(len(items)))[::-1]
        attempts = [0] * len(items)
        free = list(self._actors)
        inflight = {}  # result reference → (actor, index, start time)
        done = 0

        def finish(index, result):
            nonlocal done
            results[index] = result
            done += 1
            bar.update(1)
            if on_result is not None:
                on_result(index, result)

        def replace(actor):
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # already gone
                pass
            self._actors.remove(actor)
            (fresh,) = self._new_actors(1)
            self._actors.append(fresh)
            return fresh

        try:
            while done < len(items):
                while free and pending:
                    actor, index = free.pop(), pending.pop()
                    ref = actor.run.remote(boxed, items[index], index)
                    inflight[ref] = (actor, index, time.monotonic())
                timeout = None
                if limit is not None:
                    now = time.monotonic()
                    timeout = max(0.0, min(start + limit - now for _, _, start in inflight.values()))
                ready, _ = ray.wait(list(inflight), num_returns=1, timeout=timeout)
                for ref in ready:
                    actor, index, _ = inflight.pop(ref)
                    try:
                        got, ok, value = ray.get(ref)
                    except RayTaskError as exc:  # the item or its function did not deserialize here
                        free.append(actor)
                        finish(index, TaskFailure(index, f"{type(exc).__name__}: {exc}"))
                        continue
                    except RayError as exc:  # the actor died mid-task
                        free.append(replace(actor))
                        attempts[index] += 1
                        if attempts[index] <= self.retries:
                            pending.append(index)
                        else:
                            finish(index, TaskFailure(index, f"worker died {attempts[index]} time(s) running "
                                                             f"this item ({type(exc).__name__})"))
                        continue
                    free.append(actor)
                    finish(got, value if ok else TaskFailure(got, value))
                if limit is not None:
                    now = time.monotonic()
                    for ref in [r for r, (_, _, start) in inflight.items() if now - start > limit]:
                        actor, index, _ = inflight.pop(ref)
                        free.append(replace(actor))
                        finish(index, TaskFailure(index, f"time limit exceeded ({limit:g} s)"))
        finally:
            bar.close()
            for actor, _, _ in inflight.values():  # an interrupted map leaves no busy actor behind
                try:
                    ray.kill(actor, no_restart=True)
                except Exception:
                    pass
                if actor in self._actors:
                    self._actors.remove(actor)  # start() tops the actors up
        return results

    def close(self) -> None:
        """Kill the actors; shut Ray down if this executor started it."""
        if not self._actors and not self._owns_ray:
            return
        import ray
        for actor in self._actors:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:
                pass
        self._actors = []
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self._owns_ray = False
