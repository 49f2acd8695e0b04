"""The executor on Ray (`gpdp sweep FILE --ray auto|ADDRESS`): every unfinished step a Ray task with the
resources the file asks for, in the environment a `--jobs` worker of its size gets; Ray retries a task whose
worker died, and the retry resumes from the step's checkpoint."""

from __future__ import annotations

import os
import socket

from gpdp.errors import GPDPError
from gpdp.interrupt import GracefulStop, Interrupted
from gpdp.sweep.execute import _failed, _progress_line, _sweep_interrupted, execute
from gpdp.sweep.plan import is_finished
from gpdp.sweep.spec import Runner, Step, Sweep

# environment variables that change how a step computes: a Ray worker gets the driver's values
WORKER_ENV_PREFIXES = ("XLA_", "JAX_", "GPDP_", "TF_CPP_MIN_LOG_LEVEL", "MUJOCO_GL", "OMP_NUM_THREADS",
                       "OPENBLAS_THREAD_TIMEOUT")


class RunInterrupted(Exception):
    """A Ray task's step stopped by SIGTERM after keeping its checkpoint (Ray retries it; it resumes from there)."""


def _ray_step(step: Step, runner: Runner, *needs) -> dict:
    """A Ray task: `needs` are the results of the steps it depends on (Ray starts it when they are ready); Ray
    sends `runner`, a module-level function, by reference, and the worker imports it."""
    try:
        return execute(step, runner)
    except Interrupted as exc:  # stopped after its checkpoint: Ray retries it, and the retry resumes there
        raise RunInterrupted(str(exc)) from None


def worker_env() -> dict[str, str]:
    """The driver's environment variables that change how a step computes (XLA and JAX flags, ...)."""
    return {k: v for k, v in os.environ.items() if k.startswith(WORKER_ENV_PREFIXES)}


def _ray_error(exc: Exception) -> str:
    cause = getattr(exc, "cause", None)
    if isinstance(cause, GPDPError):
        return str(cause)
    lines = [line for line in str(exc).strip().splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def run_ray(sweep: Sweep, address: str, runner: Runner, log=print) -> list[dict]:
    """Every unfinished step as a Ray task with the resources the file asks for; Ray schedules them."""
    try:
        import ray
    except ImportError:
        raise GPDPError("gpdp sweep --ray needs the optional extra: pip install 'gpdp[ray]'") from None
    started = not ray.is_initialized()
    if started:
        _check_reachable(address)
        try:  # auto: the cluster of RAY_ADDRESS or of `ray start` on this machine, else a new local one
            ray.init(address=None if address == "auto" else address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise GPDPError(f"cannot connect to the Ray cluster at {address}: {exc}") from None
    try:
        return _submit_and_wait(ray, sweep, runner, log)
    finally:
        if started:
            ray.shutdown()


def _check_reachable(address: str) -> None:
    """A HOST:PORT that nothing answers on is an error now, not after Ray's own minutes of retries."""
    host, sep, port = address.rpartition(":")
    if address == "auto" or "://" in address or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as exc:
        raise GPDPError(f"cannot reach the Ray head at {address} ({exc}); start it with `ray start --head` there, "
                        "or use --ray auto for this machine") from None


def ray_task_env(step: Step, driver: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a step's Ray task: the driver's XLA / JAX / GPDP variables, then what a `--jobs` worker
    of the same size gets (one CPU: single-threaded XLA matmuls and one thread in the bfloat16 kernel, measured
    2.2-3.1x faster per core in docs/sweeps.md), the short BLAS wait of every `gpdp` command (gpdp/blas.py), and
    JAX's GPU memory preallocation off for a fraction of a GPU (the default takes 75 % of the device, so two tasks
    sharing one would fail). A variable the driver sets wins."""
    from gpdp.blas import add_short_blas_wait

    env = dict(worker_env() if driver is None else driver)
    add_short_blas_wait(env)  # the short wait of every `gpdp` command (gpdp/blas.py)
    if step.num_cpus <= 1:
        env.setdefault("GPDP_AMX_THREADS", "1")
        env.setdefault("OMP_NUM_THREADS", "1")
        from gpdp.xla import add_single_threaded_matmuls

        add_single_threaded_matmuls(env)
    if 0 < step.num_gpus < 1:
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    return env


def _submit_and_wait(ray, sweep: Sweep, runner: Runner, log) -> list[dict]:
    remote = ray.remote(_ray_step)
    driver = worker_env()
    n = len(sweep.steps)
    records, refs, names = [], {}, {}
    for step in sweep.steps:
        if is_finished(step):
            records.append({"name": step.name, "skipped": True, "seconds": 0.0})
            log(_progress_line(len(records), n, records[-1]))
            continue
        options = dict(num_cpus=step.num_cpus, num_gpus=step.num_gpus, max_retries=sweep.retries,
                       retry_exceptions=[RunInterrupted], name=step.name,
                       runtime_env={"env_vars": ray_task_env(step, driver)})
        ref = remote.options(**options).remote(step, runner, *[refs[d] for d in step.needs if d in refs])
        refs[step.name], names[ref] = ref, step.name
    log(f"submitted {len(refs)} steps to Ray ({n - len(refs)} finished before)")
    pending, failures, stopped = list(refs.values()), [], []
    with GracefulStop("the sweep's Ray tasks") as stop:
        cancelled = False
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=0.1)
            if stop.requested and not cancelled:
                # a driver that exits takes its tasks with it: ask each to stop as `--jobs` children are asked
                # (a KeyboardInterrupt in a running task reaches its GracefulStop, which finishes the dispatch or
                # episode and writes the checkpoint), then wait for them before exiting
                log(f"asking the {len(pending)} unfinished Ray tasks to stop at their next checkpoint")
                for ref in pending:
                    ray.cancel(ref, force=False)
                cancelled = True
            if not ready:
                continue
            try:
                record = ray.get(ready[0])
            except ray.exceptions.TaskCancelledError:
                stopped.append(names[ready[0]])
                continue
            except ray.exceptions.RayError as exc:
                if cancelled and isinstance(getattr(exc, "cause", None), RunInterrupted):
                    stopped.append(names[ready[0]])
                    continue
                record = {"name": names[ready[0]], "skipped": False, "error": _ray_error(exc)}
                failures.append(record)
                records.append(record)
                log(f"[{len(records)}/{n}] failed {record['name']}: {record['error']}")
                continue
            records.append(record)
            log(_progress_line(len(records), n, record))
        if cancelled:
            raise _sweep_interrupted(stop.first_signal, len(records), n, sorted(stopped))
    if failures:
        raise _failed(failures, n)
    return records
