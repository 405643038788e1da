"""Timed figures of Algorithm 2 on the Panda; prints one JSON object.

policy_iteration_ms / policy_iteration_ms_torch_loop: one Algorithm-1 iteration against the
ensemble (L = 5 members, M = 16 samples each, T = 200, 6-D tip state) with the compiled ensemble
rollout and with the per-step torch graph. With --full: full_iteration_s, one iteration of the
loop with the defaults (10 s policy update, 10 executions of 2 s in a 2-process pool, 10 s
dynamics update), budgeted at ≤ 60 s. Needs the letters data ($GAMP_DATA_DIR or
../shared/data).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    torch.set_num_threads(1)
    from gamp_drake.data import letters_in_plane, load_letters
    from gamp_drake.systems.executions import ExecutionSetup, execute_many
    from gamp_drake.systems.hardware import reference_tip_position
    from gamp_drake.training import Algorithm2, Algorithm2Config
    data = os.environ.get("GAMP_DATA_DIR") or str(Path(__file__).resolve().parents[2] / "shared" / "data")
    demos = letters_in_plane(load_letters(data, "G")["G"], reference_tip_position() + np.array([0, 0, 0.05]))
    setup = ExecutionSetup()
    loop = Algorithm2(demos, lambda pol, p0, seeds, disc: execute_many(pol, p0, seeds, setup, 2, disc),
                      Algorithm2Config(learn_mass=True, mass_spread=0.3))  # as panda-draw
    figures = {}
    for compiled, key in ((True, "policy_iteration_ms"), (False, "policy_iteration_ms_torch_loop")):
        loop.policy_trainer.generator.compiled = compiled
        loop.policy_trainer.train(iterations=3, progress=False)
        start = time.perf_counter()
        loop.policy_trainer.train(iterations=20, progress=False)
        figures[key] = round((time.perf_counter() - start) / 20 * 1e3, 2)
    loop.policy_trainer.generator.compiled = True
    if "--full" in sys.argv:
        figures["full_iteration_s"] = round(loop.iterate()["seconds"], 2)
    figures.update({"batch": {"L": 5, "M": 16, "T": 200, "state_dim": 6}, "torch_threads": 1})
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
