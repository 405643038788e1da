"""Timed figures of the generator path; prints one JSON object.

alg1_iteration_ms: median wall time of one Algorithm-1 iteration (rollout of L·M trajectories,
    q_samples refits, loss, backward, optimizer step) at L=3, M=32, T=200 on a 2-D letter.
eval_ms: median time of the 20-sample evaluation of one environment (rollout + MSE + BD).
Uses letter G from $GAMP_DATA_DIR (or --data-dir) if present, else LASA's GShape.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--iterations", type=int, default=500)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    import gamp_drake as gd
    from gamp_drake.data import default_data_dir, load_lasa, load_letters
    from gamp_drake.metrics import evaluate_in_environments
    from gamp_drake.primitives.fit import build_time_feedback_trainer
    data_dir = args.data_dir or default_data_dir()
    if data_dir is not None:
        demos, source = load_letters(data_dir, "G")["G"], "letters2d/G"
    else:
        demos, source = load_lasa(["GShape"])["GShape"], "LASA/GShape"
    config = gd.FitConfig(iterations=args.iterations)  # what gd.fit trains
    trainer = build_time_feedback_trainer(demos, config)
    for _ in range(30):  # warm-up: compiled kernels, allocator
        trainer.step()
    times = []
    for _ in range(args.iterations):
        start = time.perf_counter()
        trainer.step()
        times.append(time.perf_counter() - start)
    sampler = lambda params, n, seed: trainer.generator.sample([params], n, seed)[0][0]
    env = {"theta2": gd.TEST_ENVIRONMENTS["theta2"]}
    evals = []
    for seed in range(50):
        start = time.perf_counter()
        evaluate_in_environments(sampler, demos, env, n_samples=20, seed=seed)
        evals.append(time.perf_counter() - start)
    print(json.dumps({
        "alg1_iteration_ms": round(1e3 * float(np.median(times)), 3),
        "alg1_iteration_ms_p90": round(1e3 * float(np.percentile(times, 90)), 3),
        "eval_ms": round(1e3 * float(np.median(evals)), 3),
        "batch": {"L": config.algorithm.n_dynamics, "M": config.algorithm.n_samples,
                  "T": demos.n_steps, "state_dim": demos.state_dim},
        "data": source, "torch_threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
    }))


if __name__ == "__main__":
    main()
