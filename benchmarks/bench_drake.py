"""Timed figures of the Drake execution path; prints one JSON object.

policy_step_us_linear / policy_step_us_mlp: wall time per 1 kHz step of a PolicySystem (numpy
    snapshot; time-dependent eq.-15 policy, and a 2×150 tanh MLP Gaussian policy with
    expm covariance) in a diagram with constant inputs, simulator overhead included.
rtf_point_contact / rtf_hydroelastic: realtime factor (simulated s per wall s) of the
    hardware-equivalent diagram, pen on the table, 1 kHz policy, plant step 1 ms.
pool_speedup: 10 rollouts of 2 s in a warm 2-process (fork) pool against sequentially.
"""

from __future__ import annotations

import json
import multiprocessing
import time

import numpy as np
import torch


def policy_step_us(policy, n, du, seconds=2.0):
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource
    from gamp_drake.systems.policy_system import PolicySystem
    builder = DiagramBuilder()
    system = builder.AddSystem(PolicySystem(policy, period=1e-3, duration=2.0, hold=True))
    state = builder.AddSystem(ConstantVectorSource(np.full(n, 0.1)))
    noise = builder.AddSystem(ConstantVectorSource(np.full(du, 0.5)))
    builder.Connect(state.get_output_port(), system.GetInputPort("state"))
    builder.Connect(noise.get_output_port(), system.GetInputPort("noise"))
    simulator = Simulator(builder.Build())
    simulator.Initialize()
    simulator.AdvanceTo(0.1)  # warm-up (compiled kernels)
    start = time.perf_counter()
    simulator.AdvanceTo(0.1 + seconds)
    return 1e6 * (time.perf_counter() - start) / (seconds * 1000)


def letter_rollout(seed: int, contact: str = "point") -> float:
    """One 2-s drawing execution; returns its realtime factor."""
    torch.set_num_threads(1)
    from gamp_drake.data import load_lasa
    from gamp_drake.systems.hardware import (build_hardware_diagram, reference_tip_position,
                                             run_hardware, scripted_letter_policy)
    demos = load_lasa(["GShape"])["GShape"]
    path = demos.positions.mean(0) * 0.5
    tip = reference_tip_position()
    policy, _ = scripted_letter_policy(path - path[0], demos.dt, tip, tip[2])
    return run_hardware(build_hardware_diagram(policy, demos.time_span, contact=contact), 2.0,
                        seed=seed).realtime_factor


def main() -> None:
    torch.set_num_threads(1)
    from gamp_drake.policies import MLPGaussianPolicy, TimeFeedbackPolicy
    figures = {
        "policy_step_us_linear": policy_step_us(TimeFeedbackPolicy(3, 2.0), 6, 3),
        "policy_step_us_mlp": policy_step_us(MLPGaussianPolicy(6, 3, hidden=(150, 150)), 6, 3),
        "policy_step_us_mlp_cholesky": policy_step_us(
            MLPGaussianPolicy(6, 3, hidden=(150, 150), covariance="cholesky"), 6, 3),
    }
    letter_rollout(0)  # warm-up
    figures["rtf_point_contact"] = float(np.median([letter_rollout(s) for s in range(3)]))
    figures["rtf_hydroelastic"] = float(np.median([letter_rollout(s, "hydroelastic") for s in range(3)]))
    start = time.perf_counter()
    for s in range(10):
        letter_rollout(s)
    sequential = time.perf_counter() - start
    with multiprocessing.get_context("fork").Pool(2) as pool:
        pool.map(letter_rollout, [0, 1])  # a persistent pool, as in a training loop: warm it
        start = time.perf_counter()
        pool.map(letter_rollout, range(10), chunksize=5)
        pooled = time.perf_counter() - start
    figures.update({"pool_sequential_s": sequential, "pool_2proc_s": pooled,
                    "pool_speedup": sequential / pooled})
    print(json.dumps({k: round(v, 3) for k, v in figures.items()}))


if __name__ == "__main__":
    main()
