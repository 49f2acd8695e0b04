"""Reading and validating a sweep file into a Sweep: every problem is a GPDPError naming the key."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Any

from gpdp.errors import GPDPError
from gpdp.sweep.spec import (
    ALGORITHMS,
    DEFAULT_UPDATES_PER_DISPATCH,
    BehaviourStep,
    DatasetStep,
    Report,
    RunStep,
    Step,
    Sweep,
    Task,
    _sac,
    agent_config_class,
)

TOP_KEYS = ("out", "tasks", "retries", "behaviour", "dataset", "task", "runs", "report")
BEHAVIOUR_KEYS = ("agent", "steps", "seed", "profile", "alpha", "reset_seeds", "warmup_steps", "eval_every",
                  "eval_episodes", "checkpoint_every", "config", "num_cpus", "num_gpus")
DATASET_KEYS = ("size", "seed", "reset_seeds", "num_envs", "num_cpus", "num_gpus")
TASK_KEYS = ("out", "env", "behaviour", "dataset")
RUNS_KEYS = ("algorithms", "seeds", "profiles", "steps", "tasks", "name", "options", "updates_per_dispatch",
             "checkpoint_every", "log_every", "snapshot_every", "num_cpus", "num_gpus", "priority")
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


def _behaviour_config(step: BehaviourStep):
    """The SACConfig a behaviour step trains (its profile's settings, then the file's)."""
    return _sac().behaviour_config(step.profile, alpha=step.alpha, reset_seeds=step.reset_seeds,
                                   warmup_steps=step.warmup_steps, env_id=step.env, total_steps=step.steps,
                                   seed=step.seed, eval_every=step.eval_every, eval_episodes=step.eval_episodes,
                                   checkpoint_every=step.checkpoint_every, **dict(step.config))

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
    step = BehaviourStep(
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
    try:  # the SACConfig it trains, made here: a bad value is an error now, not when the step runs
        _behaviour_config(step)
    except GPDPError as exc:
        raise where.at("[config]").error("", str(exc)) from None
    return step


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
    priority = block.get("priority", 0)
    if isinstance(priority, bool) or not isinstance(priority, int):
        raise where.error("priority", f"{priority!r} is not an integer (higher starts first with --jobs)")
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
                        options=mine, num_cpus=cpus, num_gpus=gpus, needs=(f"{t} dataset",), priority=priority,
                        config=resolved))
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
