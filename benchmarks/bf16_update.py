"""First measurement for the bf16 route of the update-speed issue: the GPDP / Diffusion-QL update with every
MLP computing in bfloat16 (flax Dense dtype=bfloat16: bf16 matmul inputs and activations between layers,
float32 parameters and optimiser state, outputs cast back to float32), against float32, interleaved in one
process, nothing else running. Only speed: whether it learns the same is not measured here.

    python benchmarks/bf16_update.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json

import jax.numpy as jnp

import gpdp.nets as nets
from gpdp.bench import update_steps_per_s


def measure(kind: str, precision: str, repeats: int) -> float:
    nets.COMPUTE_DTYPE[0] = jnp.bfloat16 if precision == "bfloat16" else None
    if kind == "gpdp":
        from gpdp.agents.gpdp import GPDP, GPDPConfig

        return update_steps_per_s(GPDP(GPDPConfig(), 17, 6), 256, 500, repeats)
    from gpdp.agents.diffusion_ql import DQL, DQLConfig

    return update_steps_per_s(DQL(DQLConfig(), 17, 6), 256, 100, repeats)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    res = {}
    for kind in ("gpdp", "dql"):
        for _ in range(2):  # interleaved: fp32, bf16, fp32, bf16
            for precision in ("float32", "bfloat16"):
                res.setdefault(f"{kind}_{precision}", []).append(round(measure(kind, precision, args.repeats), 1))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
