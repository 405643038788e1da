"""Timed figures of the painting task (`gamp-drake painting`); prints one JSON object.

bc_seconds: the CLI's behaviour cloning (300 steps of the three-expert product on the 7 demos,
1,575 states); gamp_iteration_ms: median of one adversarial iteration (28 rollouts of T = 225
through the product, the block-diagonal discriminator, backward) with the compiled rollout and
adjoint and each space's command in its discriminator (features="state_control", the default),
gamp_iteration_ms_state the same with states only (features="state"), gamp_iteration_ms_torch the
default through the per-step torch graph, all with
alg1_iteration_ms (the letters core, benchmarks/bench_gmm.py) timed in rounds alternating with
each of them, and their ratios to it; rollout_ms / backward_ms: the compiled iteration's parts;
execution_s: one 4.5 s execution of the product in the painting diagram (inverse dynamics, 2 ms
plant; the diagram reused across executions, as the evaluation does) and promp_execution_s the
same for a ProMP tracker; train_seconds_estimate_90s_budget: bc_seconds + the 90 s adversarial
budget, what the CLI spends (budgeted at ≤ 120 s). Torch keeps its default threads, as in the CLI.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_gmm import alg1_trainer, interleaved_ms  # noqa: E402  (the same reference in every benchmark)


def main() -> None:
    from gamp_drake.baselines import ContextualProMP, promp_tracker
    from gamp_drake.data.painting import build_painting_dataset
    from gamp_drake.dynamics import DynamicsParameters
    from gamp_drake.systems.painting import execute_painting, painting_task_maps
    from gamp_drake.training import TimeProductConfig, build_time_product_trainer
    cfg = TimeProductConfig()  # the painting task's measured settings
    demos = build_painting_dataset(7, seed=0)
    start = time.perf_counter()
    trainer, _ = build_time_product_trainer(demos, painting_task_maps(), cfg)
    policy, generator = trainer.policy, trainer.generator
    figures = {"bc_seconds": round(time.perf_counter() - start, 2)}
    states_only, _ = build_time_product_trainer(demos, painting_task_maps(), replace(cfg, features="state",
                                                                                   bc_iterations=0))
    states_only.policy.load_state_dict(policy.state_dict())
    torch_graph, _ = build_time_product_trainer(demos, painting_task_maps(), replace(cfg, compiled=False,
                                                                                  bc_iterations=0))
    torch_graph.policy.load_state_dict(policy.state_dict())  # the same policy on both paths
    alg1_step = alg1_trainer().step
    for _ in range(30):  # the reference's warm-up: compiled kernels, allocator
        alg1_step()
    all_reference = []
    # Each figure timed in rounds alternating with the reference (bench_gmm.py: ratios survive this VM's noise).
    for key, step, rounds, block, warmup in (("gamp_iteration_ms", trainer.step, 5, 3, 2),
                                             ("gamp_iteration_ms_state", states_only.step, 5, 3, 2),
                                             ("gamp_iteration_ms_torch", torch_graph.step, 3, 1, 1)):
        figures[key], reference_times = interleaved_ms(step, alg1_step, rounds, block, warmup=warmup)
        all_reference += reference_times
        figures[key.replace("_ms", "") + "_over_alg1"] = round(figures[key] / (1e3 * float(np.median(reference_times))),
                                                              1)
    figures["alg1_iteration_ms"] = round(1e3 * float(np.median(all_reference)), 2)
    noise = generator.noise(1, cfg.n_samples, torch.Generator().manual_seed(0))
    start = time.perf_counter()
    trajectory = generator.rollout_time_major([DynamicsParameters()], noise)
    figures["rollout_ms"] = round((time.perf_counter() - start) * 1e3, 1)
    start = time.perf_counter()
    generator.features(trajectory).sum().backward()
    figures["backward_ms"] = round((time.perf_counter() - start) * 1e3, 1)
    duration = demos.n_steps * demos.dt
    execute_painting(policy, demos.context[0], [0], duration)  # warm-up
    start = time.perf_counter()
    execute_painting(policy, demos.context[0], [1, 2, 3], duration)
    figures["execution_s"] = round((time.perf_counter() - start) / 3, 3)
    joint = ContextualProMP.fit(demos, n_basis=cfg.n_basis)
    # Joint PD gains (1/s², 1/s) of the painting baseline: its execution cost does not depend on them.
    trackers = promp_tracker(joint.condition(demos.context[0]), demos.n_steps, demos.dt, (100.0, 20.0),
                             np.random.default_rng(0), 3)
    start = time.perf_counter()
    execute_painting(trackers, demos.context[0], [1, 2, 3], duration)
    figures["promp_execution_s"] = round((time.perf_counter() - start) / 3, 3)
    figures["train_seconds_estimate_90s_budget"] = round(figures["bc_seconds"] + 90.0, 1)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
