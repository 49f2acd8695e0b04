"""`gpdp sweep` files read and validated (gpdp.sweep.parse): every problem is one error naming the key, found
before anything trains; the expansion into stable run folders and their dependencies; the committed campaigns'
files, listed with --dry-run."""

from pathlib import Path

import pytest
from test_sweep import TINY, write_sweep

from gpdp.cli import main
from gpdp.errors import GPDPError
from gpdp.sweep import RunStep, load_sweep, parse_sweep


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


def test_bad_values_at_dry_run_are_one_error_line_and_write_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    for text, said in ((TINY.replace("steps = 1000\n", "steps = 30\n"), "30 is not a multiple of updates_per_dispatch"),
                       (TINY.replace("gp_points = 50", 'gp_points = "many"'), "gp_points: expected int, got 'many'"),
                       # the behaviour agent's SACConfig, built as its step builds it (this passed, and failed
                       # only when the step trained)
                       (TINY.replace("config = {{hidden = [16, 16], batch_size = 32}}",
                                     "config = {{hidden = [16, 16], batch_size = 32, learning_rate = -3}}"),
                        "[behaviour][config]: learning_rate must be a positive number, got -3"),
                       (TINY.replace("config = {{hidden = [16, 16], batch_size = 32}}",
                                     "config = {{hidden = [16, 16], batch_size = 32, polyak = 2.0}}"),
                        "[behaviour][config]: polyak must be in (0, 1], got 2.0")):
        f = write_sweep(tmp_path, out, text)
        assert main(["sweep", str(f), "--dry-run"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gpdp: error: ") and said in err[0], err
    assert not out.exists()


def test_the_two_paper_scale_sweeps_differ_only_in_their_folders(capsys, monkeypatch):
    """Both pairs of 2e6 runs (one per CPU type's datasets) have the same datasets' recipe and the same GPDP runs;
    the second adds D-QL on authors-sac0 (issue 46, item 4), to 2e6 as well, after the GPDP runs."""
    from dataclasses import asdict
    root = Path(__file__).parents[1]
    monkeypatch.chdir(root)
    first, second = "results/walker2d-v5-paper-scale", "results/walker2d-v5-paper-scale/avx512"
    for folder in (first, second):
        assert main(["sweep", f"{folder}/sweep.toml", "--dry-run"]) == 0
        text = capsys.readouterr().out
        trains = [line.strip() for line in text.splitlines() if line.strip().startswith("gpdp train ")]
        assert [t.split("--out ")[1].split()[0] for t in trains] == [
            f"{folder}/authors-sac0/runs/gpdp-seed0", f"{folder}/ours-sac0/runs/gpdp-seed0"] + (
            [f"{folder}/authors-sac0/runs/dql-seed0"] if folder == second else [])
        assert all("--steps 2000000 " in t and "--snapshot-every 100000" in t and "--resume" in t for t in trains)
        assert [t.split()[2] for t in trains] == ["gpdp", "gpdp"] + (["dql"] if folder == second else [])

    def settings(folder: str) -> list[dict]:
        steps = load_sweep(root / folder / "sweep.toml").steps
        return [{k: str(v).replace(f"{root}/", "").replace(f"{folder}/", "") for k, v in asdict(s).items()}
                for s in steps]

    a, b = settings(first), settings(second)
    dql = [s for s in b if s.get("algorithm") == "dql"]
    assert len(dql) == 1 and dql[0]["priority"] == "-1" and dql[0]["task"] == "authors-sac0"
    recipe_dql = [s for s in load_sweep(root / "results/walker2d-v5-recipes/sweep.toml").steps
                  if getattr(s, "algorithm", None) == "dql" and s.task == "authors-sac0"]
    assert len(recipe_dql) == 1 and dql[0]["config"] == str(recipe_dql[0].config)  # its first 100k are that run's
    assert dql[0]["updates_per_dispatch"] == str(recipe_dql[0].updates_per_dispatch)
    b = [s for s in b if s.get("algorithm") != "dql"]
    assert a == b and len(a) >= 4
    assert {s["policy"] for s in a if "policy" in s} == {"src/gpdp/assets/Walker2d-v5/sac-authors", "Walker2d-v5"}


def test_dry_run_names_a_missing_behaviour_agent_as_the_run_would(tmp_path, capsys):
    """--dry-run listed a plan whose first step could not start (the run itself refused it at once)."""
    f = tmp_path / "sweep.toml"
    f.write_text(f'tasks = ["a"]\n[task.a]\nenv = "Walker2d-v5"\nout = "{tmp_path / "out"}"\n'
                 f'behaviour = {{agent = "{tmp_path / "no-agent"}"}}\n'
                 '[[runs]]\nalgorithms = ["gpdp"]\nseeds = [0]\nsteps = 10\n')
    assert main(["sweep", str(f), "--dry-run"]) == 2
    captured = capsys.readouterr()
    assert "a dataset [to run]" in captured.out  # the plan first
    assert captured.err.strip().splitlines() == [
        f"gpdp: error: a: the behaviour agent {tmp_path / 'no-agent'} is not a SAC checkpoint folder (no "
        "policy.json); train it first or set behaviour agent = 'train'"]
    assert not (tmp_path / "out").exists()
