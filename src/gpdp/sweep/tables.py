"""The campaign's tables: `gpdp reproduce --evaluate-only` on each task's plain runs, at the end of the sweep
or as a task's own step (`--step "TASK table"`)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
from pathlib import Path

from gpdp.errors import GPDPError
from gpdp.sweep.plan import is_finished
from gpdp.sweep.spec import ALGORITHMS, TABLE_STEP, RunStep, Sweep, Task


def table_preset(sweep: Sweep, task: Task):
    """The reproduce preset describing a task's plain runs (gpdp-seedN, dql-seedN): a named preset when the
    sweep is one at its scale (so the table is the one `gpdp reproduce --preset P --evaluate-only` writes), or
    `sweep`; None when the task has no plain runs."""
    from gpdp.reproduce import PRESETS, Preset

    plain = [s for s in sweep.steps if isinstance(s, RunStep) and s.task == task.name
             and s.out.name == f"{s.algorithm}-seed{s.seed}"]
    if not plain:
        return None
    steps = {a: max((s.steps for s in plain if s.algorithm == a), default=0) for a in ALGORITHMS}
    gpdp_options = next((dict(s.options) for s in plain if s.algorithm == "gpdp"), {})
    scale = dict(dataset_size=task.dataset_size, gpdp_steps=steps["gpdp"], dql_steps=steps["dql"],
                 seeds=tuple(sorted({s.seed for s in plain})), episodes=sweep.report.episodes,
                 gp_points=int(gpdp_options.get("gp_points", 1000)),
                 hidden=tuple(gpdp_options.get("hidden", (256, 256, 256))))
    for preset in PRESETS.values():  # every field of the scale equals the preset's
        if not preset.shipped and dataclasses.replace(preset, **scale) == dataclasses.replace(preset,
                                                                                               seeds=scale["seeds"]):
            return dataclasses.replace(preset, seeds=scale["seeds"])
    return Preset(name="sweep", description=f"`gpdp sweep {sweep.source.name}`", **scale)


def table_step(sweep: Sweep, name: str) -> Task | None:
    """The task whose table `name` ("TASK table", as --dry-run lists it) is, or None if it names no table."""
    if not name.endswith(TABLE_STEP):
        return None
    task = next((t for t in sweep.tasks if t.name == name.removesuffix(TABLE_STEP)), None)
    if task is None or table_preset(sweep, task) is None or not sweep.report.tables:
        return None
    return task


def write_task_table(sweep: Sweep, task: Task, log=print) -> dict:
    """One task's table before the whole sweep has finished: its behaviour agent, dataset and runs must have."""
    missing = [s.name for s in sweep.steps if s.task == task.name and not is_finished(s)]
    if missing:
        raise GPDPError(f"{task.name}{TABLE_STEP} needs {', '.join(missing)}, which has not finished: run "
                        f"{'that step' if len(missing) == 1 else 'those steps'} first")
    return write_tables(sweep, log, tasks=(task,))[0]


def write_tables(sweep: Sweep, log=print, progress: bool | None = False,
                 tasks: tuple[Task, ...] | None = None) -> list[dict]:
    from gpdp.reproduce import reproduce

    results = []
    for task in sweep.tasks if tasks is None else tasks:
        preset = table_preset(sweep, task)
        if preset is None:
            log(f"{task.name}: no runs with the plain names (gpdp-seedN, dql-seedN): no table")
            continue
        log(f"{task.name}: evaluating the finished runs for the table ({preset.episodes} episodes per condition)")
        behaviour = None if task.behaviour == task.env_id else task.behaviour
        if behaviour is not None and Path(behaviour).is_relative_to(Path.cwd()):
            # the table's plan.json is committed: it names the agent as the sweep file does, not by this machine's path
            behaviour = str(Path(behaviour).relative_to(Path.cwd()))
        with contextlib.redirect_stdout(io.StringIO()) if log is _quiet else contextlib.nullcontext():
            res = reproduce(preset, task.out, env_id=task.env_id, behaviour=behaviour, progress=progress, log=log,
                            evaluate_only=True, curves=sweep.report.curves, replan=True)
        results.append({"task": task.name, **res})
    return results


def _quiet(*args, **kwargs) -> None:
    pass
