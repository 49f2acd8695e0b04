"""The executors on this machine: every step one after another in this process, or `--jobs N` steps at once,
each in its own process pinned to its own share of the CPUs."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Any

from gpdp.errors import GPDPError
from gpdp.interrupt import GracefulStop, Interrupted, signal_name
from gpdp.sweep.execute import _failed, _progress_line, _sweep_interrupted, execute
from gpdp.sweep.plan import _show, is_finished, start_order
from gpdp.sweep.spec import Runner, Step, Sweep


def run_local(sweep: Sweep, runner: Runner, log=print) -> list[dict]:
    """Every step, one after another, in this process."""
    records = []
    n = len(sweep.steps)
    with GracefulStop("the sweep") as stop:  # a signal between steps starts no further step
        for i, step in enumerate(sweep.steps, 1):
            if stop.requested:
                raise _sweep_interrupted(stop.first_signal, i - 1, n, [])
            if not is_finished(step):
                log(f"[{i}/{n}] running {step.name} -> {_show(step.out)}")
            try:
                record = execute(step, runner)
            except Interrupted as exc:  # the step kept its checkpoint; `gpdp sweep FILE` resumes it
                log(f"[{i}/{n}] interrupted {step.name} at {exc.step:,} of {exc.total:,}; its checkpoint is kept in "
                    f"{_show(step.out)}")
                raise _sweep_interrupted(exc.signum, i - 1, n, [step.name]) from None
            records.append(record)
            log(_progress_line(i, n, record))
    return records


def job_slots(jobs: int) -> list[tuple[int, ...]]:
    """This process's CPUs split into `jobs` disjoint, near-equal sets: one per step running at once."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    if jobs < 1:
        raise GPDPError(f"--jobs must be at least 1, got {jobs}")
    if jobs > len(cpus):
        raise GPDPError(f"--jobs {jobs} is more than the {len(cpus)} CPU(s) this process may use: each step running "
                        "at once gets at least one core of its own")
    return [tuple(cpus[i * len(cpus) // jobs:(i + 1) * len(cpus) // jobs]) for i in range(jobs)]


def job_env(cores: tuple[int, ...]) -> dict[str, str]:
    """The environment of a step's process on `cores`: on one core, single-threaded XLA matmuls and no second
    thread in the bfloat16 kernel (both bit for bit the same; measured in docs/sweeps.md), unless the user set
    them."""
    from gpdp.xla import add_single_threaded_matmuls

    env = dict(os.environ)
    if len(cores) == 1:
        env.setdefault("GPDP_AMX_THREADS", "1")
        add_single_threaded_matmuls(env)
    return env


@dataclass
class _Job:
    step: Step
    slot: int
    proc: subprocess.Popen
    stdout: Any
    stderr: Any


def _start_job(sweep: Sweep, step: Step, slot: int, cores: tuple[int, ...]) -> _Job:
    argv = [sys.executable, "-m", "gpdp.cli", "sweep", str(sweep.source), "--step", step.name]
    out, err = tempfile.TemporaryFile(), tempfile.TemporaryFile()  # files, not pipes: a chatty step cannot block
    proc = subprocess.Popen(argv, stdout=out, stderr=err, env=job_env(cores))
    if hasattr(os, "sched_setaffinity"):  # pinned from here, not in a preexec_fn: that would fork a JAX process
        with contextlib.suppress(ProcessLookupError):  # (the new one has started no thread yet; its threads inherit)
            os.sched_setaffinity(proc.pid, cores)
    return _Job(step, slot, proc, out, err)


def _job_result(job: _Job) -> tuple[str, dict]:
    """('done' | 'interrupted' | 'failed', record) of a job whose process has exited."""
    rc = job.proc.returncode
    job.stdout.seek(0)
    job.stderr.seek(0)
    lines = job.stdout.read().decode(errors="replace").strip().splitlines()
    err = [line for line in job.stderr.read().decode(errors="replace").splitlines() if line.strip()]
    job.stdout.close()
    job.stderr.close()
    if rc == 0 and lines:
        with contextlib.suppress(ValueError):
            return "done", json.loads(lines[-1])
    if rc in (128 + signal.SIGINT, 128 + signal.SIGTERM, -signal.SIGINT, -signal.SIGTERM):
        return "interrupted", {"name": job.step.name, "skipped": False, "interrupted": True,
                               "signum": abs(rc) - 128 if rc > 0 else -rc}
    said = next((line for line in reversed(err) if line.startswith("gpdp: error:")), None)
    if said is not None:
        error = said.removeprefix("gpdp: error:").strip()
    else:
        error = f"its process exited with status {rc}" + (f": {err[-1].strip()}" if err else "")
    return "failed", {"name": job.step.name, "skipped": False, "error": error}


def run_parallel(sweep: Sweep, jobs: int, log=print, poll_s: float = 0.2) -> list[dict]:
    """Every unfinished step in its own process (`gpdp sweep FILE --step NAME`), `jobs` at a time, each pinned
    to its own cores; a step starts when the steps it needs have finished, and of the ready ones the one with the
    longest remaining chain after it (start_order) first. SIGTERM or Ctrl-C stops every
    running step at its next checkpoint (they keep it; calling the sweep again resumes them) and raises
    gpdp.Interrupted; a second Ctrl-C aborts them at once."""
    slots = job_slots(jobs)
    n = len(sweep.steps)
    records: list[dict] = []
    done: set[str] = set()
    failed: dict[str, str] = {}
    waiting: list[Step] = []
    for step in sweep.steps:
        if is_finished(step):
            done.add(step.name)
            records.append({"name": step.name, "skipped": True, "seconds": 0.0})
            log(_progress_line(len(records), n, records[-1]))
        else:
            waiting.append(step)
    waiting = start_order(waiting)
    running: dict[int, _Job] = {}
    stopping: list[int] = []  # the signals received (the first decides the exit status)
    interrupted: list[str] = []

    def stop(signum=signal.SIGTERM, frame=None):
        if stopping and signum == signal.SIGINT:  # the second Ctrl-C: abort the steps at once
            for job in running.values():
                with contextlib.suppress(ProcessLookupError):
                    job.proc.send_signal(signal.SIGINT)
            raise KeyboardInterrupt
        stopping.append(signum)
        log(f"gpdp: {signal_name(signum)} received: the running steps stop at their next checkpoint"
            + (" (Ctrl-C again aborts them at once)" if signum == signal.SIGINT else ""))
        for job in running.values():  # a step started in this process group got the terminal's SIGINT too
            with contextlib.suppress(ProcessLookupError):
                job.proc.send_signal(signal.SIGTERM)

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        while waiting or running:
            for slot, job in list(running.items()):
                if job.proc.poll() is None:
                    continue
                del running[slot]
                state, record = _job_result(job)
                if state == "interrupted":  # by us, or by a signal to it alone: start nothing more either way
                    interrupted.append(job.step.name)
                    if not stopping:
                        stopping.append(record["signum"])
                    log(f"interrupted {job.step.name}; its checkpoint is kept in {_show(job.step.out)}")
                    continue
                records.append(record)
                if state == "done":
                    done.add(job.step.name)
                    log(_progress_line(len(records), n, record))
                else:
                    failed[job.step.name] = record["error"]
                    log(f"[{len(records)}/{n}] failed {job.step.name}: {record['error']}")
            for step in list(waiting):
                blocked = [d for d in step.needs if d in failed]
                if blocked:  # it cannot run: say so once, and the same for what needs it
                    waiting.remove(step)
                    failed[step.name] = f"not run: it needs {blocked[0]}, which failed"
                    records.append({"name": step.name, "skipped": False, "error": failed[step.name]})
                    log(f"[{len(records)}/{n}] {step.name}: {failed[step.name]}")
                elif not stopping and all(d in done for d in step.needs):
                    free = [i for i in range(len(slots)) if i not in running]
                    if not free:
                        break
                    waiting.remove(step)
                    running[free[0]] = _start_job(sweep, step, free[0], slots[free[0]])
                    log(f"running {step.name} -> {_show(step.out)} (CPU {','.join(map(str, slots[free[0]]))})")
            if stopping and not running:
                break
            time.sleep(poll_s)
    except KeyboardInterrupt:  # the second Ctrl-C: the steps were told to abort; wait for them to end
        for job in running.values():
            job.proc.wait()
        raise
    finally:
        for s_, h in old.items():
            signal.signal(s_, h)
    if stopping or interrupted:
        raise _sweep_interrupted(stopping[0], len(done), n, interrupted)
    errors = [r for r in records if r.get("error")]
    if errors:
        raise _failed(errors, n)
    return records
