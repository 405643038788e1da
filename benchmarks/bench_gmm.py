"""Timed figures of the GMM discriminator; prints one JSON object.

em10_ms: median time of 10 EM steps on 1,000 2-D points with K = 20 components.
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
    print(json.dumps({"em10_ms": round(1e3 * float(np.median(times)), 3), "points": 1000, "K": 20,
                      "D": 2, "torch_threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
