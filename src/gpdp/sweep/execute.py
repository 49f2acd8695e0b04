"""Running one step to the end in this process (what every executor does with each step, and what
`gpdp sweep FILE --step NAME` does with one), and the lines and errors the executors share."""

from __future__ import annotations

import contextlib
import io
import json
import os
import socket
import time

from gpdp.errors import GPDPError
from gpdp.interrupt import Interrupted
from gpdp.sweep.plan import _behaviour_config, is_finished, step_argv
from gpdp.sweep.spec import TABLE_STEP, BehaviourStep, Runner, RunStep, Step, Sweep, _sac


def _sweep_interrupted(signum: int, done: int, n: int, names: list[str]) -> Interrupted:
    """The error a sweep stopped by a signal ends with: the steps stopped, and how to go on."""
    stopped = f" ({', '.join(names)} stopped at a checkpoint)" if names else ""
    return Interrupted("the sweep", done, n, "each step's folder", signum,
                       resume=f"run the same `gpdp sweep` again to resume{stopped}")


def execute(step: Step, runner: Runner) -> dict:
    """Run one step to the end in this process (resuming its checkpoint); returns a summary record. `runner` runs
    a `gpdp` command line in this process and returns its exit status (`gpdp.cli.run_command`; passed in by the
    command line, so this module does not import the layer that imports it)."""
    t0 = time.perf_counter()
    if is_finished(step):
        return {"name": step.name, "skipped": True, "seconds": 0.0}
    step.out.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(step, RunStep):
        step.out.mkdir(exist_ok=True)
        # who is training it now: a host and process id to look at (or to stop) while it runs
        (step.out / "worker.json").write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                                                          "started": time.time()}))
    output = io.StringIO()
    with contextlib.redirect_stdout(output):  # the commands' JSON summaries: kept in the record, not printed
        if isinstance(step, BehaviourStep):
            done = _train_behaviour(step)  # a signal raises gpdp.Interrupted after the checkpoint
        else:
            done = runner(step_argv(step)) == 0
    if not done:
        raise GPDPError(f"{step.name} stopped before it finished; its checkpoint is kept in {step.out}")
    record = {"name": step.name, "skipped": False, "seconds": round(time.perf_counter() - t0, 1),
              "host": socket.gethostname(), "output": output.getvalue()[-2000:]}
    if isinstance(step, RunStep):
        from gpdp.checkpoint import load_params, params_hash

        params, header = load_params(step.out, "agent")
        record |= {"params_hash": params_hash(params), "matmul_precision": header["config"].get("matmul_precision")}
    return record


def _train_behaviour(step: BehaviourStep) -> bool:
    """`gpdp collect sac --resume` with the step's settings (and the SACConfig fields the command has no option
    for); True when it has trained all its steps."""
    res = _sac().train_sac(_behaviour_config(step), step.out, resume=True, progress=False, profile=step.profile)
    return bool(res["done"])


def _progress_line(i: int, n: int, record: dict) -> str:
    if record["skipped"]:
        return f"[{i}/{n}] skipped {record['name']} (finished)"
    where = f" on {record['host']}" if record.get("host") else ""
    extra = f", params-hash {record['params_hash'][:16]}" if record.get("params_hash") else ""
    return f"[{i}/{n}] finished {record['name']} in {record['seconds']:.1f} s{where}{extra}"


def _failed(failures: list[dict], n: int) -> GPDPError:
    """The error a sweep ends with when some of its n steps failed (each record has 'name' and 'error')."""
    return GPDPError(f"{len(failures)} of {n} sweep steps failed, the first: {failures[0]['name']}: "
                     f"{failures[0]['error']} (the finished ones are kept: run the sweep again to retry)")


def run_step(sweep: Sweep, name: str, runner: Runner) -> dict:
    """`gpdp sweep FILE --step NAME`: that one step, in this process, once the steps it needs have finished."""
    steps = {s.name: s for s in sweep.steps}
    if name not in steps:
        raise GPDPError(f"{sweep.source.name} has no step {name!r} (its steps: {', '.join(steps)}; and a task's "
                        f"table, 'TASK{TABLE_STEP}')")
    step = steps[name]
    missing = [d for d in step.needs if not is_finished(steps[d])]
    if missing:
        raise GPDPError(f"{name} needs {', '.join(missing)}, which has not finished: run that step first")
    return execute(step, runner)  # a signal: gpdp.Interrupted after the step's checkpoint (exit 130 / 143)
