"""`gpdp sweep FILE`: a campaign (tasks x algorithms x profiles x training seeds) from one TOML file.

The file names a grid (docs/sweeps.md has every key). It expands into steps with stable output paths:

  behaviour  TASK/sac/                      the SAC behaviour agent, when the sweep trains it (`gpdp collect sac`)
  dataset    TASK/dataset.npz               the task's offline dataset, built once (`gpdp collect dataset`)
  run        TASK/runs/<name>-seed<N>/      one training run (`gpdp train gpdp|dql`); <name> is the algorithm,
                                            with `-<profile>` unless the profile is `recommended`, or the block's
                                            `name`; so the plain runs are the layout `gpdp reproduce` reads

Every step is skipped when its output is finished (a run: `agent.json` for the requested updates) and otherwise
resumes from its own checkpoint, so calling `gpdp sweep FILE` again continues where it stopped. The steps run
one after another here; `--jobs N` runs N at once here, each in its own process on its own share of the CPUs
(`gpdp sweep FILE --step NAME`, with single-threaded matmuls where a share is one core); or they run as Ray
tasks with `--ray auto|ADDRESS` (Ray schedules them, retries a task whose worker died, and the retry resumes
from the step's checkpoint; every worker must reach the output folders). Each step runs through the same entry
points as the commands, so a sweep trains exactly what the commands would. At the end, `gpdp reproduce
--evaluate-only` writes each task's table from its finished plain runs.

One job per module, each importing only the ones above it in this list:

  spec          the expanded sweep's dataclasses (the steps, tasks, report, the Sweep) and its vocabulary
  parse         reading and validating a sweep file: every problem is a GPDPError naming the key
  plan          each step's command, its finished-check, the checks before anything runs, and the rough
                estimates (SECONDS_PER_UNIT) that order the steps `--jobs` starts
  execute       one step run to the end in this process (and `--step NAME`), its progress line
  local         the executors on this machine: one step after another, or `--jobs N` processes at once
  ray_executor  the executor on Ray (`--ray auto|ADDRESS`)
  tables        the tables at the end: `gpdp reproduce --evaluate-only` on each task's plain runs
  command       `gpdp sweep` itself: the `--dry-run` listing and sweep_main

This package re-exports their public names: `from gpdp.sweep import ...` is the way in.
"""

from gpdp.sweep.command import describe, sweep_main
from gpdp.sweep.execute import execute, run_step
from gpdp.sweep.local import job_env, job_slots, run_local, run_parallel
from gpdp.sweep.parse import (
    BEHAVIOUR_KEYS,
    BEHAVIOUR_OWN_FIELDS,
    DATASET_KEYS,
    REPORT_KEYS,
    RUNS_KEYS,
    TASK_KEYS,
    TOP_KEYS,
    load_sweep,
    parse_sweep,
    run_stem,
)
from gpdp.sweep.plan import (
    SECONDS_PER_UNIT,
    SettingsDiffer,
    behaviour_command,
    chain_seconds,
    check_inputs,
    is_finished,
    priorities,
    remaining_seconds,
    start_order,
    step_argv,
)
from gpdp.sweep.ray_executor import WORKER_ENV_PREFIXES, RunInterrupted, ray_task_env, run_ray, worker_env
from gpdp.sweep.spec import (
    ALGORITHMS,
    DEFAULT_UPDATES_PER_DISPATCH,
    TABLE_STEP,
    BehaviourStep,
    DatasetStep,
    Report,
    Runner,
    RunStep,
    Step,
    Sweep,
    Task,
    agent_config_class,
)
from gpdp.sweep.tables import table_preset, table_step, write_tables, write_task_table

__all__ = [
    # spec
    "ALGORITHMS", "DEFAULT_UPDATES_PER_DISPATCH", "TABLE_STEP", "BehaviourStep", "DatasetStep", "Report", "Runner",
    "RunStep", "Step", "Sweep", "Task", "agent_config_class",
    # parse
    "BEHAVIOUR_KEYS", "BEHAVIOUR_OWN_FIELDS", "DATASET_KEYS", "REPORT_KEYS", "RUNS_KEYS", "TASK_KEYS", "TOP_KEYS",
    "load_sweep", "parse_sweep", "run_stem",
    # plan
    "SECONDS_PER_UNIT", "SettingsDiffer", "behaviour_command", "chain_seconds", "check_inputs", "is_finished",
    "priorities", "remaining_seconds", "start_order", "step_argv",
    # execute
    "execute", "run_step",
    # local
    "job_env", "job_slots", "run_local", "run_parallel",
    # ray_executor
    "WORKER_ENV_PREFIXES", "RunInterrupted", "ray_task_env", "run_ray", "worker_env",
    # tables
    "table_preset", "table_step", "write_tables", "write_task_table",
    # command
    "describe", "sweep_main",
]
