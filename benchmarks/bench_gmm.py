"""Timed figures of the GMM discriminator and of the chunked (time-independent) trainer; prints
one JSON object. Every figure comes with alg1_iteration_ms measured in the same run (the letters
core: one Algorithm-1 iteration of gd.fit's trainer on letter G), as ratios survive this
machine's noise.

em10_ms: median time of 10 EM steps on 1,000 2-D points with K = 20 components.
pogp_iteration_ms: median time of one adversarial iteration of the moving-object experiment's
product of policies (two task spaces, fixed and object frame; one MLP expert of 2 × 150 tanh
units per space; one GMM with K = 10 per space for q_data and q_samples): 64 chunks of 25 steps
(1,600 states) rolled out (the compiled rollout and adjoint), q_samples updated by stochastic EM,
one Adam step through the rollout, the experts' layers in float32 (the default);
pogp_iteration_ms_float64: the same with float64 layers; pogp_iteration_ms_torch: the same
through the per-step torch graph. pogp_rollout_ms: the compiled rollout's forward and adjoint
alone, for the same policy and batch (float32 layers): the part of an iteration that runs at
BLAS's rate. pogp_paper_iteration_ms: the paper's discriminator setting
(K = 20 per space, 10 EM steps on 1,000 of the samples' states before every policy step). Needs the letters data
($GAMP_DATA_DIR or ../shared/data); without it the pogp figures are null. blas: the kernels'
BLAS (dynamics.native.ROUTINES.provider: OpenBLAS with its kernels' name, mkl or scipy), with
the environment variables that choose it and its kernels.

Each figure's timings are interleaved with the reference's, in rounds (a block of alg1 steps, then a
block of the figure's), so that both see the same machine: on this 2-core VM sequential blocks gave
pogp ratios from 2.2 to 3.6 within minutes. Each *_over_alg1 is the ratio of the two medians of
that interleaving; alg1_iteration_ms is the median over all of them.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def interleaved_ms(step, reference, rounds: int = 10, block: int = 3, reference_block: int = 8,
                   warmup: int = 3) -> tuple[float, list[float]]:
    """Median ms of step, timed in rounds alternating with the reference step: (median, the
    reference's per-step times)."""
    for _ in range(warmup):
        step()
    times, reference_times = [], []
    for _ in range(rounds):
        for _ in range(reference_block):
            start = time.perf_counter()
            reference()
            reference_times.append(time.perf_counter() - start)
        for _ in range(block):
            start = time.perf_counter()
            step()
            times.append(time.perf_counter() - start)
    return round(1e3 * float(np.median(times)), 2), reference_times


def main() -> None:
    torch.set_num_threads(1)
    from gamp_drake.discriminators.gmm import BatchedGMM
    g = torch.Generator().manual_seed(0)
    angle = torch.rand(1000, generator=g, dtype=torch.float64) * 2 * np.pi
    x = torch.stack([torch.cos(angle), torch.sin(2 * angle)], -1) + 0.05 * torch.randn(1000, 2, generator=g, dtype=torch.float64)
    model = BatchedGMM.fit(x, 20, iterations=2, reg=1e-6, generator=g)
    points = x.numpy()

    def em10():
        for _ in range(10):
            model.em_step(points)
    reference = alg1_trainer().step
    for _ in range(30):  # warm-up: compiled kernels, allocator
        reference()
    steps = {"em10_ms": em10, **pogp_steps()}
    figures, all_reference = {}, []
    for key, step in steps.items():
        if step is None:
            figures[key] = None
            continue
        figures[key], reference_times = interleaved_ms(step, reference, rounds=10 if key != "em10_ms" else 20)
        all_reference += reference_times
        figures[key.replace("_ms", "") + "_over_alg1"] = round(figures[key] / (1e3 * float(np.median(reference_times))),
                                                              2)
    figures["alg1_iteration_ms"] = round(1e3 * float(np.median(all_reference)), 2)
    figures.update({"em10": {"points": 1000, "K": 20, "D": 2},
                    "pogp_batch": {"chunks": 64, "chunk_length": 25, "task_spaces": 2, "K": 10,
                                   "hidden": [150, 150], "covariance": "expm"},
                    "torch_threads": torch.get_num_threads(), **blas_settings()})
    print(json.dumps(figures))


def blas_settings():
    """The BLAS the kernels called, and what of the environment chooses its kernels: the figures
    depend on them (OpenBLAS's AVX-512 kernels ran the rollout's square products 1.7× as fast as its
    AVX2 ones and twice as fast as MKL on this project's AVX-512 machine, docs/design.md)."""
    from gamp_drake.dynamics import native
    return {"blas": native.ROUTINES.provider,
            "blas_environment": {name: os.environ.get(name) for name in
                                 (native.BLAS_ENVIRONMENT, "OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")}}


def data_dir():
    data = os.environ.get("GAMP_DATA_DIR") or str(Path(__file__).resolve().parents[2] / "shared" / "data")
    return data if (Path(data) / "letters2d").is_dir() else None


def alg1_trainer(iterations: int = 200):
    """The reference: gd.fit's trainer on letter G (LASA's GShape without the letters data)."""
    import gamp_drake as gd
    from gamp_drake.data import load_lasa, load_letters
    from gamp_drake.primitives.fit import build_time_feedback_trainer
    demos = load_letters(data_dir(), "G")["G"] if data_dir() else load_lasa(["GShape"])["GShape"]
    return build_time_feedback_trainer(demos, gd.FitConfig(iterations=iterations))


def pogp_steps() -> dict:
    """The step function of each pogp figure's trainer (None without the letters data)."""
    keys = ("pogp_iteration_ms", "pogp_iteration_ms_float64", "pogp_iteration_ms_torch", "pogp_paper_iteration_ms",
            "pogp_rollout_ms")
    if data_dir() is None:
        return dict.fromkeys(keys)
    import gamp_drake as gd
    from gamp_drake.data import build_moving_object_dataset, load_letters
    from gamp_drake.primitives.fit import chunk_config, discriminator_maps, time_independent_policy
    from gamp_drake.training import ChunkedAdversarialTrainer
    letters = load_letters(data_dir(), "S,J")
    train, _ = build_moving_object_dataset(letters["S"], letters["J"], seed=0)
    # What gd.fit(policy="product") trains: MLP experts 2 × 150 (expm), 64 chunks × 25 steps, K = 10.
    config = gd.FitConfig(policy="product", iterations=1)
    settings = {"pogp_iteration_ms": {},
                "pogp_iteration_ms_float64": {"network_precision": "float64"},
                "pogp_iteration_ms_torch": {"compiled": False},
                "pogp_paper_iteration_ms": {"n_components": 20, "q_samples_em_steps": 10,
                                            "q_samples_points": 1000, "memory": 0.0}}
    trainers = {}
    for key, changes in settings.items():
        torch.manual_seed(0)
        trainers[key] = ChunkedAdversarialTrainer(time_independent_policy(train, config),
                                                  gd.DoubleIntegrator(2, train.dt), train, discriminator_maps(train),
                                                  replace(chunk_config(config), **changes))
    return {**{key: trainer.step for key, trainer in trainers.items()},
            "pogp_rollout_ms": rollout_step(trainers["pogp_iteration_ms"])}


def rollout_step(trainer):
    """The forward and adjoint of the trainer's compiled rollout on one batch of its chunks, with
    unit gradients in the states and commands."""
    from gamp_drake.data.chunks import sample_chunks
    from gamp_drake.training.chunked import rollout_noise
    cfg = trainer.config
    rollout = trainer._compiled_rollout_pass()  # the pass the trainer's own steps run
    if rollout is None:
        raise RuntimeError("pogp_rollout_ms: the compiled rollout does not run this trainer's policy")
    chunks = sample_chunks(trainer.demos, cfg.n_chunks, cfg.chunk_length, np.random.default_rng(0),
                           trainer.initial_noise_std())
    eps, eta, sigma = (a.numpy() for a in rollout_noise(cfg.chunk_length, cfg.n_chunks, trainer.dynamics.control_dim,
                                                        1.0, torch.Generator().manual_seed(0), cfg.force_noise_std))
    context = None if chunks.context is None else np.ascontiguousarray(chunks.context, float)
    initial = np.ascontiguousarray(chunks.initial_state, float)

    def step():
        X, U = rollout.forward(initial, eps, eta, sigma, context)
        if not rollout.ok:  # a non-finite network would time the short path
            raise RuntimeError("pogp_rollout_ms: the trainer's policy is no longer finite")
        rollout.backward(np.ones_like(X), np.ones_like(U))
    return step


if __name__ == "__main__":
    main()
