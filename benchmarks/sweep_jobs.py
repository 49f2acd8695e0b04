"""Does `gpdp sweep --jobs N` train more updates per second than one run at a time? (the cross-task campaign)

One run at a time uses every core through XLA's threads and the bfloat16 kernel's helper thread; `--jobs N`
gives each of N steps one core (pinned, single-threaded matmuls: `gpdp.sweep.job_env`). This times the GPDP
and Diffusion-QL updates (the paper's networks, batch 256, the default matmul precision, as `gpdp bench`) in
both arrangements, alternating them for `--rounds` rounds so that the machine's drift hits both alike:

  alone     one process, the default environment, all CPUs
  jobs      one process per CPU at once, each in the environment and on the core `gpdp sweep --jobs` gives it

and prints one JSON object: updates/s of each process and the total over the processes running at once. Run
it with nothing else on the machine.

    python benchmarks/sweep_jobs.py --rounds 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

WORKER = """
import json, sys
import jax
from gpdp.agents.diffusion_ql import DQL, DQLConfig
from gpdp.agents.gpdp import GPDP, GPDPConfig
from gpdp.bench import update_steps_per_s
res = {}
for name, agent_cls, config_cls, updates in (("gpdp", GPDP, GPDPConfig, 500), ("dql", DQL, DQLConfig, 100)):
    agent = agent_cls(config_cls(), 17, 6)
    res[name] = round(update_steps_per_s(agent, 256, updates, int(sys.argv[1])), 1)
    res["precision"] = agent.config.matmul_precision
print(json.dumps(res))
"""


def run_processes(slots: list[tuple[int, ...]] | None, repeats: int) -> list[dict]:
    """Run the worker once per slot, all at once (None: one process, default environment, no pinning)."""
    from gpdp.sweep import job_env

    procs = []
    for cores in slots or [None]:
        env = dict(os.environ) if cores is None else job_env(cores)
        p = subprocess.Popen([sys.executable, "-c", WORKER, str(repeats)], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        if cores is not None:
            os.sched_setaffinity(p.pid, cores)
        procs.append(p)
    out = []
    for p in procs:
        stdout, stderr = p.communicate()
        if p.returncode != 0:
            raise SystemExit(f"worker failed: {stderr.strip().splitlines()[-1] if stderr.strip() else p.returncode}")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--repeats", type=int, default=7, help="timed chunks per measurement (median)")
    args = p.parse_args()
    from gpdp.sweep import job_slots

    slots = job_slots(len(os.sched_getaffinity(0)))
    rounds = []
    for _ in range(args.rounds):
        alone = run_processes(None, args.repeats)
        jobs = run_processes(slots, args.repeats)
        rounds.append({"alone": alone, "jobs": jobs,
                       "total_updates_per_s": {k: {"alone": alone[0][k], "jobs": round(sum(j[k] for j in jobs), 1)}
                                               for k in ("gpdp", "dql")}})
    print(json.dumps({"command": f"python benchmarks/sweep_jobs.py --rounds {args.rounds} --repeats {args.repeats}",
                      "cpus": len(slots), "processor": platform.processor() or platform.machine(),
                      "precision": rounds[0]["alone"][0]["precision"], "rounds": rounds}, indent=1))


if __name__ == "__main__":
    main()
