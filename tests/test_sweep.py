"""`gpdp sweep` running its steps (gpdp.sweep.execute, .local, .ray_executor, .tables, .command): a local sweep
of 2 tasks x 2 seeds that a second call skips entirely, and the same sweep on a local Ray cluster with one worker
killed mid-run, which must end with the same parameters, run for run; the same with `--jobs 2` (steps in
parallel processes) stopped by SIGTERM and resumed; a failed step among parallel ones. These tests share one
trained sweep (the module fixture), so they stay in one file; the file's validation and expansion are tested in
test_sweep_parse.py and the order `--jobs` starts the steps in test_sweep_plan.py, both with TINY and
write_sweep from here."""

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

from gpdp.checkpoint import load_params, params_hash
from gpdp.cli import main, run_command
from gpdp.data import OfflineDataset
from gpdp.sweep import RunStep, parse_sweep, sweep_main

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
def test_a_stopped_ray_driver_lets_its_tasks_checkpoint_before_it_exits(tmp_path):
    """SIGTERM to `gpdp sweep --ray auto` (its own local cluster): the driver cancels its tasks without force, so
    each running step finishes its dispatch and writes its checkpoint before the driver exits 143; the sweep
    called again resumes it and ends with the parameters of the one-at-a-time sweep. (SIGTERM, not Ctrl-C's
    SIGINT, which is handled alike: a background shell, as CI's, starts its children with SIGINT ignored.)"""
    # one task, one seed, 100000 updates: the tiny sweep's 1000 updates take about a second from the compilation
    # cache, less than the cancel takes to reach a Ray task, so its run could end before any stop reached it (with
    # 5000 and with 20000 updates it did in fresh-clone runs, where the compilation cache makes the tiny run
    # fast and the cancel took longer than its remaining updates). No
    # periodic checkpoint before the end (checkpoint_every = steps) and a progress row every dispatch: a run's
    # checkpoint can then only come from the stop.
    text = (TINY.replace('tasks = ["Walker2d-v5", "Hopper-v5"]', 'tasks = ["Walker2d-v5"]')
            .replace("seeds = [0, 1]\nsteps = 1000", "seeds = [0]\nsteps = 100000")
            .replace("checkpoint_every = 20\nlog_every = 100", "checkpoint_every = 100000\nlog_every = 20")
            .replace("curves = false", "curves = false\ntables = false"))
    assert "steps = 100000" in text and "checkpoint_every = 100000" in text and "Hopper" not in text
    reference = sweep_main(write_sweep(tmp_path, tmp_path / "one-at-a-time", text), run_command, quiet=True)
    assert len(reference["records"]) == 3 and not any(r["skipped"] for r in reference["records"])
    out = tmp_path / "ray-stop"
    f = write_sweep(tmp_path, out, text)
    proc = subprocess.Popen([sys.executable, "-m", "gpdp.cli", "sweep", str(f), "--ray", "auto"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run, t0 = out / "walker2d-v5" / "runs" / "gpdp-seed0", time.time()
    progress = run / "progress.csv"

    def trained() -> int:
        rows = progress.read_text().splitlines() if progress.exists() else []
        return int(rows[-1].split(",")[0]) if len(rows) >= 2 and rows[-1].split(",")[0].isdigit() else 0

    while trained() == 0 and time.time() - t0 < 600 and proc.poll() is None:
        time.sleep(0.02)
    at_stop = trained()
    # far from the end: the run's remaining 99000 updates take many seconds, the cancel a fraction of one
    assert 0 < at_stop <= 1000, f"the run did not start, or was found late (at {at_stop}; exit {proc.poll()})"
    assert not (run / "loop.json").exists()
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr[-3000:]
    assert stderr.strip().splitlines()[-1].startswith("gpdp: interrupted: the sweep interrupted by SIGTERM"), stderr
    assert "asking the 1 unfinished Ray tasks to stop at their next checkpoint" in stdout, stdout
    assert not (run / "agent.json").exists(), "the stopped run reached its end"
    kept = json.loads((run / "loop.json").read_text())["step"]
    assert at_stop <= kept < 100000 and kept % 20 == 0, f"the stop's checkpoint is at {kept}"
    res = sweep_main(f, run_command, quiet=True)
    assert json.loads((run / "history.json").read_text())["resumed"]
    assert [r["skipped"] for r in res["records"]] == [True, True, False]
    assert hashes(out) == hashes(tmp_path / "one-at-a-time")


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
    assert env["OPENBLAS_THREAD_TIMEOUT"] == "4"  # the short BLAS wait of every gpdp command (gpdp/blas.py)
    wide = ray_task_env(dataclasses_replace(run, num_cpus=4, num_gpus=1), {})
    assert "XLA_FLAGS" not in wide and "XLA_PYTHON_CLIENT_PREALLOCATE" not in wide
    assert wide["OPENBLAS_THREAD_TIMEOUT"] == "4"
    assert ray_task_env(run, {"OPENBLAS_THREAD_TIMEOUT": "12"})["OPENBLAS_THREAD_TIMEOUT"] == "12"
    assert ray_task_env(run, {"GPDP_AMX_THREADS": "2"})["GPDP_AMX_THREADS"] == "2"  # the user's setting wins


def dataclasses_replace(obj, **changes):
    import dataclasses

    return dataclasses.replace(obj, **changes)
