"""Per-kernel profile of the jitted GPDP (or Diffusion-QL) update (batch 256): traces one chunk of updates with
the JAX profiler and sums the duration of every XLA kernel (thunk) by kind, in thread-milliseconds per update,
beside the wall time per update and the busy time of each thread.

    python benchmarks/profile_update.py                  # 50 updates, prints the table
    python benchmarks/profile_update.py --batch 128
    python benchmarks/profile_update.py --precision bfloat16 [--agent dql]

`ffi_call` is gpdp.kernels' AMX matmul (bfloat16), packing included.
Kinds: `ynn_fusion` are matmuls (with their fused elementwise epilogues) run by XLA's YNNPACK library,
`dot` the matmuls left to Eigen (mostly weight gradients X^T dY), the rest elementwise loop fusions:
Mish and its derivative (`minimum_exponential`, `divide_select`, `select_multiply`, `multiply_select`),
Adam and the Polyak step (`multiply_add`), layout copies. Thread time, not wall time: with two cores
busy the wall time per update is about half the total. Tracing itself adds some overhead.
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import tempfile
import time

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from gpdp.agents.gpdp import GPDP, GPDPConfig  # noqa: E402
from gpdp.bench import _random_data  # noqa: E402
from gpdp.training import make_chunk_fn  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--updates", type=int, default=50)
    p.add_argument("--activation", default="mish")
    p.add_argument("--precision", default="float32", help="--matmul-precision of the agent")
    p.add_argument("--agent", choices=("gpdp", "dql"), default="gpdp")
    args = p.parse_args()

    if args.agent == "dql":
        from gpdp.agents.diffusion_ql import DQL, DQLConfig

        agent = DQL(DQLConfig(activation=args.activation, matmul_precision=args.precision), 17, 6)
    else:
        agent = GPDP(GPDPConfig(activation=args.activation, matmul_precision=args.precision), 17, 6)
    data = _random_data(100_000)
    chunk = make_chunk_fn(agent.update, args.batch, args.updates)
    state = agent.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    state, _ = chunk(state, data, key, jnp.uint32(0))
    jax.block_until_ready(state)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            state, _ = chunk(state, data, key, jnp.uint32(args.updates))
            jax.block_until_ready(state)
            wall = time.perf_counter() - t0
        profile = jax.profiler.ProfileData.from_file(glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0])
        kinds: collections.Counter = collections.Counter()
        threads: collections.Counter = collections.Counter()
        for plane in profile.planes:
            for line in plane.lines:
                for ev in line.events:
                    name = ev.name
                    if name.startswith(("Thunk", "$", "Slinky", "Pjit", "end:", "Common")) or name.startswith("while"):
                        continue  # containers and host-side events, not kernels
                    kinds[re.sub(r"[._]\d+$", "", name)] += ev.duration_ns
                    threads[line.name.split("/")[0]] += ev.duration_ns
    total = sum(kinds.values())
    print(f"{args.agent.upper()} update, batch {args.batch}, {args.activation}, {args.precision} matmuls: kernel "
          f"thread-time per update {total / 1e6 / args.updates:.2f} ms, wall {1e3 * wall / args.updates:.2f} ms "
          f"(traced); busy per thread kind: "
          + ", ".join(f"{k} {v / 1e6 / args.updates:.2f} ms" for k, v in threads.most_common()))
    print("| kernel kind | thread-ms / update | share |")
    print("|---|---:|---:|")
    for name, ns in kinds.most_common(14):
        print(f"| {name} | {ns / 1e6 / args.updates:.3f} | {100 * ns / total:.1f} % |")


if __name__ == "__main__":
    main()
