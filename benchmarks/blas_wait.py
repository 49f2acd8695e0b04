"""How long does the GP's fit take on one core, with OpenBLAS's default wait and with the short one that a
one-core `gpdp` process sets (gpdp/blas.py)? And is the fitted GP the same bit for bit?

For each number of points, `ExactGP.fit` (17 inputs, 6 outputs, synthetic data as `gpdp bench` makes it, its
two BLAS threads) runs in a fresh process in four arrangements: pinned to one core or not, and
OPENBLAS_THREAD_TIMEOUT unset (OpenBLAS's 2^28-cycle spin) or 4. Prints one JSON line per arrangement with the
fit's seconds and a hash of its alpha and L^-1, then the machine. Run it with nothing else on the machine.

    python benchmarks/blas_wait.py --points 600 1000
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

WORKER = """
import hashlib, json, os, sys, time
if sys.argv[2] == "pinned":
    os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
import numpy as np
from threadpoolctl import threadpool_limits
from gpdp.gp import ExactGP
n = int(sys.argv[1])
with threadpool_limits(limits=1):  # the data the same in every arrangement
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 17))
    w = rng.normal(size=(17, 6)) / 4
    y = np.tanh(x @ w) + 0.05 * rng.normal(size=(n, 6))
t0 = time.perf_counter()
gp = ExactGP.fit(x, y)
seconds = time.perf_counter() - t0
h = hashlib.sha256(np.concatenate([gp.alpha.ravel(), gp.chol_inv.ravel()]).tobytes()).hexdigest()[:16]
print(json.dumps({"fit_s": round(seconds, 2), "gp_hash": h}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, nargs="+", default=[600, 1000])
    args = p.parse_args()
    if not hasattr(os, "sched_setaffinity"):
        sys.exit("blas_wait.py pins a process to one core: it needs Linux's sched_setaffinity")
    base = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    for n in args.points:
        for placement in ("pinned", "unpinned"):
            for timeout in (None, "4"):
                env = dict(base, **({"OPENBLAS_THREAD_TIMEOUT": timeout} if timeout else {}))
                out = subprocess.run([sys.executable, "-c", WORKER, str(n), placement], env=env, check=True,
                                     capture_output=True, text=True).stdout
                print(json.dumps({"points": n, "placement": placement, "openblas_thread_timeout": timeout,
                                  **json.loads(out.strip().splitlines()[-1])}), flush=True)
    from gpdp.checkpoint import machine

    print(json.dumps({"machine": machine()}))


if __name__ == "__main__":
    main()
