"""Does a GPDP run train slower inside `gpdp sweep` than on its own? The same run (the paper's networks, batch
256, float32 or the default precision) trained three ways, alternated `--rounds` times, nothing else running:

  standalone   `gpdp train gpdp ...` in its own process, both cores (what the tables' speeds compare with)
  sweep        `gpdp sweep FILE`: the run as a step of a one-task sweep in the sweep's own process, after the
               sweep has parsed its file and checked its inputs (the local executor)
  sweep-step   `gpdp sweep FILE --step NAME` pinned to one core with single-threaded matmuls: what each process
               of `gpdp sweep --jobs 2` runs

Each trains `--steps` updates on a synthetic 100k-transition Walker2d-shaped dataset; the speed is the median
`updates_per_s` of its progress.csv rows after the first (which holds the compilation).

    python benchmarks/sweep_overhead.py --rounds 2 --steps 4000 --out results/bench/sweep_overhead.json
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def synthetic_dataset(path: Path) -> None:
    from gpdp.data import OfflineDataset

    rng = np.random.default_rng(0)
    n, ep = 100_000, 1000
    obs = rng.normal(size=(n, 17)).astype(np.float32)
    term = np.zeros(n, bool)
    trunc = np.zeros(n, bool)
    trunc[ep - 1::ep] = True
    OfflineDataset.from_arrays(
        {"observations": obs, "actions": rng.uniform(-1, 1, (n, 6)).astype(np.float32),
         "rewards": rng.normal(size=n).astype(np.float32), "next_observations": np.roll(obs, -1, axis=0),
         "terminations": term, "truncations": trunc},
        {"env_id": "Walker2d-v5", "action_low": [-1.0] * 6, "action_high": [1.0] * 6, "size": n, "seed": 0,
         "num_envs": 16, "reset_seeds": "protocol"}).save(path)  # the metadata the sweep checks its dataset by


def speed(run: Path) -> float:
    with open(run / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return statistics.median(float(r["updates_per_s"]) for r in rows[1:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    from gpdp.checkpoint import machine
    from gpdp.sweep import job_env

    tmp = Path(tempfile.mkdtemp())
    data = tmp / "d.npz"
    synthetic_dataset(data)
    train = ["--steps", str(args.steps), "--updates-per-dispatch", "500", "--checkpoint-every", str(args.steps),
             "--log-every", "500", "--quiet"]
    sweep = tmp / "s.toml"
    results: dict[str, list[float]] = {"standalone": [], "sweep": [], "sweep-step": []}
    gpdp = [sys.executable, "-m", "gpdp.cli"]
    for _ in range(args.rounds):
        for how in results:
            out = tmp / "o"
            shutil.rmtree(out, ignore_errors=True)
            run = out / "walker2d-v5" / "runs" / "gpdp-seed0"
            env, pin = dict(os.environ), None
            if how == "standalone":
                run = tmp / "standalone"
                shutil.rmtree(run, ignore_errors=True)
                argv = [*gpdp, "train", "gpdp", "--dataset", str(data), "--out", str(run), *train]
            else:
                run.parent.mkdir(parents=True)
                shutil.copy(data, out / "walker2d-v5" / "dataset.npz")  # the dataset step is finished
                sweep.write_text(f'out = "{out}"\ntasks = ["Walker2d-v5"]\n[dataset]\nsize = 100000\nnum_envs = 16\n'
                                 f'[[runs]]\nalgorithms = ["gpdp"]\nseeds = [0]\nsteps = {args.steps}\n'
                                 f'updates_per_dispatch = 500\ncheckpoint_every = {args.steps}\nlog_every = 500\n'
                                 '[report]\ntables = false\n')
                argv = [*gpdp, "sweep", str(sweep), "--quiet"]
                if how == "sweep-step":
                    argv += ["--step", "Walker2d-v5 gpdp-seed0"]
                    env, pin = job_env((0,)), (0,)
            proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            if pin is not None:
                os.sched_setaffinity(proc.pid, pin)
            _, err = proc.communicate()
            if proc.returncode != 0:
                print(f"{how} failed: {err[-2000:]}", file=sys.stderr)
                return 1
            results[how].append(round(speed(run), 1))
            print(how, results[how][-1], flush=True)
    record = {"command": "python benchmarks/sweep_overhead.py " + " ".join(sys.argv[1:]), "machine": machine(),
              "updates_per_s": results, "median": {k: statistics.median(v) for k, v in results.items()}}
    print(json.dumps(record["median"]))
    if args.out is not None:
        args.out.write_text(json.dumps(record, indent=2) + "\n")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
