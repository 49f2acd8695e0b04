"""Update throughput by matmul route, for the update-speed issue: GPDP and Diffusion-QL (paper networks, batch
256, Adam) in float32, with --matmul-precision bfloat16 (gpdp.kernels: bfloat16 operands, float32
accumulation, AMX on this CPU), and through XLA's own bfloat16 route (every MLP operation in bfloat16, flax
Dense dtype; nets.COMPUTE_DTYPE), timed interleaved in one process. `--xla-flags` adds XLA's CPU library
routes (oneDNN, XNNPACK, YNNPACK fusions) for GPDP, each in a fresh process since XLA reads its flags once.

    python benchmarks/precision_update.py [--rounds 2] [--xla-flags] [--out results/bench/precision_update.json]

Run with nothing else on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

XLA_FLAG_SETS = [
    "",
    "--xla_cpu_use_onednn=true",
    "--xla_cpu_use_onednn=true --xla_cpu_experimental_onednn_fusion_type=dot",
    "--xla_cpu_use_xnnpack=true",
    "--xla_cpu_experimental_ynn_fusion_type=+individual_dot",
    "--xla_cpu_experimental_ynn_fusion_type=+eltwise",
]
ROUTES = ("float32", "bfloat16", "xla-bfloat16")


def measure(kind: str, route: str, repeats: int) -> float:
    import jax.numpy as jnp

    import gpdp.nets as nets
    from gpdp.bench import update_steps_per_s

    nets.COMPUTE_DTYPE[0] = jnp.bfloat16 if route == "xla-bfloat16" else None
    precision = "bfloat16" if route == "bfloat16" else "float32"
    try:
        if kind == "gpdp":
            from gpdp.agents.gpdp import GPDP, GPDPConfig

            return update_steps_per_s(GPDP(GPDPConfig(matmul_precision=precision), 17, 6), 256, 500, repeats)
        from gpdp.agents.diffusion_ql import DQL, DQLConfig

        return update_steps_per_s(DQL(DQLConfig(matmul_precision=precision), 17, 6), 256, 100, repeats)
    finally:
        nets.COMPUTE_DTYPE[0] = None


def run_routes(rounds: int, repeats: int, routes=ROUTES, kinds=("gpdp", "dql")) -> dict:
    res: dict = {}
    for _ in range(rounds):
        for kind in kinds:
            for route in routes:
                try:
                    rate = round(measure(kind, route, repeats), 1)
                except Exception as e:  # an XLA route that does not compile under some flags
                    rate = f"error: {str(e).splitlines()[0][:120]}"
                res.setdefault(kind, {}).setdefault(route, []).append(rate)
                print(f"{os.environ.get('XLA_FLAGS', '')!r:60s} {kind:5s} {route:13s} {rate}", file=sys.stderr,
                      flush=True)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--xla-flags", action="store_true",
                    help="also GPDP under each XLA_FLAGS set, float32 and XLA bfloat16, one process per set")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.child:  # one XLA_FLAGS set, in its own process
        print(json.dumps(run_routes(1, args.repeats, ("float32", "xla-bfloat16"), ("gpdp",))))
        return 0
    import jax

    from gpdp import kernels
    from gpdp.checkpoint import git_commit, machine

    report = {"command": "python benchmarks/precision_update.py " + " ".join(sys.argv[1:]),
              "git_commit": git_commit(),
              "machine": {**machine(), "jax": jax.__version__, "bf16_matmul": kernels.acceleration()},
              "updates_per_s": run_routes(args.rounds, args.repeats)}
    report["medians"] = {k: {r: statistics.median(v) for r, v in d.items() if all(isinstance(x, float) for x in v)}
                         for k, d in report["updates_per_s"].items()}

    def save():  # after every stage, so a stopped sweep keeps what it measured
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            tmp = args.out.with_suffix(".part")
            tmp.write_text(json.dumps(report, indent=1) + "\n")
            tmp.replace(args.out)

    save()
    if args.xla_flags:
        report["xla_flags"] = {}
        for flags in XLA_FLAG_SETS:
            env = dict(os.environ, XLA_FLAGS=flags)
            proc = subprocess.run([sys.executable, __file__, "--child", "--repeats", str(args.repeats)], env=env,
                                  capture_output=True, text=True)
            out = proc.stdout.strip().splitlines()
            report["xla_flags"][flags or "(none)"] = json.loads(out[-1]) if proc.returncode == 0 and out else {
                "error": proc.stderr.strip().splitlines()[-1][:200] if proc.stderr.strip() else "failed"}
            save()
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
