"""The plan of steps: what each step is (the `gpdp` command it amounts to), whether it has finished (with the
sweep file's settings), the checks before anything runs, and the rough estimates of the work left that order
the steps `--jobs` starts."""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path

from gpdp.errors import GPDPError
from gpdp.sweep.parse import _behaviour_config, _option_value, _Where
from gpdp.sweep.spec import BehaviourStep, DatasetStep, RunStep, Step, Sweep, _sac, agent_config_class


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


def _show(path: Path) -> str:
    with contextlib.suppress(ValueError):
        return str(path.relative_to(Path.cwd()))
    return str(path)


def check_behaviour_agents(sweep: Sweep) -> None:
    """Behaviour agents named by path exist (`--dry-run` checks this too: its plan could not start otherwise)."""
    for task in sweep.tasks:
        trained = any(isinstance(s, BehaviourStep) and s.task == task.name for s in sweep.steps)
        if not trained and task.behaviour != task.env_id and not (Path(task.behaviour) / "policy.json").exists():
            raise GPDPError(f"{task.name}: the behaviour agent {_show(Path(task.behaviour))} is not a SAC "
                            "checkpoint folder (no policy.json); train it first or set behaviour agent = 'train'")


def check_inputs(sweep: Sweep) -> None:
    """Before anything runs: behaviour agents named by path exist, and no output on disk was made with other
    settings than the file's (is_finished raises, naming them; `--dry-run` lists those differences instead)."""
    check_behaviour_agents(sweep)
    for step in sweep.steps:
        _check_folders(step)
        is_finished(step)


def _check_folders(step: Step) -> None:
    """A file where the sweep would make a folder (its `out`, a task's, a run's) is an error before anything runs."""
    folders = list(step.out.parents) if isinstance(step, DatasetStep) else [step.out, *step.out.parents]
    for folder in folders:
        if folder.exists():
            if not folder.is_dir():
                raise GPDPError(f"{step.name}: {_show(folder)} is a file where the sweep makes a folder; move it "
                                "or set another out")
            return


def other_cpu_runs(sweep: Sweep) -> list[str]:
    """Unfinished runs that last ran on another CPU type than this machine's and whose dataset is not on disk:
    the sweep would make their dataset again here, and a dataset rolled out on another CPU type has differed in
    its last bits (results/walker2d-v5-paper-scale/README.md), which makes the resume refuse it. One line each."""
    from gpdp.checkpoint import last_machine, machine, machine_phrase, same_cpu_type

    here = machine()
    lines = []
    for step in sweep.steps:
        if not isinstance(step, RunStep) or step.dataset.exists() or not (step.out / "loop.json").exists():
            continue
        then = last_machine(step.out)
        if then is not None and not same_cpu_type(then, here):
            lines.append(f"{step.name} last ran on {machine_phrase(then)}, this machine is "
                         f"{machine_phrase(here)}: its dataset "
                         f"{_show(step.dataset)} is made again here first, and if it comes out different the "
                         "resume is refused; continue it on the CPU type that made its dataset")
    return lines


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


def _needed_by(steps: list[Step] | tuple[Step, ...]) -> dict[str, list[str]]:
    """Each step's name -> the names of the steps among `steps` that need it."""
    after: dict[str, list[str]] = {s.name: [] for s in steps}
    for s in steps:
        for d in s.needs:
            if d in after:
                after[d].append(s.name)
    return after


def chain_seconds(steps: list[Step] | tuple[Step, ...], own: dict[str, float] | None = None) -> dict[str, float]:
    """Each step's own remaining work (`own`, else `remaining_seconds`) plus the longest chain of steps that
    need it, in rough single-core seconds: the time below which the sweep cannot end once that step starts,
    however many cores it has."""
    after = _needed_by(steps)
    chain: dict[str, float] = {}
    for s in reversed(steps):  # the steps are in an order that respects every `needs`
        left = own[s.name] if own is not None else remaining_seconds(s)
        chain[s.name] = left + max((chain[n] for n in after[s.name]), default=0.0)
    return chain


def priorities(steps: list[Step] | tuple[Step, ...]) -> dict[str, int]:
    """Each step's priority for `--jobs`: a run's own (`[[runs]] priority`, default 0); a behaviour agent's or a
    dataset's the highest of the steps that need it (0 when none of them is among `steps`), so a dataset needed only
    by runs set to wait waits with them."""
    after = _needed_by(steps)
    out: dict[str, int] = {}
    for s in reversed(steps):  # the steps are in an order that respects every `needs`
        if isinstance(s, RunStep):
            out[s.name] = s.priority
        else:
            out[s.name] = max((out[n] for n in after[s.name]), default=0)
    return out


def start_order(steps: list[Step], chain: dict[str, float] | None = None) -> list[Step]:
    """The unfinished steps in the order `--jobs` starts them once they are ready: the highest priority first
    (`priorities`), then the longest remaining chain (list scheduling on the critical path), then the file's order.
    On a campaign whose behaviour agents differ in how far they got, the furthest from done starts first, and a
    D-QL run before a GPDP run of the same dataset, unless their priorities say otherwise."""
    chain = chain if chain is not None else chain_seconds(steps)
    prio = priorities(steps)
    return sorted(steps, key=lambda s: (-prio[s.name], -chain[s.name]))
