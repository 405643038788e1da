"""Wall-clock budgets on a cold numba cache: the first trained letter of a `letters` run must get
about the iterations of the second (the kernels are compiled in a warm-up before the clock).
Prints JSON: iterations per letter, their ratio, training and set-up seconds."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data-dir", default=os.environ.get("GAMP_DATA_DIR"))
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}  # an empty cache: every kernel compiles
        letters = ["--data-dir", args.data_dir, "--letters", "G,S"] if args.data_dir else []
        command = [str(Path(sys.executable).with_name("gamp-drake")), "letters", *letters, "--methods", "gamp",
                   "--seconds", str(args.seconds), "--no-progress", "--out", f"{out}/results.json"]
        subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL)
        results = json.loads(Path(out, "results.json").read_text())
    names = list(results["iterations"])
    first, second = (results["iterations"][n] for n in names[:2])
    print(json.dumps({"letters": names, "iterations": results["iterations"],
                      "first_over_second": round(first / second, 3), "seconds": args.seconds,
                      "train_seconds": results["train_seconds"], "setup_seconds": results["setup_seconds"]}))


if __name__ == "__main__":
    main()
