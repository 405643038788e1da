"""Where Algorithm 2's executions run: 10 executions of 2 s on the hardware-equivalent Panda
(the letter G's eq.-15 policy before training, random arm configurations), in this process one
after another, in the local pool (2 processes) and on Ray (2 actors, warm: a first map has
built their diagrams); prints one JSON object.

serial_s, local_s, ray_s: wall-clock seconds of the 10 executions; ray_speedup = serial_s /
ray_s; ray_vs_local = ray_s / local_s; ray_startup_s: ray.init and the actors' creation;
*_item_overhead_ms: one trivial item's round trip (200 items) on each executor. Every backend
gives the same executions value for value (checked here too). --repeats N: each backend N times,
interleaved, the fastest kept (this machine is noisy).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def noop(x):
    return x


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--executions", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    import gamp_drake as gd
    from gamp_drake.data import letters_in_plane
    from gamp_drake.parallel import LocalExecutor, RayExecutor
    from gamp_drake.policies import TimeFeedbackPolicy
    from gamp_drake.systems import ExecutionSetup, execute_many, reference_tip_position
    # GShape in the Panda's drawing plane, 5 cm above the table at half scale (gamp-drake import --plane panda).
    demos = letters_in_plane(gd.load_lasa(["GShape"])["GShape"], reference_tip_position() + np.array([0.0, 0.0, 0.05]),
                             scale=0.5, mass=3.0)
    torch.manual_seed(0)
    policy = TimeFeedbackPolicy.from_demonstrations(demos, kp_init=300.0)
    setup = ExecutionSetup(duration=2.0)
    picks = np.random.default_rng(0).integers(0, demos.n_demos, args.executions)
    starts, seeds = demos.state[picks, 0, :3], np.arange(args.executions)

    serial, local = LocalExecutor(1), LocalExecutor(2)
    execute_many(policy, starts[:1], seeds[:1], setup, executor=serial)  # this process's diagram, built once
    ray_executor = RayExecutor(2)
    ray_executor.start()
    figures = {"ray_startup_s": ray_executor.startup_seconds}
    execute_many(policy, starts, seeds, setup, executor=ray_executor)  # warm: the actors' diagrams
    best, records = {}, {}
    for _ in range(args.repeats):  # interleaved: the machine's noise hits every backend alike
        for name, executor in (("serial", serial), ("local", local), ("ray", ray_executor)):
            start = time.perf_counter()
            records[name] = execute_many(policy, starts, seeds, setup, executor=executor)
            best[name] = min(best.get(name, float("inf")), time.perf_counter() - start)
    figures.update({f"{name}_s": seconds for name, seconds in best.items()})
    reference, local_records, remote = records["serial"], records["local"], records["ray"]
    for name, executor in (("local", LocalExecutor(2)), ("ray", ray_executor)):
        executor.map(noop, range(10))
        start = time.perf_counter()
        executor.map(noop, range(200))
        figures[f"{name}_item_overhead_ms"] = (time.perf_counter() - start) / 200 * 1e3
    ray_executor.close()
    figures["ray_speedup"] = figures["serial_s"] / figures["ray_s"]
    figures["local_speedup"] = figures["serial_s"] / figures["local_s"]
    figures["ray_vs_local"] = figures["ray_s"] / figures["local_s"]
    figures["identical"] = all(np.array_equal(a.state, b.state) and np.array_equal(a.state, c.state)
                               for a, b, c in zip(reference, local_records, remote))
    figures["stopped"] = sum(r.stopped is not None for r in reference)
    figures["executions"] = args.executions
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in figures.items()}))


if __name__ == "__main__":
    main()
