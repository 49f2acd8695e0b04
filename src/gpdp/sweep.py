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
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gpdp.errors import GPDPError
from gpdp.interrupt import GracefulStop, Interrupted, signal_name

Runner = Callable[[list[str]], int]  # runs one `gpdp` command line in this process, returns its exit status

ALGORITHMS = ("gpdp", "dql")
DEFAULT_UPDATES_PER_DISPATCH = {"gpdp": 500, "dql": 100}  # those of `gpdp reproduce` and the campaigns
# environment variables that change how a step computes: a Ray worker gets the driver's values
WORKER_ENV_PREFIXES = ("XLA_", "JAX_", "GPDP_", "TF_CPP_MIN_LOG_LEVEL", "MUJOCO_GL", "OMP_NUM_THREADS")


def _sac():
    """The SAC module; the one place this file reaches into it (it trains the behaviour agents)."""
    from gpdp.agents import sac

    return sac


# ---------------------------------------------------------------------------------------------------
# The expanded sweep


@dataclass(frozen=True)
class BehaviourStep:
    """Train a task's SAC behaviour agent, as `gpdp collect sac` does."""

    name: str
    """Label in progress lines and Ray task names."""
    task: str
    """The sweep's name of the task (its Gymnasium id unless the file gives the task an `env`)."""
    env: str
    """Gymnasium environment id."""
    out: Path
    """Checkpoint folder (TASK/sac)."""
    steps: int
    """Environment steps."""
    seed: int
    """Training seed."""
    profile: str | None
    """Profile of the behaviour settings (alpha, warmup_steps, reset_seeds); None: recommended."""
    alpha: float | str | None
    """Entropy weight, 'auto', or None for the profile's."""
    reset_seeds: str | None
    """How training episodes reset (protocol|authors), or None for the profile's."""
    warmup_steps: int | None
    """Uniform-random steps before updates, or None for the profile's."""
    eval_every: int
    """Periodic evaluation every N steps."""
    eval_episodes: int
    """Episodes per periodic evaluation."""
    checkpoint_every: int
    """Checkpoint at the first episode end after every N steps."""
    config: tuple[tuple[str, Any], ...]
    """Other SACConfig fields (hidden, batch_size, ...)."""
    num_cpus: float
    """CPUs the step asks Ray for."""
    num_gpus: float
    """GPUs the step asks Ray for."""
    needs: tuple[str, ...] = ()
    """Names of the steps that must finish first."""


@dataclass(frozen=True)
class DatasetStep:
    """Roll out a task's medium-expert dataset, as `gpdp collect dataset` does."""

    name: str
    """Label in progress lines and Ray task names."""
    task: str
    """The sweep's name of the task."""
    env: str
    """Gymnasium environment id."""
    out: Path
    """The dataset file (TASK/dataset.npz)."""
    policy: str
    """Behaviour agent: a SAC checkpoint folder, or the env id for the shipped agent."""
    size: int
    """Transitions in total."""
    seed: int
    """Dataset seed."""
    reset_seeds: str
    """How episodes reset: protocol or authors."""
    num_envs: int
    """Parallel environments per half."""
    num_cpus: float
    """CPUs the step asks Ray for."""
    num_gpus: float
    """GPUs the step asks Ray for."""
    needs: tuple[str, ...] = ()
    """Names of the steps that must finish first (the behaviour agent when the sweep trains it)."""


@dataclass(frozen=True)
class RunStep:
    """One training run, as `gpdp train ALGORITHM --resume` does."""

    name: str
    """Label in progress lines and Ray task names."""
    task: str
    """The sweep's name of the task."""
    algorithm: str
    """gpdp or dql."""
    profile: str
    """Profile the run is trained with."""
    seed: int
    """Training seed."""
    steps: int
    """Gradient updates."""
    out: Path
    """Run folder (TASK/runs/<name>-seed<N>)."""
    dataset: Path
    """The task's dataset file."""
    updates_per_dispatch: int
    """Updates per jitted call."""
    checkpoint_every: int
    """Checkpoint every N updates (what a retried or resumed run continues from)."""
    log_every: int
    """progress.csv row every N updates."""
    snapshot_every: int | None
    """Keep the acting parameters every N updates (learning curves), or None."""
    options: tuple[tuple[str, Any], ...]
    """Agent settings given beside the profile (`gpdp train` options), as (field, value)."""
    num_cpus: float
    """CPUs the run asks Ray for."""
    num_gpus: float
    """GPUs the run asks Ray for."""
    needs: tuple[str, ...] = ()
    """Names of the steps that must finish first (the task's dataset)."""
    config: tuple[tuple[str, Any], ...] = ()
    """The agent's whole resolved config (profile, then options), as (field, JSON value): what a finished run
    on disk must have been trained with."""


Step = BehaviourStep | DatasetStep | RunStep


@dataclass(frozen=True)
class Task:
    """One task of the sweep and where its outputs go."""

    name: str
    """The task's name in the file: its Gymnasium id, or any label with `[task.NAME] env = "ID"` (several
    tasks of one environment, e.g. one per behaviour agent)."""
    env_id: str
    """Gymnasium environment id."""
    out: Path
    """The task's folder: sac/, dataset.npz, runs/, and the table."""
    behaviour: str
    """The behaviour agent the dataset is rolled out with: a SAC checkpoint folder or the env id (shipped)."""
    dataset_size: int
    """Transitions of the dataset (the table's scale line)."""


@dataclass(frozen=True)
class Report:
    """The tables written at the end (`gpdp reproduce --evaluate-only` per task)."""

    tables: bool = True
    """Write them at all."""
    episodes: int = 10
    """Evaluation episodes per condition."""
    curves: bool = True
    """Also evaluate the runs' snapshots for the learning curves."""


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep file: its tasks and the steps, in an order that respects every `needs`."""

    source: Path
    """The sweep file."""
    tasks: tuple[Task, ...]
    """The tasks, in the file's order."""
    steps: tuple[Step, ...]
    """Behaviour agents, datasets, then runs."""
    report: Report
    """The tables at the end."""
    retries: int
    """How often Ray retries a step whose worker died (or that was stopped by SIGTERM)."""


# ---------------------------------------------------------------------------------------------------
# Parsing and validation: every problem is a GPDPError naming the key


TOP_KEYS = ("out", "tasks", "retries", "behaviour", "dataset", "task", "runs", "report")
BEHAVIOUR_KEYS = ("agent", "steps", "seed", "profile", "alpha", "reset_seeds", "warmup_steps", "eval_every",
                  "eval_episodes", "checkpoint_every", "config", "num_cpus", "num_gpus")
DATASET_KEYS = ("size", "seed", "reset_seeds", "num_envs", "num_cpus", "num_gpus")
TASK_KEYS = ("out", "env", "behaviour", "dataset")
RUNS_KEYS = ("algorithms", "seeds", "profiles", "steps", "tasks", "name", "options", "updates_per_dispatch",
             "checkpoint_every", "log_every", "snapshot_every", "num_cpus", "num_gpus")
REPORT_KEYS = ("tables", "episodes", "curves")
BEHAVIOUR_OWN_FIELDS = ("env_id", "total_steps", "seed", "alpha", "reset_seeds", "warmup_steps", "eval_every",
                        "eval_episodes", "checkpoint_every")


class _Where:
    """Names the place of a value in the file for error messages: `sweep.toml: [runs][1] steps`."""

    def __init__(self, file: str, table: str = ""):
        self.file, self.table = file, table

    def at(self, table: str) -> _Where:
        return _Where(self.file, self.table + table)

    def error(self, key: str, message: str) -> GPDPError:
        place = f"{self.table} {key}".strip() if key else self.table
        return GPDPError(f"{self.file}: {place}: {message}")


def _check_keys(table: Any, known: tuple[str, ...], where: _Where) -> dict:
    if not isinstance(table, dict):
        raise where.error("", f"expected a table, got {table!r}")
    unknown = [k for k in table if k not in known]
    if unknown:
        raise where.error(unknown[0], f"unknown key (known: {', '.join(known)})")
    return table


def _int(value: Any, key: str, where: _Where, minimum: int = 1) -> int:
    if isinstance(value, float) and value.is_integer():  # 1e6 in TOML is a float
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise where.error(key, f"expected an integer >= {minimum}, got {value!r}")
    return value


def _number(value: Any, key: str, where: _Where) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
        raise where.error(key, f"expected a number >= 0, got {value!r}")
    return float(value)


def _str(value: Any, key: str, where: _Where, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str) or not value:
        raise where.error(key, f"expected a string, got {value!r}")
    if choices is not None and value not in choices:
        raise where.error(key, f"unknown value {value!r}; choose one of {', '.join(choices)}")
    return value


def _list(value: Any, key: str, where: _Where, item) -> tuple:
    if not isinstance(value, list) or not value:
        raise where.error(key, f"expected a non-empty list, got {value!r}")
    items = tuple(item(v, key, where) for v in value)
    if len(set(items)) != len(items):
        raise where.error(key, f"lists {items} twice")
    return items


def _per_algorithm(value: Any, key: str, where: _Where, algorithms: tuple[str, ...], check) -> dict[str, Any]:
    """`KEY = V` (every algorithm of the block) or `KEY = {gpdp = V, dql = W}`."""
    if not isinstance(value, dict):
        return {a: check(value, key, where) for a in algorithms}
    missing = [a for a in algorithms if a not in value]
    extra = [a for a in value if a not in algorithms]
    if missing or extra:
        raise where.error(key, f"expected a value for each of {', '.join(algorithms)}"
                          + (f" (missing {', '.join(missing)})" if missing else f" ({extra[0]!r} is not one)"))
    return {a: check(value[a], f"{key}.{a}", where) for a in algorithms}


def _task_id(value: Any, key: str, where: _Where) -> str:
    import gymnasium

    task = _str(value, key, where)
    if task not in gymnasium.registry:
        raise where.error(key, f"unknown task {task!r} (not a registered Gymnasium environment id)")
    return task


def _profile(value: Any, key: str, where: _Where) -> str:
    from gpdp.profiles import PROFILES

    return _str(value, key, where, tuple(PROFILES))


def _algorithm(value: Any, key: str, where: _Where) -> str:
    return _str(value, key, where, ALGORITHMS)


def _seed(value: Any, key: str, where: _Where) -> int:
    return _int(value, key, where, minimum=0)


def _option_value(value: Any, key: str, where: _Where) -> str:
    """A `gpdp train` option's value as its command line takes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple) and value and all(isinstance(v, int) and not isinstance(v, bool)
                                                         for v in value):
        return ",".join(map(str, value))
    if isinstance(value, int | float | str):
        return str(value)
    raise where.error(key, f"expected a number, string, boolean or list of integers, got {value!r}")


def agent_config_class(algorithm: str):
    if algorithm == "gpdp":
        from gpdp.agents.gpdp import GPDPConfig

        return GPDPConfig
    from gpdp.agents.diffusion_ql import DQLConfig

    return DQLConfig


def _options(value: Any, where: _Where, algorithms: tuple[str, ...]) -> tuple[tuple[str, Any], ...]:
    """Agent settings beside the profile: each must be a field of one of the block's algorithms, of its type."""
    import typing

    where = where.at("[options]")
    if not isinstance(value, dict):
        raise where.error("", f"expected a table of agent settings, got {value!r}")
    classes = [agent_config_class(a) for a in algorithms]
    fields = {f.name: typing.get_type_hints(c)[f.name] for c in classes for f in dataclasses.fields(c)}
    typed = []
    for key, v in value.items():
        if key not in fields:
            raise where.error(key, f"not a setting of {' or '.join(algorithms)} (the fields of GPDPConfig / "
                              "DQLConfig, as `gpdp train ALGORITHM --help` lists them with - for _)")
        _option_value(v, key, where)
        typed.append((key, _typed_option(v, fields[key], key, where)))
    return tuple(typed)


def _typed_option(value: Any, hint, key: str, where: _Where) -> Any:
    """An option's TOML value as its config field holds it; a value of another type is an error naming the key."""
    import typing

    ok = {bool: lambda v: isinstance(v, bool),
          int: lambda v: isinstance(v, int) and not isinstance(v, bool),
          float: lambda v: isinstance(v, int | float) and not isinstance(v, bool),
          str: lambda v: isinstance(v, str)}
    if typing.get_origin(hint) is tuple:
        if isinstance(value, list) and value and all(ok[int](x) for x in value):
            return tuple(value)
        raise where.error(key, f"expected a list of integers, got {value!r}")
    check = ok.get(hint)
    if check is not None and not check(value):
        raise where.error(key, f"expected {getattr(hint, '__name__', hint)}, got {value!r}")
    return float(value) if hint is float else value


def _resolved_config(algorithm: str, profile: str, options: tuple[tuple[str, Any], ...],
                     where: _Where) -> tuple[tuple[str, Any], ...]:
    """The run's whole config (profile, then options) as JSON values; a value its config refuses (a range) is
    an error now, not after the dataset has been built."""
    from gpdp.profiles import config_for

    try:
        cfg = config_for(agent_config_class(algorithm), profile, dict(options))
    except (GPDPError, ValueError, TypeError) as exc:
        raise where.at("[options]").error("", f"{algorithm}: {exc}") from None
    return tuple(json.loads(json.dumps(dataclasses.asdict(cfg))).items())


def _merged(defaults: dict, override: Any, where: _Where, known: tuple[str, ...]) -> dict:
    return {**defaults, **_check_keys(override, known, where)}


def _merged_behaviour(defaults: dict, override: Any, where: _Where) -> dict:
    """A task's behaviour table over the top-level one. A task that names another agent than the top level's
    replaces the top-level table (its training settings do not apply to an agent it does not train)."""
    own = _check_keys(override, BEHAVIOUR_KEYS, where)
    if "agent" in own and own["agent"] != defaults.get("agent", "shipped"):
        return dict(own)
    return {**defaults, **own}


def _behaviour(spec: dict, task: str, env: str, out: Path, where: _Where) -> BehaviourStep | str:
    """A BehaviourStep when the sweep trains the agent, else the agent's folder (or the env id: shipped)."""
    from gpdp.policies import shipped_agent_dir

    agent = _str(spec.get("agent", "shipped"), "agent", where)
    if agent == env:  # the env id names the shipped agent, as every command takes it
        agent = "shipped"
    if agent != "train":
        extra = [k for k in spec if k not in ("agent", "num_cpus", "num_gpus")]
        if extra:
            raise where.error(extra[0], f"only applies with agent = 'train' (agent is {agent!r})")
        if agent == "shipped":
            if shipped_agent_dir(env) is None:
                raise where.error("agent", f"no SAC agent is shipped for {env}; use agent = 'train' or the path "
                                  "of a SAC checkpoint folder")
            return env
        return str(Path(agent).absolute())
    sac = _sac()
    own = {f.name for f in dataclasses.fields(sac.SACConfig)} - set(BEHAVIOUR_OWN_FIELDS)
    config = spec.get("config", {})
    if not isinstance(config, dict):
        raise where.error("config", f"expected a table of SACConfig fields, got {config!r}")
    for key in config:
        if key not in own:
            raise where.at("[config]").error(key, f"not a SACConfig setting (known: {', '.join(sorted(own))})")
    config = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
    alpha = spec.get("alpha")
    if alpha is not None and alpha != "auto":
        _number(alpha, "alpha", where)
    reset = spec.get("reset_seeds")
    return BehaviourStep(
        name=f"{task} behaviour", task=task, env=env, out=out / "sac",
        steps=_int(spec.get("steps", 1_000_000), "steps", where),
        seed=_seed(spec.get("seed", 0), "seed", where),
        profile=None if spec.get("profile") is None else _profile(spec["profile"], "profile", where),
        alpha=alpha, reset_seeds=None if reset is None else _str(reset, "reset_seeds", where, sac.RESET_SEEDS),
        warmup_steps=None if spec.get("warmup_steps") is None else _int(spec["warmup_steps"], "warmup_steps",
                                                                         where, 0),
        eval_every=_int(spec.get("eval_every", 20_000), "eval_every", where),
        eval_episodes=_int(spec.get("eval_episodes", 5), "eval_episodes", where),
        checkpoint_every=_int(spec.get("checkpoint_every", 50_000), "checkpoint_every", where),
        config=tuple(config.items()), num_cpus=_number(spec.get("num_cpus", 1), "num_cpus", where),
        num_gpus=_number(spec.get("num_gpus", 0), "num_gpus", where))


def _dataset(spec: dict, task: str, env: str, out: Path, policy: str, needs: tuple[str, ...],
             where: _Where) -> DatasetStep:
    reset = _str(spec.get("reset_seeds", "protocol"), "reset_seeds", where, _sac().RESET_SEEDS)
    return DatasetStep(name=f"{task} dataset", task=task, env=env, out=out / "dataset.npz", policy=policy,
                       size=_int(spec.get("size", 1_000_000), "size", where),
                       seed=_seed(spec.get("seed", 0), "seed", where), reset_seeds=reset,
                       num_envs=_int(spec.get("num_envs", 16), "num_envs", where),
                       num_cpus=_number(spec.get("num_cpus", 1), "num_cpus", where),
                       num_gpus=_number(spec.get("num_gpus", 0), "num_gpus", where), needs=needs)


def run_stem(algorithm: str, profile: str, name: str | None) -> str:
    """The run folder's name before `-seed<N>`: the recommended profile keeps the plain `gpdp` / `dql`."""
    if name:
        return name
    return algorithm if profile == "recommended" else f"{algorithm}-{profile}"


def _runs(block: Any, index: int, tasks: dict[str, Task], where: _Where) -> list[RunStep]:
    where = where.at(f"[runs][{index}]")
    block = _check_keys(block, RUNS_KEYS, where)
    for key in ("algorithms", "seeds", "steps"):
        if key not in block:
            raise where.error(key, "missing (every [[runs]] block names algorithms, seeds and steps)")
    algorithms = _list(block["algorithms"], "algorithms", where, _algorithm)
    seeds = _list(block["seeds"], "seeds", where, _seed)
    profiles = _list(block.get("profiles", ["recommended"]), "profiles", where, _profile)
    names = _list(block.get("tasks", list(tasks)), "tasks", where, _str)
    for t in names:
        if t not in tasks:
            raise where.error("tasks", f"{t!r} is not one of the sweep's tasks ({', '.join(tasks)})")
    name = block.get("name")
    if name is not None:
        name = _str(name, "name", where)
        if "/" in name or len(algorithms) * len(profiles) > 1:
            raise where.error("name", "names the runs of one algorithm and one profile (a folder name, no /)")
    steps = _per_algorithm(block["steps"], "steps", where, algorithms, _int)
    upd = _per_algorithm(block.get("updates_per_dispatch", {a: DEFAULT_UPDATES_PER_DISPATCH[a] for a in algorithms}),
                         "updates_per_dispatch", where, algorithms, _int)
    ckpt = _per_algorithm(block.get("checkpoint_every", 50_000), "checkpoint_every", where, algorithms, _int)
    log_every = _per_algorithm(block.get("log_every", 5_000), "log_every", where, algorithms, _int)
    snap = block.get("snapshot_every")
    snap = {a: None for a in algorithms} if snap is None else _per_algorithm(snap, "snapshot_every", where,
                                                                            algorithms, _int)
    options = _options(block.get("options", {}), where, algorithms)
    cpus = _number(block.get("num_cpus", 1), "num_cpus", where)
    gpus = _number(block.get("num_gpus", 0), "num_gpus", where)
    for algo in algorithms:
        dispatch = min(upd[algo], steps[algo])
        for key, value in (("steps", steps[algo]), ("checkpoint_every", ckpt[algo]), ("log_every", log_every[algo]),
                           ("snapshot_every", snap[algo])):
            if value is not None and value % dispatch:
                raise where.error(key, f"{algo}: {value} is not a multiple of updates_per_dispatch = {dispatch} (a "
                                  "run checkpoints, logs and stops only between dispatches)")
    runs = []
    for t in names:
        task = tasks[t]
        for algo in algorithms:
            own = {f.name for f in dataclasses.fields(agent_config_class(algo))}
            mine = tuple((k, v) for k, v in options if k in own)
            for profile in profiles:
                resolved = _resolved_config(algo, profile, mine, where)
                for seed in seeds:
                    out = task.out / "runs" / f"{run_stem(algo, profile, name)}-seed{seed}"
                    runs.append(RunStep(
                        name=f"{t} {out.name}", task=t, algorithm=algo, profile=profile, seed=seed, steps=steps[algo],
                        out=out, dataset=task.out / "dataset.npz",
                        updates_per_dispatch=min(upd[algo], steps[algo]),
                        checkpoint_every=ckpt[algo], log_every=log_every[algo], snapshot_every=snap[algo],
                        options=mine, num_cpus=cpus, num_gpus=gpus, needs=(f"{t} dataset",), config=resolved))
    return runs


def _check_failure(env: str, where: _Where) -> None:
    """Every table evaluates the shifted condition: a task without a default failing limb cannot be tabled."""
    from gpdp.envs import default_failed_joints

    try:
        default_failed_joints(env)
    except GPDPError as exc:
        raise where.error("env", f"{env} has no default failure for the shifted condition ({exc}); sweep tables "
                          "need one (gpdp.envs.DEFAULT_FAILED_JOINTS)") from None


def parse_sweep(text: str, source: Path) -> Sweep:
    """The Sweep a TOML text describes; relative paths are relative to the current directory."""
    where = _Where(source.name)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GPDPError(f"{source.name}: not valid TOML: {exc}") from None
    _check_keys(raw, TOP_KEYS, where)
    if "tasks" not in raw:
        raise where.error("tasks", "missing (the list of Gymnasium environment ids)")
    if not raw.get("runs"):
        raise where.error("runs", "missing: at least one [[runs]] block (algorithms, seeds, steps)")
    task_ids = _list(raw["tasks"], "tasks", where, _str)
    per_task = _check_keys(raw.get("task", {}), task_ids, where.at("[task]"))
    behaviour_defaults = _check_keys(raw.get("behaviour", {}), BEHAVIOUR_KEYS, where.at("[behaviour]"))
    dataset_defaults = _check_keys(raw.get("dataset", {}), DATASET_KEYS, where.at("[dataset]"))
    root = raw.get("out")
    tasks: dict[str, Task] = {}
    shared: list[Step] = []
    datasets: list[Step] = []
    for t in task_ids:
        w = where.at(f"[task.{t}]")
        own = _check_keys(per_task.get(t, {}), TASK_KEYS, w)
        if "env" in own:
            env = _task_id(own["env"], "env", w)
        else:
            import gymnasium

            if t not in gymnasium.registry:
                raise where.error("tasks", f"{t!r} is not a registered Gymnasium environment id; name its "
                                  f"environment with [task.{t}] env = \"ID\"")
            env = t
        _check_failure(env, w)
        if "out" in own:
            out = Path(_str(own["out"], "out", w))
        elif root is not None:
            out = Path(_str(root, "out", where)) / t.lower()
        else:
            raise where.error("out", f"missing (the sweep's output folder), and [task.{t}] names no out")
        out = out.absolute()  # a Ray worker's current directory is not ours
        bw = w.at("[behaviour]") if "behaviour" in own else where.at("[behaviour]")
        behaviour = _behaviour(_merged_behaviour(behaviour_defaults, own.get("behaviour", {}), bw), t, env, out, bw)
        needs: tuple[str, ...] = ()
        if isinstance(behaviour, BehaviourStep):
            shared.append(behaviour)
            needs, behaviour = (behaviour.name,), str(behaviour.out)
        dw = w.at("[dataset]") if "dataset" in own else where.at("[dataset]")
        ds = _dataset(_merged(dataset_defaults, own.get("dataset", {}), dw, DATASET_KEYS), t, env, out, behaviour,
                      needs, dw)
        datasets.append(ds)
        tasks[t] = Task(name=t, env_id=env, out=out, behaviour=behaviour, dataset_size=ds.size)
    outs: dict[Path, str] = {}
    for t in tasks.values():
        if t.out in outs:
            raise where.error("task", f"{t.name} and {outs[t.out]} write to the same folder {t.out}: give one an out")
        outs[t.out] = t.name
    blocks = raw["runs"]
    if not isinstance(blocks, list):
        raise where.error("runs", "expected [[runs]] blocks (an array of tables)")
    runs = [r for i, block in enumerate(blocks) for r in _runs(block, i, tasks, where)]
    seen: dict[Path, str] = {}
    for r in runs:
        if r.out in seen:
            raise where.error("runs", f"two blocks train into {r.out} ({r.name}): give one of them a name")
        seen[r.out] = r.name
    rw = where.at("[report]")
    report = _check_keys(raw.get("report", {}), REPORT_KEYS, rw)
    for key in ("tables", "curves"):
        if not isinstance(report.get(key, True), bool):
            raise rw.error(key, f"expected true or false, got {report[key]!r}")
    return Sweep(source=source, tasks=tuple(tasks.values()), steps=(*shared, *datasets, *runs),
                 report=Report(tables=report.get("tables", True), curves=report.get("curves", True),
                               episodes=_int(report.get("episodes", 10), "episodes", rw)),
                 retries=_int(raw.get("retries", 3), "retries", where, minimum=0))


def load_sweep(path: str | Path) -> Sweep:
    path = Path(path)
    if not path.is_file():
        raise GPDPError(f"sweep file not found: {path}")
    return parse_sweep(path.read_text(), path)


# ---------------------------------------------------------------------------------------------------
# What each step is, whether it has finished, and running it in this process


def behaviour_command(step: BehaviourStep) -> str:
    """The `gpdp collect sac` command a behaviour step amounts to (SACConfig fields it has no option for
    are named after it)."""
    argv = ["gpdp", "collect", "sac", "--env", step.env, "--steps", str(step.steps), "--seed", str(step.seed),
            "--out", str(step.out)]
    for option, value in (("--profile", step.profile), ("--alpha", step.alpha), ("--reset-seeds", step.reset_seeds),
                          ("--warmup-steps", step.warmup_steps)):
        if value is not None:
            argv += [option, str(value)]
    argv += ["--eval-every", str(step.eval_every), "--eval-episodes", str(step.eval_episodes),
             "--checkpoint-every", str(step.checkpoint_every), "--quiet", "--resume"]
    extra = ", ".join(f"{k}={v}" for k, v in step.config)
    return " ".join(argv) + (f" (and SACConfig {extra})" if extra else "")


def step_argv(step: Step) -> list[str] | None:
    """The `gpdp` command line a step runs (None for a behaviour agent: it is trained through train_sac)."""
    if isinstance(step, DatasetStep):
        return ["collect", "dataset", "--policy", step.policy, "--env", step.env, "--size", str(step.size),
                "--seed", str(step.seed), "--reset-seeds", step.reset_seeds, "--num-envs", str(step.num_envs),
                "--out", str(step.out), "--quiet"]
    if isinstance(step, RunStep):
        argv = ["train", step.algorithm, "--dataset", str(step.dataset), "--out", str(step.out),
                "--seed", str(step.seed), "--steps", str(step.steps),
                "--updates-per-dispatch", str(step.updates_per_dispatch),
                "--checkpoint-every", str(step.checkpoint_every), "--log-every", str(step.log_every),
                "--profile", step.profile, "--quiet", "--resume"]
        if step.snapshot_every:
            argv += ["--snapshot-every", str(step.snapshot_every)]
        for key, value in step.options:
            argv += ["--" + key.replace("_", "-"), _option_value(value, key, _Where(""))]
        return argv
    return None


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def is_finished(step: Step) -> bool:
    """Its output is complete and was made with the step's settings: nothing of it is left to compute. Output
    made with other settings (the file changed after it ran) is a GPDPError naming each difference, never
    "finished": the sweep would otherwise table a run it does not describe."""
    if isinstance(step, DatasetStep):
        if not step.out.is_file():
            return False
        _check_same(step, _dataset_differences(step))
        return True
    if isinstance(step, BehaviourStep):
        saved = _read_json(step.out / "config.json")
        if saved is None:
            return False
        _check_same(step, _differences(saved, _behaviour_wanted(step), _behaviour_defaults()))
        loop = _read_json(step.out / "loop.json")
        if loop is not None and loop.get("step", 0) > step.steps:
            raise GPDPError(f"{step.out} was trained for {loop['step']} environment steps, more than the sweep's "
                            f"{step.steps}")
        return loop is not None and loop.get("step", 0) >= step.steps and (step.out / "policy.json").exists()
    header = _read_json(step.out / "agent.json")
    saved = header["config"] | {"seed": header.get("seed")} if header is not None else _read_json(
        step.out / "config.json")
    if saved is None:
        return False
    wanted = dict(step.config) | {"seed": step.seed}
    if wanted.get("matmul_precision") == "auto":  # resolved per machine when the run started: any value is it
        wanted.pop("matmul_precision")
    _check_same(step, _differences(saved, wanted, _agent_defaults(step.algorithm)))
    if header is None:
        return False
    trained = int(header.get("trained_steps", 0))
    if trained > step.steps:
        raise GPDPError(f"{step.out} was trained for {trained} updates, more than the sweep's {step.steps}")
    return trained == step.steps


def _differences(saved: dict, wanted: dict, defaults: dict) -> list[str]:
    """`key: X on disk, Y in the sweep file` for each wanted setting the saved one differs from (a setting the
    saved record lacks was added to gpdp later, with the default that keeps the old behaviour)."""
    out = []
    for key, value in wanted.items():
        have = saved.get(key, defaults.get(key))
        if have != value and not (isinstance(have, int | float) and isinstance(value, int | float) and have == value):
            out.append(f"{key} = {have!r} on disk, {value!r} in the sweep file")
    return out


class SettingsDiffer(GPDPError):
    """A step's output on disk was made with other settings than the sweep file's; `differences` names them."""

    def __init__(self, message: str, differences: list[str]):
        super().__init__(message)
        self.differences = differences


def _check_same(step: Step, differences: list[str]) -> None:
    if differences:
        what = {BehaviourStep: "behaviour agent", DatasetStep: "dataset", RunStep: "run"}[type(step)]
        raise SettingsDiffer(f"{step.name}: the {what} in {_show(step.out)} was made with other settings than the "
                             f"sweep file's ({'; '.join(differences)}); restore the file's settings, or move that "
                             "output away to make it again", differences)


def _agent_defaults(algorithm: str) -> dict:
    return json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(agent_config_class(algorithm))},
                                 default=str))


def _behaviour_defaults() -> dict:
    return json.loads(json.dumps(dataclasses.asdict(_sac().SACConfig())))


def _behaviour_config(step: BehaviourStep):
    """The SACConfig a behaviour step trains (its profile's settings, then the file's)."""
    return _sac().behaviour_config(step.profile, alpha=step.alpha, reset_seeds=step.reset_seeds,
                                   warmup_steps=step.warmup_steps, env_id=step.env, total_steps=step.steps,
                                   seed=step.seed, eval_every=step.eval_every, eval_episodes=step.eval_episodes,
                                   checkpoint_every=step.checkpoint_every, **dict(step.config))


def _behaviour_wanted(step: BehaviourStep) -> dict:
    wanted = json.loads(json.dumps(dataclasses.asdict(_behaviour_config(step))))
    wanted.pop("total_steps")  # a run may be extended: more steps is not another agent
    return wanted


def _dataset_differences(step: DatasetStep) -> list[str]:
    import numpy as np

    try:
        with np.load(step.out, allow_pickle=False) as z:
            meta = json.loads(z["__metadata__"].tobytes().decode())
    except (OSError, ValueError, KeyError) as exc:
        return [f"its metadata cannot be read ({type(exc).__name__})"]
    wanted = {"env_id": step.env, "size": step.size, "seed": step.seed, "reset_seeds": step.reset_seeds,
              "num_envs": step.num_envs}
    out = _differences(meta, wanted, {"reset_seeds": "protocol"})
    policy = _read_json(_behaviour_policy_file(step.policy))
    made_by = meta.get("behaviour_policy_hash")
    if policy is not None and made_by and policy.get("params_hash") and policy["params_hash"] != made_by:
        out.append(f"behaviour agent params-hash {made_by[:16]} on disk, {policy['params_hash'][:16]} for "
                   f"{_show(Path(step.policy))}")
    return out


def _behaviour_policy_file(policy: str) -> Path:
    from gpdp.policies import shipped_agent_dir

    shipped = shipped_agent_dir(policy) if "/" not in policy else None
    return (Path(shipped) if shipped is not None else Path(policy)) / "policy.json"


class RunInterrupted(Exception):
    """A Ray task's step stopped by SIGTERM after keeping its checkpoint (Ray retries it; it resumes from there)."""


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


# ---------------------------------------------------------------------------------------------------
# Executors


def _show(path: Path) -> str:
    with contextlib.suppress(ValueError):
        return str(path.relative_to(Path.cwd()))
    return str(path)


def _progress_line(i: int, n: int, record: dict) -> str:
    if record["skipped"]:
        return f"[{i}/{n}] skipped {record['name']} (finished)"
    where = f" on {record['host']}" if record.get("host") else ""
    extra = f", params-hash {record['params_hash'][:16]}" if record.get("params_hash") else ""
    return f"[{i}/{n}] finished {record['name']} in {record['seconds']:.1f} s{where}{extra}"


def check_inputs(sweep: Sweep) -> None:
    """Before anything runs: behaviour agents named by path exist, and no output on disk was made with other
    settings than the file's (is_finished raises, naming them)."""
    for task in sweep.tasks:
        trained = any(isinstance(s, BehaviourStep) and s.task == task.name for s in sweep.steps)
        if not trained and task.behaviour != task.env_id and not (Path(task.behaviour) / "policy.json").exists():
            raise GPDPError(f"{task.name}: the behaviour agent {_show(Path(task.behaviour))} is not a SAC "
                            "checkpoint folder (no policy.json); train it first or set behaviour agent = 'train'")
    for step in sweep.steps:
        is_finished(step)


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


def _failed(failures: list[dict], n: int) -> GPDPError:
    """The error a sweep ends with when some of its n steps failed (each record has 'name' and 'error')."""
    return GPDPError(f"{len(failures)} of {n} sweep steps failed, the first: {failures[0]['name']}: "
                     f"{failures[0]['error']} (the finished ones are kept: run the sweep again to retry)")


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


# Rough seconds per unit of work on one core, only to rank the steps `--jobs` may start (never a promise of
# time): an environment step of a SAC behaviour agent (with its update), a transition of a dataset, a gradient
# update of each offline algorithm, at the shipped sizes: speeds seen (not timed) with one step per core of the
# 2-core AMD EPYC (AVX-512, no AMX, float32) of the recipe campaign (results/walker2d-v5-recipes).
# A faster machine scales them alike and keeps the order.
SECONDS_PER_UNIT = {"behaviour": 1 / 110, "dataset": 180 / 1e6, "gpdp": 1 / 70, "dql": 1 / 30}


def remaining_seconds(step: Step) -> float:
    """The work left in a step, in rough single-core seconds (SECONDS_PER_UNIT): a behaviour agent or run counts
    from its last checkpoint (`loop.json`); a dataset is rolled out whole (it keeps no partial state)."""
    if isinstance(step, DatasetStep):
        return step.size * SECONDS_PER_UNIT["dataset"]
    loop = _read_json(step.out / "loop.json") or {}
    left = max(step.steps - int(loop.get("step", 0)), 0)
    kind = "behaviour" if isinstance(step, BehaviourStep) else step.algorithm
    return left * SECONDS_PER_UNIT[kind]


def chain_seconds(steps: list[Step] | tuple[Step, ...], own: dict[str, float] | None = None) -> dict[str, float]:
    """Each step's own remaining work (`own`, else `remaining_seconds`) plus the longest chain of steps that
    need it, in rough single-core seconds: the time below which the sweep cannot end once that step starts,
    however many cores it has."""
    after: dict[str, list[str]] = {s.name: [] for s in steps}
    for s in steps:
        for d in s.needs:
            if d in after:
                after[d].append(s.name)
    chain: dict[str, float] = {}
    for s in reversed(steps):  # the steps are in an order that respects every `needs`
        left = own[s.name] if own is not None else remaining_seconds(s)
        chain[s.name] = left + max((chain[n] for n in after[s.name]), default=0.0)
    return chain


def start_order(steps: list[Step], chain: dict[str, float] | None = None) -> list[Step]:
    """The unfinished steps in the order `--jobs` starts them once they are ready: the longest remaining chain
    first (list scheduling on the critical path), the file's order between equals. On a campaign whose behaviour
    agents differ in how far they got, the furthest from done starts first, and a D-QL run before a GPDP run of
    the same dataset."""
    chain = chain if chain is not None else chain_seconds(steps)
    return sorted(steps, key=lambda s: -chain[s.name])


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
    2.2-3.1x faster per core in docs/sweeps.md), and JAX's GPU memory preallocation off for a fraction of a GPU
    (the default takes 75 % of the device, so two tasks sharing one would fail). A variable the driver sets wins."""
    env = dict(worker_env() if driver is None else driver)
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


# ---------------------------------------------------------------------------------------------------
# Tables: `gpdp reproduce --evaluate-only` on each task's plain runs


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


TABLE_STEP = " table"
"""`gpdp sweep FILE --step "TASK table"`: that task's table, once its own steps have finished."""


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
        chain = chain_seconds(unfinished, own)
        lines.append(f"--jobs N starts the {len(unfinished)} unfinished step(s) longest remaining chain first (rough "
                     f"single-core hours left, own work plus the longest chain after it; "
                     f"{sum(own.values()) / 3600:.1f} h in all):")
        lines += [f"    {s.name}: {own[s.name] / 3600:.1f} h, chain {chain[s.name] / 3600:.1f} h"
                  for s in start_order(unfinished, chain)]
    return "\n".join(lines)


def sweep_main(path: str | Path, runner: Runner, ray_address: str | None = None, dry_run: bool = False,
               quiet: bool = False, jobs: int = 1, step: str | None = None) -> dict:
    """`gpdp sweep`: parse, run (here, `jobs` at once, or on Ray), then write the tables; `runner`:
    `gpdp.cli.run_command`. With `step`, run only that step and print its record as one JSON line."""
    sweep = load_sweep(path)
    if dry_run:
        print(describe(sweep))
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
