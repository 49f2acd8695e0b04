"""OpenBLAS's wait after each call. Nothing here imports NumPy: the setting only acts if it is in the
environment before NumPy or SciPy load their OpenBLAS.

The GP's fits and factorisations always use two BLAS threads (`gpdp.gp.GP_BLAS_THREADS`: the thread count
changes the last bits), as a run does when it fits its guidance and a policy does when it loads one. After each
call OpenBLAS's second thread spins for its default timeout (2^28 cycles, about 0.1 s), and on a process pinned
to one core, as every `gpdp sweep --jobs` step is, it spins on the core the first thread needs, so the GP's many
small calls stall. Measured on a 2-core AMD EPYC (family 26 model 2) with nothing else running
(`python benchmarks/blas_wait.py`), `ExactGP.fit` of 600 / 1000 points took:

    pinned to one core      49.2 / 90.4 s with the default wait, 3.1 / 3.3 s with OPENBLAS_THREAD_TIMEOUT=4
    on both cores            1.3 / 3.4 s with the default wait, 0.53 / 1.67 s with OPENBLAS_THREAD_TIMEOUT=4

and the fitted GP was bit for bit the same in all four (the timeout is how long a thread waits, not how the work
is split). So every `gpdp` command, and every step a sweep runs on Ray, sets OPENBLAS_THREAD_TIMEOUT=4 (2^4
cycles: the second thread sleeps almost at once). A user's own setting wins.
"""

from __future__ import annotations

import os
import sys

SHORT_THREAD_TIMEOUT = "4"


def add_short_blas_wait(env) -> bool:
    """Set OPENBLAS_THREAD_TIMEOUT in env (a mapping of environment variables) unless it is set already."""
    if "OPENBLAS_THREAD_TIMEOUT" in env:
        return False
    env["OPENBLAS_THREAD_TIMEOUT"] = SHORT_THREAD_TIMEOUT
    return True


def prefer_short_blas_wait() -> bool:
    """In this process, if NumPy has not loaded OpenBLAS yet (then the setting could no longer act)."""
    return "numpy" not in sys.modules and add_short_blas_wait(os.environ)
