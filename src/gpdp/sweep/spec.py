"""The expanded sweep: its steps (a behaviour agent, a dataset, a training run), tasks, report and the Sweep
itself, with the names they are made of (the algorithms, a task's table step). Every other module of
`gpdp.sweep` builds on these; this one imports none of them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

Runner = Callable[[list[str]], int]  # runs one `gpdp` command line in this process, returns its exit status

ALGORITHMS = ("gpdp", "dql")
DEFAULT_UPDATES_PER_DISPATCH = {"gpdp": 500, "dql": 100}  # those of `gpdp reproduce` and the campaigns


def _sac():
    """The SAC module; the one place this package reaches into it (it trains the behaviour agents)."""
    from gpdp.agents import sac

    return sac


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
    priority: int = 0
    """Of the steps ready to start, `--jobs` starts those of a higher priority first (the longest remaining
    chain between equals); a step that others need takes the highest priority among them."""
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


def agent_config_class(algorithm: str):
    if algorithm == "gpdp":
        from gpdp.agents.gpdp import GPDPConfig

        return GPDPConfig
    from gpdp.agents.diffusion_ql import DQLConfig

    return DQLConfig


TABLE_STEP = " table"
"""`gpdp sweep FILE --step "TASK table"`: that task's table, once its own steps have finished."""
