"""`gpdp sweep` itself: the `--dry-run` listing, and sweep_main, which parses the file, runs the steps with the
executor the options choose, then writes the tables."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from gpdp.errors import GPDPError
from gpdp.sweep.execute import run_step
from gpdp.sweep.local import job_slots, run_local, run_parallel
from gpdp.sweep.parse import load_sweep
from gpdp.sweep.plan import (
    SettingsDiffer,
    _show,
    behaviour_command,
    chain_seconds,
    check_behaviour_agents,
    check_inputs,
    is_finished,
    other_cpu_runs,
    priorities,
    remaining_seconds,
    start_order,
    step_argv,
)
from gpdp.sweep.ray_executor import run_ray
from gpdp.sweep.spec import TABLE_STEP, Runner, Sweep
from gpdp.sweep.tables import _quiet, table_preset, table_step, write_tables, write_task_table


def describe(sweep: Sweep) -> str:
    """The expanded sweep, one line per step (`--dry-run`)."""
    lines = [f"{sweep.source}: {len(sweep.tasks)} task(s), {len(sweep.steps)} step(s)"]
    states = []
    for step in sweep.steps:
        try:
            state = "finished" if is_finished(step) else "to run"
        except SettingsDiffer as exc:  # listed, not raised: --dry-run shows every such step
            state = f"made with other settings: {'; '.join(exc.differences)}"
        except GPDPError as exc:
            state = f"cannot run: {exc}"
        states.append(state)
        argv = step_argv(step)
        command = "gpdp " + " ".join(argv) if argv else behaviour_command(step)
        lines.append(f"{step.name} [{state}] -> {_show(step.out)}\n    {command.replace(f'{Path.cwd()}/', '')}")
    for task in sweep.tasks:
        if table_preset(sweep, task) is not None and sweep.report.tables:
            lines.append(f"{task.name}{TABLE_STEP} -> {_show(task.out / 'table.md')}")
    unfinished = [s for s, state in zip(sweep.steps, states, strict=True) if state == "to run"]
    if unfinished:
        own = {s.name: remaining_seconds(s) for s in unfinished}  # each loop.json read once
        chain, prio = chain_seconds(unfinished, own), priorities(unfinished)
        ranked = any(prio.values())
        lines.append(f"--jobs N starts the {len(unfinished)} unfinished step(s) longest remaining chain first"
                     f"{', a higher priority before a lower one' if ranked else ''} (rough single-core hours left, own "
                     f"work plus the longest chain after it; {sum(own.values()) / 3600:.1f} h in all):")
        lines += [f"    {s.name}: {own[s.name] / 3600:.1f} h, chain {chain[s.name] / 3600:.1f} h"
                  + (f", priority {prio[s.name]}" if ranked else "") for s in start_order(unfinished, chain)]
    lines += [f"warning: {line}" for line in other_cpu_runs(sweep)]
    return "\n".join(lines)


def sweep_main(path: str | Path, runner: Runner, ray_address: str | None = None, dry_run: bool = False,
               quiet: bool = False, jobs: int = 1, step: str | None = None) -> dict:
    """`gpdp sweep`: parse, run (here, `jobs` at once, or on Ray), then write the tables; `runner`:
    `gpdp.cli.run_command`. With `step`, run only that step and print its record as one JSON line."""
    sweep = load_sweep(path)
    if dry_run:
        print(describe(sweep))
        check_behaviour_agents(sweep)  # a plan whose first step could not start: an error here too
        return {"records": [], "tables": []}
    if ray_address is not None and jobs != 1:
        raise GPDPError("--jobs runs the steps on this machine; with --ray, Ray decides how many run at once")
    if step is not None:
        if ray_address is not None or jobs != 1:
            raise GPDPError("--step runs one step in this process: it takes neither --jobs nor --ray")
        task = table_step(sweep, step)
        if task is not None:
            table = write_task_table(sweep, task, log=_quiet if quiet else print)
            print(f"{table['task']}: wrote {table['table']} and {table['results']}")
            return {"records": [], "tables": [table]}
        record = run_step(sweep, step, runner)
        print(json.dumps(record))
        return {"records": [record], "tables": []}
    log = _quiet if quiet else print
    if ray_address is not None:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise GPDPError("gpdp sweep --ray needs the optional extra: pip install 'gpdp[ray]'") from None
    else:
        job_slots(jobs)  # a bad --jobs is an error before anything runs
    check_inputs(sweep)
    for line in other_cpu_runs(sweep):
        print(f"gpdp: warning: {line}", file=sys.stderr)
    if ray_address is not None:
        records = run_ray(sweep, ray_address, runner, log)
    elif jobs > 1:
        records = run_parallel(sweep, jobs, log)
    else:
        records = run_local(sweep, runner, log)
    trained = sum(not r["skipped"] for r in records)
    log(f"sweep: {trained} step(s) ran, {len(records) - trained} skipped (finished)")
    tables = write_tables(sweep, log) if sweep.report.tables else []
    for t in tables:
        print(f"{t['task']}: wrote {t['table']} and {t['results']}")
    return {"records": records, "tables": tables}
