"""`gpdp sweep`: the TOML file's validation, its expansion into stable run folders, a local sweep of 2 tasks x 2
seeds that a second call skips entirely, and the same sweep on a local Ray cluster with one worker killed
mid-run, which must end with the same parameters, run for run; the same with `--jobs 2` (steps in parallel
processes) stopped by SIGTERM and resumed; a failed step among parallel ones."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import gpdp.sweep as sweep_module
from gpdp.checkpoint import load_params, params_hash
from gpdp.cli import main, run_command
from gpdp.data import OfflineDataset
from gpdp.errors import GPDPError
from gpdp.sweep import RunStep, chain_seconds, load_sweep, parse_sweep, remaining_seconds, start_order, sweep_main

TINY = """
out = "{out}"
tasks = ["Walker2d-v5", "Hopper-v5"]

[behaviour]
agent = "train"
steps = 300
warmup_steps = 100
eval_every = 300
eval_episodes = 1
checkpoint_every = 100
config = {{hidden = [16, 16], batch_size = 32}}

[dataset]
size = 2000
num_envs = 2

[[runs]]
algorithms = ["gpdp"]
seeds = [0, 1]
steps = 1000
updates_per_dispatch = 20
checkpoint_every = 20
log_every = 100
options = {{hidden = [16, 16], batch_size = 32, gp_points = 50, gp_max_iter = 5, num_action_samples = 2}}

[report]
episodes = 1
curves = false
"""


def write_sweep(tmp_path: Path, out: Path, text: str = TINY) -> Path:
    f = tmp_path / f"{out.name}.toml"
    f.write_text(text.format(out=out))
    return f


def run_dirs(out: Path) -> dict[str, Path]:
    return {str(p.relative_to(out)): p for p in sorted(out.glob("*/runs/*"))}


def hashes(out: Path) -> dict[str, str]:
    return {name: params_hash(load_params(d, "agent")[0]) for name, d in run_dirs(out).items()}


def file_states(out: Path) -> dict[str, tuple[int, int]]:
    """(mtime, size) of every file of the behaviour agents, datasets and runs."""
    files = [p for pattern in ("*/sac/*", "*/dataset.npz", "*/runs/*/*") for p in out.glob(pattern) if p.is_file()]
    return {str(p): (p.stat().st_mtime_ns, p.stat().st_size) for p in files}


def table_numbers(out: Path) -> dict:
    return {task.name: json.loads((task / "results.json").read_text())["aggregate"]
            for task in sorted(out.iterdir()) if (task / "results.json").exists()}


# ---------------------------------------------------------------------------------------------------
# validation and expansion (no training)


def bad(text: str, match: str) -> None:
    with pytest.raises(GPDPError, match=match):
        parse_sweep(text, Path("s.toml"))


GRID = 'out = "o"\ntasks = ["Walker2d-v5"]\n[[runs]]\nalgorithms = ["gpdp"]\nseeds = [0]\nsteps = 100\n'


def test_validation_names_the_bad_key_or_value():
    bad("tasks = [", "s.toml: not valid TOML")
    bad("colour = 1\n" + GRID, r"s.toml: colour: unknown key \(known: out, tasks")
    bad(GRID.replace("Walker2d-v5", "Walker9-v5"), r"tasks: 'Walker9-v5' is not a registered Gymnasium environment "
        r"id; name its environment with \[task.Walker9-v5\] env")
    bad(GRID.replace('["gpdp"]', '["gpdp", "cql"]'), r"\[runs\]\[0\] algorithms: unknown value 'cql'; choose one "
        "of gpdp, dql")
    bad(GRID + 'profiles = ["fastest"]\n', r"\[runs\]\[0\] profiles: unknown value 'fastest'")
    bad(GRID.replace("steps = 100", 'steps = "many"'), r"\[runs\]\[0\] steps: expected an integer >= 1, got 'many'")
    bad(GRID.replace("seeds = [0]", "seeds = 0"), r"\[runs\]\[0\] seeds: expected a non-empty list")
    bad(GRID + "options = {beta_minimum = 1}\n", r"\[runs\]\[0\]\[options\] beta_minimum: not a setting of gpdp")
    bad(GRID + "[dataset]\nsize = -5\n", r"\[dataset\] size: expected an integer >= 1, got -5")
    bad(GRID + "[dataset]\nreset_seeds = 'random'\n", r"\[dataset\] reset_seeds: unknown value 'random'")
    bad(GRID + "[behaviour]\nagent = 'train'\nconfig = {width = 3}\n",
        r"\[behaviour\]\[config\] width: not a SACConfig")
    bad(GRID + "[behaviour]\nsteps = 10\n", r"\[behaviour\] steps: only applies with agent = 'train'")
    bad(GRID + "[task.Hopper-v5]\nout = 'x'\n", r"\[task\] Hopper-v5: unknown key \(known: Walker2d-v5\)")
    bad(GRID.replace('tasks = ["Walker2d-v5"]', 'tasks = ["Ant-v5"]'), "no SAC agent is shipped for Ant-v5")
    bad(GRID + "[[runs]]\nalgorithms = ['gpdp']\nseeds = [0]\nsteps = 5\n", "two blocks train into")
    bad(GRID.replace("steps = 100", "steps = {dql = 100}"), r"steps: expected a value for each of gpdp")


def test_validation_catches_at_parse_time_what_used_to_fail_after_training():
    # a run checkpoints, logs and stops only between dispatches: 30 updates in dispatches of 20 trained 40
    bad(GRID.replace("steps = 100", "steps = 30\nupdates_per_dispatch = 20"),
        r"\[runs\]\[0\] steps: gpdp: 30 is not a multiple of updates_per_dispatch = 20")
    bad(GRID + "checkpoint_every = 30\nupdates_per_dispatch = 20\n", r"checkpoint_every: gpdp: 30 is not a multiple")
    # options of the wrong type or range, before the dataset is built
    bad(GRID + 'options = { gp_points = "many" }\n', r"\[runs\]\[0\]\[options\] gp_points: expected int, got 'many'")
    bad(GRID + "options = { hidden = 256 }\n", r"\[options\] hidden: expected a list of integers, got 256")
    bad(GRID + "options = { expectile = 1.5 }\n", r"\[runs\]\[0\]\[options\]: gpdp: expectile must be in \(0, 1\)")
    # a task with no default failing limb cannot be tabled: said now, not after everything has trained
    bad(GRID.replace('tasks = ["Walker2d-v5"]', 'tasks = ["Swimmer-v5"]'),
        r"\[task.Swimmer-v5\] env: Swimmer-v5 has no default failure for the shifted condition")
    # labelled tasks of one environment
    bad(GRID.replace('tasks = ["Walker2d-v5"]', 'tasks = ["a", "b"]') + '[task.a]\nenv = "Walker2d-v5"\n'
        'out = "x"\n[task.b]\nenv = "Walker2d-v5"\nout = "x"\n', r"b and a write to the same folder")
    bad(GRID.replace('tasks = ["Walker2d-v5"]', 'tasks = ["a"]') + '[task.a]\nenv = "Walker9-v5"\n',
        r"\[task.a\] env: unknown task 'Walker9-v5'")


def test_labelled_tasks_share_an_environment_and_a_task_table_replaces_the_top_level_behaviour(tmp_path):
    text = f"""
out = "{tmp_path / 'o'}"
tasks = ["auto-sac1", "fixed-sac1", "shipped"]

[behaviour]
agent = "train"
steps = 500
alpha = 0.2

[task.auto-sac1]
env = "Walker2d-v5"
behaviour = {{ seed = 1, alpha = "auto" }}

[task.fixed-sac1]
env = "Walker2d-v5"
behaviour = {{ seed = 1, reset_seeds = "authors" }}

[task.shipped]
env = "Walker2d-v5"
behaviour = {{ agent = "Walker2d-v5" }}

[[runs]]
algorithms = ["gpdp"]
seeds = [0]
steps = 100
"""
    sweep = parse_sweep(text, Path("s.toml"))
    assert [t.name for t in sweep.tasks] == ["auto-sac1", "fixed-sac1", "shipped"]
    assert {t.env_id for t in sweep.tasks} == {"Walker2d-v5"}
    assert [t.out.name for t in sweep.tasks] == ["auto-sac1", "fixed-sac1", "shipped"]
    behaviours = [s for s in sweep.steps if type(s).__name__ == "BehaviourStep"]
    assert [(b.task, b.env, b.seed, b.alpha, b.reset_seeds) for b in behaviours] == [
        ("auto-sac1", "Walker2d-v5", 1, "auto", None), ("fixed-sac1", "Walker2d-v5", 1, 0.2, "authors")]
    shipped = sweep.tasks[2]
    assert shipped.behaviour == "Walker2d-v5"  # the env id names the shipped agent, as in every command
    runs = [s for s in sweep.steps if isinstance(s, RunStep)]
    assert [r.name for r in runs] == ["auto-sac1 gpdp-seed0", "fixed-sac1 gpdp-seed0", "shipped gpdp-seed0"]
    assert runs[0].needs == ("auto-sac1 dataset",)


def test_committed_recipe_sweep_prints_each_behaviour_agents_command(capsys, monkeypatch):
    monkeypatch.chdir(Path(__file__).parents[1])
    assert main(["sweep", "results/walker2d-v5-recipes/sweep.toml", "--dry-run"]) == 0
    text = capsys.readouterr().out
    for label, settings in (("ours-sac1", "--seed 1 --out results/walker2d-v5-recipes/ours-sac1/sac --alpha auto "
                                          "--reset-seeds protocol"),
                            ("authors-sac2", "--seed 2 --out results/walker2d-v5-recipes/authors-sac2/sac --alpha 0.2 "
                                             "--reset-seeds authors"),
                            ("alpha-0.2-sac0", "--seed 0 --out results/walker2d-v5-recipes/alpha-0.2-sac0/sac "
                                               "--alpha 0.2 --reset-seeds protocol")):
        assert f"gpdp collect sac --env Walker2d-v5 --steps 1000000 {settings} --eval-every 20000" in text, label
    assert "ours-sac0 behaviour" not in text and "--policy Walker2d-v5 --env Walker2d-v5" in text
    assert "--policy src/gpdp/assets/Walker2d-v5/sac-authors" in text
    # D-QL on every recipe's seed 0 and on alpha-0.2's seeds 1 and 2, where GPDP beats both SAC agents
    assert text.count(" gpdp-seed0 [") == 9 and text.count(" dql-seed0 [") == 5
    assert "alpha-0.2-sac1 dql-seed0 [" in text and "ours-sac1 dql-seed0 [" not in text


def test_expansion_gives_stable_names_and_dependencies(tmp_path):
    text = TINY.format(out=tmp_path / "o") + """
[[runs]]
algorithms = ["gpdp"]
profiles = ["authors", "paper"]
seeds = [3]
steps = 200
tasks = ["Hopper-v5"]

[[runs]]
algorithms = ["dql"]
name = "dql-wide"
seeds = [0]
steps = 100
options = {hidden = [32, 32]}
"""
    sweep = parse_sweep(text, Path("s.toml"))
    kinds = [type(s).__name__ for s in sweep.steps]
    assert kinds == ["BehaviourStep"] * 2 + ["DatasetStep"] * 2 + ["RunStep"] * 8
    runs = [s for s in sweep.steps if isinstance(s, RunStep)]
    assert [str(r.out.relative_to(tmp_path / "o")) for r in runs] == [
        "walker2d-v5/runs/gpdp-seed0", "walker2d-v5/runs/gpdp-seed1", "hopper-v5/runs/gpdp-seed0",
        "hopper-v5/runs/gpdp-seed1", "hopper-v5/runs/gpdp-authors-seed3", "hopper-v5/runs/gpdp-paper-seed3",
        "walker2d-v5/runs/dql-wide-seed0", "hopper-v5/runs/dql-wide-seed0"]
    assert runs[0].needs == ("Walker2d-v5 dataset",) and sweep.steps[2].needs == ("Walker2d-v5 behaviour",)
    assert dict(runs[-1].options) == {"hidden": (32, 32)}  # gp_points etc. are not D-QL settings
    assert runs[-1].updates_per_dispatch == 100 and runs[0].updates_per_dispatch == 20
    assert parse_sweep(text, Path("s.toml")) == sweep  # the same file, the same expansion


def test_jobs_start_the_longest_remaining_chain_first(tmp_path, capsys, monkeypatch):
    """`--jobs` starts, of the ready steps, the one with the most work left after it: the behaviour agent
    furthest from done (its checkpoint says how far), then datasets, a D-QL run before a GPDP run of the same
    dataset; `--dry-run` lists that order."""
    out = tmp_path / "o"
    text = f'out = "{out}"\ntasks = ["a", "b", "c", "d"]\n[behaviour]\nagent = "train"\nsteps = 100000\n'
    text += "".join(f'[task.{t}]\nenv = "Walker2d-v5"\nbehaviour = {{ seed = {i} }}\n' for i, t in enumerate("abc"))
    # d: the shipped agent, so no behaviour step
    text += '[task.d]\nenv = "Walker2d-v5"\nbehaviour = { agent = "Walker2d-v5" }\n'
    text += '[[runs]]\nalgorithms = ["gpdp", "dql"]\nseeds = [0]\nsteps = 1000\n'
    f = tmp_path / "s.toml"
    f.write_text(text)
    sweep = load_sweep(f)
    for task, step in (("a", 90000), ("b", 20000)):  # how far each behaviour agent got before a stop
        (out / task / "sac").mkdir(parents=True)
        (out / task / "sac" / "loop.json").write_text(json.dumps({"step": step}))
    order = [s.name for s in start_order(list(sweep.steps))]
    assert order[:3] == ["c behaviour", "b behaviour", "a behaviour"], order
    assert order[3:7] == ["a dataset", "b dataset", "c dataset", "d dataset"]  # equal chains: the file's order
    assert order.index("d dql-seed0") < order.index("d gpdp-seed0")
    assert order.index("a dataset") < order.index("d dql-seed0")  # a dataset's chain holds its D-QL run
    chain = chain_seconds(list(sweep.steps))
    assert chain["a behaviour"] == pytest.approx(remaining_seconds(sweep.steps[0]) + chain["a dataset"])
    assert chain["a dataset"] == pytest.approx(remaining_seconds(sweep.steps[3]) + chain["a dql-seed0"])
    assert remaining_seconds(sweep.steps[0]) == pytest.approx(remaining_seconds(sweep.steps[2]) / 10)
    assert main(["sweep", str(f), "--dry-run"]) == 0
    listed = capsys.readouterr().out.split("longest remaining chain first")[1].splitlines()[1:]
    assert [line.split(":")[0].strip() for line in listed] == order
    # the scheduler itself, with processes that end at once, one slot
    started = []

    class Done:
        def poll(self):
            return 0

    def start(sweep_, step, slot, cores):
        started.append(step.name)
        return sweep_module._Job(step, slot, Done(), None, None)

    monkeypatch.setattr(sweep_module, "_start_job", start)
    monkeypatch.setattr(sweep_module, "_job_result",
                        lambda job: ("done", {"name": job.step.name, "skipped": False, "seconds": 0.0}))
    sweep_module.run_parallel(sweep, 1, log=lambda *a: None, poll_s=0)
    assert started == order  # each step is ready by its turn here: its behaviour agent or dataset has ended


def test_committed_walker2d_sweep_lists_the_campaign(capsys, monkeypatch):
    root = Path(__file__).parents[1]
    monkeypatch.chdir(root)  # the committed sweeps name their folders from the repository root
    assert main(["sweep", "results/walker2d-v5-seeds/sweep.toml", "--dry-run"]) == 0
    text = capsys.readouterr().out
    for name in ("gpdp-seed1", "gpdp-seed2", "dql-seed1", "dql-seed2", "gpdp-authors-seed0"):
        assert f"Walker2d-v5 {name} " in text
    assert "--steps 300000 --updates-per-dispatch 500 --checkpoint-every 50000 --log-every 5000" in text
    assert "gpdp-authors-seed0 --seed 0 --steps 300000" in text and "--beta-min 1" in text
    for f in ("results/walker2d-v5-authors/sweep.toml", "results/tasks/sweep.toml"):
        load_sweep(root / f)


def test_ray_missing_is_one_error_line_naming_the_extra(tmp_path, monkeypatch, capsys):
    f = write_sweep(tmp_path, tmp_path / "never")
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert main(["sweep", str(f), "--ray", "auto"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["gpdp: error: gpdp sweep --ray needs the optional extra: pip install 'gpdp[ray]'"]
    assert not (tmp_path / "never").exists()


# ---------------------------------------------------------------------------------------------------
# a tiny 2-task x 2-seed sweep, here and on Ray


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "local"
    f = write_sweep(tmp, out)
    first = sweep_main(f, run_command, quiet=True)
    return {"file": f, "out": out, "first": first}


def test_one_tasks_table_is_a_step_of_its_own_and_is_the_table_the_sweep_writes(local_sweep, capsys):
    """`--step "TASK table"` (as --dry-run lists it) writes that task's table once its own steps have finished,
    without waiting for the rest of the sweep; here the sweep has finished, so it is the same table."""
    out = local_sweep["out"]
    before = table_numbers(out)
    assert main(["sweep", str(local_sweep["file"]), "--step", "Hopper-v5 table", "--quiet"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("Hopper-v5: wrote ")
    assert table_numbers(out) == before
    main(["sweep", str(local_sweep["file"]), "--dry-run"])
    assert "Hopper-v5 table -> " in capsys.readouterr().out


def test_local_sweep_runs_everything_then_trains_nothing_the_second_time(local_sweep):
    out, first = local_sweep["out"], local_sweep["first"]
    assert not any(r["skipped"] for r in first["records"]) and len(first["records"]) == 8
    assert sorted(run_dirs(out)) == ["hopper-v5/runs/gpdp-seed0", "hopper-v5/runs/gpdp-seed1",
                                     "walker2d-v5/runs/gpdp-seed0", "walker2d-v5/runs/gpdp-seed1"]
    assert [t["task"] for t in first["tables"]] == ["Walker2d-v5", "Hopper-v5"]
    assert all((out / t / "table.md").exists() for t in ("walker2d-v5", "hopper-v5"))
    before, numbers = file_states(out), table_numbers(out)
    tables = {p: p.stat().st_mtime_ns for t in ("walker2d-v5", "hopper-v5")
              for p in (out / t / "table.md", out / t / "results.json")}
    again = sweep_main(local_sweep["file"], run_command, quiet=True)
    assert all(r["skipped"] for r in again["records"]) and len(again["records"]) == 8
    assert file_states(out) == before
    assert table_numbers(out) == numbers
    # unchanged evaluations: the tables are not rewritten (no new `created` or commit in a committed table)
    assert {p: p.stat().st_mtime_ns for p in tables} == tables
    assert all(t.get("unchanged") for t in again["tables"])


def test_outputs_made_with_other_settings_are_not_finished(local_sweep, tmp_path, capsys):
    """After the file's dataset size or a run's options change, --dry-run names each difference instead of
    listing the step as finished, and a real sweep stops with one error line before it changes anything."""
    import shutil

    out = tmp_path / "changed"
    shutil.copytree(local_sweep["out"], out)
    text = TINY.replace("size = 2000", "size = 5000").replace("gp_points = 50", "gp_points = 80")
    f = write_sweep(tmp_path, out, text)
    assert main(["sweep", str(f), "--dry-run"]) == 0
    listed = capsys.readouterr().out
    assert "Walker2d-v5 dataset [made with other settings: size = 2000 on disk, 5000 in the sweep file]" in listed
    assert "Hopper-v5 gpdp-seed1 [made with other settings: gp_points = 50 on disk, 80 in the sweep file]" in listed
    assert "[finished]" in listed.split("Walker2d-v5 dataset")[0]  # the behaviour agents did not change
    before = file_states(out)
    assert main(["sweep", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gpdp: error: Walker2d-v5 dataset: the dataset in ") and \
        "size = 2000 on disk, 5000 in the sweep file" in err[0], err
    assert file_states(out) == before
    f = write_sweep(tmp_path, out, TINY.replace("steps = 300", "steps = 300\nalpha = 0.1"))
    assert main(["sweep", str(f), "--dry-run"]) == 0
    assert "Walker2d-v5 behaviour [made with other settings: alpha = None on disk, 0.1 in the sweep file]" in \
        capsys.readouterr().out


def test_bad_values_at_dry_run_are_one_error_line_and_write_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    for text, said in ((TINY.replace("steps = 1000\n", "steps = 30\n"), "30 is not a multiple of updates_per_dispatch"),
                       (TINY.replace("gp_points = 50", 'gp_points = "many"'), "gp_points: expected int, got 'many'")):
        f = write_sweep(tmp_path, out, text)
        assert main(["sweep", str(f), "--dry-run"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gpdp: error: ") and said in err[0], err
    assert not out.exists()


def _kill_one_worker_mid_run(out: Path, killed: dict, stop: threading.Event) -> None:
    """SIGKILL the Ray worker that trains a run once that run has checkpointed and not finished."""
    while not stop.is_set():
        for run in out.glob("*/runs/*"):
            worker, loop = run / "worker.json", run / "loop.json"
            if worker.exists() and loop.exists() and not (run / "agent.json").exists():
                try:
                    step = json.loads(loop.read_text())["step"]
                    pid = json.loads(worker.read_text())["pid"]
                except (OSError, ValueError, KeyError):
                    continue
                if step < 1000 and pid != os.getpid():
                    os.kill(pid, signal.SIGKILL)
                    killed.update(run=run, step=step, pid=pid)
                    return
        time.sleep(0.01)


@pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called")  # ray.init starts its processes after JAX loaded
@pytest.mark.slow
def test_ray_sweep_survives_a_killed_worker_with_the_same_parameters(local_sweep, tmp_path):
    import ray  # in the dev extra: this test runs wherever the tests do, never skipped
    out = tmp_path / "ray"
    # the same sweep without its tables: they are computed here from the runs' parameters either way, so equal
    # hashes mean equal tables, and evaluating them again would double the test's time
    f = write_sweep(tmp_path, out, TINY.replace("curves = false", "curves = false\ntables = false"))
    killed: dict = {}
    stop = threading.Event()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20)
    try:
        watcher = threading.Thread(target=_kill_one_worker_mid_run, args=(out, killed, stop), daemon=True)
        watcher.start()
        res = sweep_main(f, run_command, ray_address="auto", quiet=True)
    finally:
        stop.set()
        ray.shutdown()
    assert killed, "no run was caught between its first checkpoint and its end"
    history = json.loads((killed["run"] / "history.json").read_text())
    assert history["resumed"], "the retried run started over instead of resuming its checkpoint"
    assert sorted(run_dirs(out)) == sorted(run_dirs(local_sweep["out"]))
    assert hashes(out) == hashes(local_sweep["out"])
    for name, d in run_dirs(out).items():  # 'auto' precision resolved the same in the workers
        local = json.loads((local_sweep["out"] / name / "config.json").read_text())
        assert json.loads((d / "config.json").read_text())["matmul_precision"] == local["matmul_precision"]
    for task in ("walker2d-v5", "hopper-v5"):  # the behaviour agents and datasets are the same too
        assert (OfflineDataset.load(out / task / "dataset.npz").content_hash()
                == OfflineDataset.load(local_sweep["out"] / task / "dataset.npz").content_hash())
    assert res["tables"] == []
    assert len(res["records"]) == 8 and {r["name"] for r in res["records"]} == {
        r["name"] for r in local_sweep["first"]["records"]}


# ---------------------------------------------------------------------------------------------------
# --jobs: steps in parallel processes, one core each


def test_jobs_and_step_are_checked_before_anything_runs(tmp_path, capsys):
    f = write_sweep(tmp_path, tmp_path / "never")
    cpus = len(os.sched_getaffinity(0))
    for argv, said in ((["--jobs", str(cpus + 1)], f"is more than the {cpus} CPU(s) this process may use"),
                       (["--jobs", "0"], "--jobs must be at least 1, got 0"),
                       (["--jobs", "2", "--ray", "auto"], "with --ray, Ray decides how many run at once"),
                       (["--step", "Walker2d-v5 flying"], "has no step 'Walker2d-v5 flying' (its steps: Walker2d-v5 "
                                                         "behaviour, Hopper-v5 behaviour"),
                       (["--step", "Hopper-v5 dataset"], "Hopper-v5 dataset needs Hopper-v5 behaviour, which has not "
                                                         "finished"),
                       (["--step", "Hopper-v5 table"], "Hopper-v5 table needs Hopper-v5 behaviour, Hopper-v5 dataset, "
                                                       "Hopper-v5 gpdp-seed0, Hopper-v5 gpdp-seed1, which has not")):
        assert main(["sweep", str(f), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gpdp: error: ") and said in err[0], (argv, err)
    assert not (tmp_path / "never").exists()


def _wait_for_a_checkpointed_unfinished_run(out: Path, proc, not_pids=(), timeout_s: float = 600) -> tuple[Path, int]:
    """A run that a live step process (not one of `not_pids`) is training and has checkpointed: (folder, pid)."""
    t0 = time.time()
    while time.time() - t0 < timeout_s and proc.poll() is None:
        for run in out.glob("*/runs/*"):
            loop, worker = run / "loop.json", run / "worker.json"
            if loop.exists() and worker.exists() and not (run / "agent.json").exists():
                with contextlib.suppress(OSError, ValueError, KeyError):
                    pid = json.loads(worker.read_text())["pid"]
                    if (0 < json.loads(loop.read_text())["step"] < 1000 and pid not in not_pids
                            and Path(f"/proc/{pid}").exists()):
                        return run, pid
        time.sleep(0.05)
    raise AssertionError(f"no run checkpointed before finishing (sweep exit status {proc.poll()})")


@pytest.mark.slow
def test_a_stopped_ray_driver_lets_its_tasks_checkpoint_before_it_exits(local_sweep, tmp_path):
    """SIGTERM to `gpdp sweep --ray auto` (its own local cluster): the driver cancels its tasks without force, so
    each running step finishes its dispatch and writes its checkpoint before the driver exits 143; the sweep
    called again resumes it and ends with the parameters of the one-at-a-time sweep. (SIGTERM, not Ctrl-C's
    SIGINT, which is handled alike: a background shell, as CI's, starts its children with SIGINT ignored.)"""
    out = tmp_path / "ray-stop"
    # no periodic checkpoint before the end (checkpoint_every = steps), a progress row every dispatch: a run's
    # checkpoint can then only come from the stop
    text = TINY.replace("curves = false", "curves = false\ntables = false").replace(
        "checkpoint_every = 20\nlog_every = 100", "checkpoint_every = 1000\nlog_every = 20")
    f = write_sweep(tmp_path, out, text)
    proc = subprocess.Popen([sys.executable, "-m", "gpdp.cli", "sweep", str(f), "--ray", "auto"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run, t0 = None, time.time()
    while run is None and time.time() - t0 < 600 and proc.poll() is None:
        for d in out.glob("*/runs/*"):
            rows = (d / "progress.csv").read_text().splitlines() if (d / "progress.csv").exists() else []
            # the first progress rows, far from the end: a run near its last update would reach it and fit its
            # guidance before the stop reaches it
            if (len(rows) >= 2 and rows[-1].split(",")[0].isdigit() and int(rows[-1].split(",")[0]) <= 100
                    and not (d / "agent.json").exists()):
                run = d
        time.sleep(0.02)
    assert run is not None, f"no run trained long enough (sweep exit status {proc.poll()})"
    assert not (run / "loop.json").exists()
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr[-3000:]
    assert stderr.strip().splitlines()[-1].startswith("gpdp: interrupted: the sweep interrupted by SIGTERM"), stderr
    assert "asking the" in stdout and "to stop at their next checkpoint" in stdout, stdout
    kept = json.loads((run / "loop.json").read_text())["step"] if (run / "loop.json").exists() else None
    # the tiny run trains 1000 updates in about a second: if it reached its end before the cancel reached it,
    # the test cannot see the stop's checkpoint, and says so below instead of passing
    raced = (run / "agent.json").exists() or kept == 1000
    if not raced:
        assert kept is not None and 20 <= kept < 1000, f"the stopped task kept no checkpoint before its end ({kept})"
    res = sweep_main(f, run_command, quiet=True)
    if not raced:
        assert json.loads((run / "history.json").read_text())["resumed"]
    assert len(res["records"]) == 8 and hashes(out) == hashes(local_sweep["out"])
    if raced:
        pytest.skip(f"{run.name} reached its last update before the stop reached it (kept: {kept}); the driver's "
                    "exit status, message and the resumed parameters were checked")


@pytest.mark.slow
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="--jobs 2 needs two CPUs")
def test_parallel_sweep_stopped_by_sigterm_resumes_to_the_same_parameters(local_sweep, tmp_path):
    """`--jobs 2` runs two steps at once, one core each with single-threaded matmuls; SIGTERM stops both at a
    checkpoint, and calling the sweep again ends with the parameters and datasets of the one-at-a-time sweep."""
    out = tmp_path / "jobs"
    f = write_sweep(tmp_path, out, TINY.replace("curves = false", "curves = false\ntables = false"))
    argv = [sys.executable, "-m", "gpdp.cli", "sweep", str(f), "--jobs", "2"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run, _ = _wait_for_a_checkpointed_unfinished_run(out, proc)
    pids = [json.loads(w.read_text())["pid"] for w in out.glob("*/runs/*/worker.json")]
    pinned = [line.split()[-1] for pid in pids if Path(f"/proc/{pid}/status").exists()
              for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith("Cpus_allowed_list")]
    assert pinned and all(c.isdigit() for c in pinned), pinned  # each running step on one core of its own
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr
    assert stderr.strip().splitlines()[-1].startswith("gpdp: interrupted: the sweep interrupted by SIGTERM at "), stderr
    assert "(CPU 0)" in stdout and "(CPU 1)" in stdout and "interrupted " in stdout
    for pid in pids:  # no step is left running
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()
    assert not (run / "agent.json").exists()
    # a step stopped on its own (SIGTERM to its process, not to the sweep): the sweep starts nothing more and
    # ends with the same status instead of waiting for it
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, pid = _wait_for_a_checkpointed_unfinished_run(out, proc, not_pids=pids)
    os.kill(pid, signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr
    assert stderr.strip().splitlines()[-1].startswith("gpdp: interrupted: the sweep interrupted by SIGTERM"), stderr
    res = sweep_main(f, run_command, quiet=True, jobs=2)
    assert json.loads((run / "history.json").read_text())["resumed"]
    assert len(res["records"]) == 8 and res["tables"] == []
    assert hashes(out) == hashes(local_sweep["out"])
    for task in ("walker2d-v5", "hopper-v5"):
        assert (OfflineDataset.load(out / task / "dataset.npz").content_hash()
                == OfflineDataset.load(local_sweep["out"] / task / "dataset.npz").content_hash())
    again = sweep_main(f, run_command, quiet=True, jobs=2)
    assert all(r["skipped"] for r in again["records"])


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="--jobs 2 needs two CPUs")
def test_parallel_sweep_reports_a_failed_step_and_runs_the_rest(tmp_path, capsys):
    out = tmp_path / "failing"
    text = f"""
out = "{out}"
tasks = ["Walker2d-v5"]

[dataset]
size = 2000
num_envs = 2

[[runs]]
algorithms = ["gpdp"]
seeds = [0, 1]
steps = 40
updates_per_dispatch = 20
checkpoint_every = 20
log_every = 20
options = {{hidden = [16, 16], batch_size = 32, gp_points = 50, gp_max_iter = 5, num_action_samples = 2}}

[[runs]]
name = "broken"
algorithms = ["gpdp"]
seeds = [0]
steps = 40
updates_per_dispatch = 20
checkpoint_every = 20
log_every = 20
options = {{hidden = [16, 16], batch_size = 32, gp_episodes = 100000}}

[report]
tables = false
"""
    f = tmp_path / "failing.toml"
    f.write_text(text)
    assert main(["sweep", str(f), "--jobs", "2"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gpdp: error: 1 of 4 sweep steps failed, the first: Walker2d-v5 "
                                               "broken-seed0: --gp-episodes 100000 is more than the dataset's"), err
    assert "failed Walker2d-v5 broken-seed0" in captured.out
    assert all((out / "walker2d-v5" / "runs" / f"gpdp-seed{s}" / "agent.json").exists() for s in (0, 1))
    assert not (out / "walker2d-v5" / "runs" / "broken-seed0" / "agent.json").exists()


def test_ray_tasks_get_the_single_core_settings_of_jobs_workers_and_no_gpu_preallocation(tmp_path):
    from gpdp.sweep import ray_task_env
    from gpdp.xla import SINGLE_THREAD_MATMUL

    sweep = parse_sweep(TINY.format(out=tmp_path / "o").replace("[[runs]]", "[[runs]]\nnum_gpus = 0.5"), Path("s.toml"))
    run = next(s for s in sweep.steps if isinstance(s, RunStep))
    env = ray_task_env(run, {"JAX_PLATFORMS": "cpu"})
    assert SINGLE_THREAD_MATMUL in env["XLA_FLAGS"] and env["GPDP_AMX_THREADS"] == "1"
    assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false" and env["JAX_PLATFORMS"] == "cpu"
    wide = ray_task_env(dataclasses_replace(run, num_cpus=4, num_gpus=1), {})
    assert "XLA_FLAGS" not in wide and "XLA_PYTHON_CLIENT_PREALLOCATE" not in wide
    assert ray_task_env(run, {"GPDP_AMX_THREADS": "2"})["GPDP_AMX_THREADS"] == "2"  # the user's setting wins


def dataclasses_replace(obj, **changes):
    import dataclasses

    return dataclasses.replace(obj, **changes)
