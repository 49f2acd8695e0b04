"""Which library multiplies the update's float32 matrices fastest on this CPU, and what that does to the updates.

The speed records compare GPDP's update with XLA's own 256 x 256 x 256 product, but XLA's default CPU product
is not the only one here: numpy's BLAS (OpenBLAS) and XLA's CPU options that hand dots to oneDNN or XNNPACK
are others. Each candidate runs in its own process (XLA reads its flags once, at start), nothing else should
be running:

- the float32 products at the update's shapes, batch 256 (M x K x N): a hidden layer 256 x 256 x 256, a
  critic's first layer 256 x 23 x 256 (17-d state + 6-d action), the noise network's first layer 256 x 39 x
  256 (+ 16 time features), an output layer 256 x 256 x 6; `calls` independent products of one input with
  different weights, as a layer's forward and backward passes are, all in one call (numpy: a Python loop; XLA:
  one compiled program with every product written out, so neither a loop nor a slice of the weights is timed),
  median GFLOP/s over repeats;
- the chain y <- y @ q of 256^3 products (q orthogonal), gpdp.bench.chain_gflops, the measure `gpdp bench`
  names the best library by;
- for each XLA setting, GPDP's and D-QL's update/s (paper networks, batch 256, float32; gpdp.bench), and for
  the FFI route (XLA's products handed to numpy's BLAS by gpdp.kernels, matmul precision float32-blas) the same.

An earlier version timed XLA's products inside `lax.map`, whose loop and weight slices cost XLA a third of its
rate at 256^3 and four fifths at 256 x 23 x 256; a single `jax.jit(lambda a, b: a @ b)` call per product pays
the dispatch each time (68 against 101 GFLOP/s in one program, same run): neither is what a compiled update sees.

    python benchmarks/matmul_libraries.py --out results/bench/matmul_libraries.json

prints a table and writes the record (CPU, commit, threads, every rate).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

SHAPES = ((256, 256, 256), (256, 23, 256), (256, 39, 256), (256, 256, 6))
CANDIDATES = {  # name: (kind, XLA_FLAGS)
    "numpy (OpenBLAS)": ("numpy", ""),
    "XLA default": ("xla", ""),
    "XLA + BLAS FFI (matmul precision float32-blas)": ("blas-ffi", ""),
    "XLA + oneDNN (--xla_cpu_use_onednn)": ("xla", "--xla_cpu_use_onednn=true"),
    "XLA + XNNPACK dots (--xla_cpu_experimental_xnn_fusion_type=dot)": (
        "xla", "--xla_cpu_experimental_xnn_fusion_type=dot"),
    "XLA without the thunk runtime (--xla_cpu_use_thunk_runtime=false)": ("xla", "--xla_cpu_use_thunk_runtime=false"),
}


def _worker(kind: str, calls: int, repeats: int, updates: bool) -> dict:
    """In this process: the products' GFLOP/s (and the updates' rates for XLA)."""
    import numpy as np

    from gpdp.bench import _median_time

    def median(fn) -> float:
        fn()  # compile and warm up first
        return _median_time(fn, repeats)

    rng = np.random.default_rng(0)
    out: dict = {"products": {}}
    for m, k, n in SHAPES:
        x = rng.normal(size=(m, k)).astype(np.float32)
        w = [(rng.normal(size=(k, n)) / np.sqrt(k)).astype(np.float32) for _ in range(calls)]
        if kind == "numpy":
            from threadpoolctl import threadpool_info

            def run(x=x, w=w):
                for wi in w:
                    x @ wi

            out["library"] = [(i.get("internal_api"), i.get("architecture"), i.get("num_threads"))
                              for i in threadpool_info()]
            seconds = median(run)
        else:
            import jax
            import jax.numpy as jnp

            from gpdp import kernels

            mm = kernels.blas_matmul if kind == "blas-ffi" else (lambda a, b: a @ b)
            ws = [jnp.asarray(wi) for wi in w]

            def many_of(x, ws, mm=mm):  # every product written out in one program: no loop, no slice of the weights
                return [mm(x, wi) for wi in ws]

            many = jax.jit(many_of)

            xs = jnp.asarray(x)
            seconds = median(lambda xs=xs, ws=ws, many=many: jax.block_until_ready(many(xs, ws)))
        out["products"][f"{m}x{k}x{n}"] = round(2 * m * k * n * calls / seconds / 1e9, 1)
    from gpdp.bench import chain_gflops

    out["chain_256"] = round(chain_gflops(kind, 256, calls, repeats), 1)
    if kind != "numpy" and updates:
        from gpdp.agents.diffusion_ql import DQL, DQLConfig
        from gpdp.agents.gpdp import GPDP, GPDPConfig
        from gpdp.bench import update_steps_per_s

        precision = "float32-blas" if kind == "blas-ffi" else "float32"
        out["gpdp_update_steps_per_s"] = round(update_steps_per_s(
            GPDP(GPDPConfig(matmul_precision=precision), 17, 6), 256, 200, repeats), 1)
        out["dql_update_steps_per_s"] = round(update_steps_per_s(
            DQL(DQLConfig(matmul_precision=precision), 17, 6), 256, 50, repeats), 1)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help="write the record here (JSON)")
    p.add_argument("--calls", type=int, default=100, help="products per timing")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--no-updates", action="store_true", help="only the products")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(args.worker, args.calls, args.repeats, not args.no_updates)))
        return 0
    from gpdp.checkpoint import atomic_write_json, git_commit, machine

    rows = {}
    for name, (kind, flags) in CANDIDATES.items():
        env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
        cmd = [sys.executable, __file__, "--worker", kind, "--calls", str(args.calls), "--repeats",
               str(args.repeats)] + (["--no-updates"] if args.no_updates else [])
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            rows[name] = {"error": (proc.stderr.strip().splitlines() or ["?"])[-1]}
        else:
            rows[name] = json.loads(proc.stdout.strip().splitlines()[-1])
        rows[name]["xla_flags"] = flags
        print(name, json.dumps(rows[name]), flush=True)
    ok = {n: r for n, r in rows.items() if "products" in r}
    best = max(ok, key=lambda n: ok[n]["products"]["256x256x256"])
    best_chain = max(ok, key=lambda n: ok[n]["chain_256"])
    record = {"kind": "gpdp-matmul-libraries", "git_commit": git_commit(), "machine": machine(),
              "threads": os.cpu_count(), "calls": args.calls, "repeats": args.repeats, "candidates": rows,
              "best_256": {"library": best, "gflops": ok[best]["products"]["256x256x256"]},
              "best_chain_256": {"library": best_chain, "gflops": ok[best_chain]["chain_256"]}}
    print(f"best 256x256x256 float32 product: {best}, {ok[best]['products']['256x256x256']} GFLOP/s; "
          f"best chain: {best_chain}, {ok[best_chain]['chain_256']} GFLOP/s")
    if args.out:
        atomic_write_json(args.out, record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
