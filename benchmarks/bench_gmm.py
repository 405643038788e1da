"""Timed figures of the GMM discriminator; prints one JSON object.

em10_ms: median time of 10 EM steps on 1,000 2-D points with K = 20 components.
pogp_iteration_ms: median time of one adversarial iteration of the moving-object experiment's
product of policies (two task spaces, fixed and object frame; one MLP expert of 2 × 150 tanh
units per space; one GMM with K = 10 per space for q_data and q_samples): 64 chunks of 25 steps
(1,600 states) rolled out, q_samples updated by stochastic EM, one Adam step through the rollout.
Needs the letters data ($GAMP_DATA_DIR or ../shared/data); without it the figure is null.
"""

from __future__ import annotations

import json
import time

import numpy as np
import torch


def main() -> None:
    torch.set_num_threads(1)
    from gamp_drake.discriminators.gmm import BatchedGMM
    g = torch.Generator().manual_seed(0)
    angle = torch.rand(1000, generator=g, dtype=torch.float64) * 2 * np.pi
    x = torch.stack([torch.cos(angle), torch.sin(2 * angle)], -1) + 0.05 * torch.randn(1000, 2, generator=g, dtype=torch.float64)
    model = BatchedGMM.fit(x, 20, iterations=2, reg=1e-6, generator=g)
    times = []
    for _ in range(30):
        start = time.perf_counter()
        for _ in range(10):
            model.em_step(x)
        times.append(time.perf_counter() - start)
    em10 = round(1e3 * float(np.median(times)), 3)
    pogp = pogp_iteration_ms()
    print(json.dumps({"em10_ms": em10, "points": 1000, "K": 20, "D": 2, "pogp_iteration_ms": pogp,
                      "pogp_batch": {"chunks": 64, "chunk_length": 25, "task_spaces": 2, "K": 10,
                                     "hidden": [150, 150], "covariance": "expm"},
                      "torch_threads": torch.get_num_threads()}))


def pogp_iteration_ms(iterations: int = 20):
    import os
    from pathlib import Path
    import gamp_drake as gd
    from gamp_drake.data import build_moving_object_dataset, load_letters
    from gamp_drake.primitives.fit import chunk_config, discriminator_maps, time_independent_policy
    from gamp_drake.training import ChunkedAdversarialTrainer
    data = os.environ.get("GAMP_DATA_DIR") or str(Path(__file__).resolve().parents[2] / "shared" / "data")
    if not (Path(data) / "letters2d").is_dir():
        return None
    letters = load_letters(data, "S,J")
    train, _ = build_moving_object_dataset(letters["S"], letters["J"], seed=0)
    # What gd.fit(policy="product") trains: MLP experts 2 × 150 (expm), 64 chunks × 25 steps, K = 10.
    config = gd.FitConfig(policy="product", iterations=1)
    trainer = ChunkedAdversarialTrainer(time_independent_policy(train, config), gd.DoubleIntegrator(2, train.dt),
                                        train, discriminator_maps(train), chunk_config(config))
    trainer.train(iterations=3, progress=False)  # warm-up: compilation, first q_samples fit
    times = []
    for _ in range(iterations):
        start = time.perf_counter()
        trainer.step()
        times.append(time.perf_counter() - start)
    return round(1e3 * float(np.median(times)), 2)


if __name__ == "__main__":
    main()
