"""The plan of a sweep (gpdp.sweep.plan): the rough work left in each step and its longest chain, the order
`--jobs` starts the steps in, and the scheduler of gpdp.sweep.local following it."""

import json

import pytest
from conftest import make_dataset

import gpdp.sweep.local as sweep_local
from gpdp.cli import main
from gpdp.sweep import chain_seconds, load_sweep, priorities, remaining_seconds, start_order


def started_in_one_slot(sweep, monkeypatch) -> list[str]:
    """The steps gpdp.sweep.local's scheduler starts, in order, with one slot and processes that end at once."""
    started = []

    class Done:
        def poll(self):
            return 0

    def start(sweep_, step, slot, cores):
        started.append(step.name)
        return sweep_local._Job(step, slot, Done(), None, None)

    monkeypatch.setattr(sweep_local, "_start_job", start)
    monkeypatch.setattr(sweep_local, "_job_result",
                        lambda job: ("done", {"name": job.step.name, "skipped": False, "seconds": 0.0}))
    sweep_local.run_parallel(sweep, 1, log=lambda *a: None, poll_s=0)
    return started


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
    # each step is ready by its turn here: its behaviour agent or dataset has ended
    assert started_in_one_slot(sweep, monkeypatch) == order


def test_a_lower_priority_waits_for_the_ready_steps_of_a_higher_one(tmp_path, capsys, monkeypatch):
    """`[[runs]] priority`: a D-QL run set to -1 starts after the GPDP runs however long its chain, a dataset
    that only such runs need waits with them, and one that a run of priority 0 needs does not; `--dry-run`
    lists the order with each priority, and a priority that is not an integer is refused, naming the key."""
    out = tmp_path / "o"
    text = f'out = "{out}"\ntasks = ["a", "b", "c"]\n'
    text += "".join(f'[task.{t}]\nenv = "Walker2d-v5"\nbehaviour = {{ agent = "Walker2d-v5" }}\n' for t in "abc")
    text += '[[runs]]\nalgorithms = ["gpdp"]\ntasks = ["a", "b"]\nseeds = [0]\nsteps = 1000\n'
    text += '[[runs]]\nalgorithms = ["dql"]\ntasks = ["a", "c"]\nseeds = [0]\nsteps = 100000\npriority = -1\n'
    f = tmp_path / "s.toml"
    f.write_text(text)
    sweep = load_sweep(f)
    order = [s.name for s in start_order(list(sweep.steps))]
    assert order == ["a dataset", "b dataset", "a gpdp-seed0", "b gpdp-seed0", "c dataset", "a dql-seed0",
                     "c dql-seed0"], order
    assert priorities(list(sweep.steps)) == {"a dataset": 0, "b dataset": 0, "c dataset": -1, "a gpdp-seed0": 0,
                                             "b gpdp-seed0": 0, "a dql-seed0": -1, "c dql-seed0": -1}
    plain = [s.name for s in sorted(sweep.steps, key=lambda s: -chain_seconds(list(sweep.steps))[s.name])]
    assert plain.index("a dql-seed0") < plain.index("a gpdp-seed0")  # without the priority D-QL's chain goes first
    assert main(["sweep", str(f), "--dry-run"]) == 0
    listed = capsys.readouterr().out.split("a higher priority before a lower one")[1].splitlines()[1:]
    assert [line.split(":")[0].strip() for line in listed] == order
    assert listed[-1].endswith("priority -1") and listed[0].endswith("priority 0")
    assert started_in_one_slot(sweep, monkeypatch) == order
    f.write_text(text.replace("priority = -1", 'priority = "last"'))
    assert main(["sweep", str(f), "--dry-run"]) == 2
    assert "s.toml: [runs][1] priority: 'last' is not an integer" in capsys.readouterr().err


def test_dry_run_warns_before_remaking_the_dataset_of_a_run_that_last_ran_on_another_cpu_type(tmp_path, capsys,
                                                                                             monkeypatch):
    """A run whose dataset is gone (a fresh clone) and whose history names another CPU type than this one: the
    sweep would spend minutes making its dataset again before the resume could refuse it, so `--dry-run` names
    it, and a run last on this CPU type or without a checkpoint is not named. Two EPYCs with the same matmul
    route and model name differ only in their CPU ids, which the warning names."""
    import gpdp.checkpoint as ckpt

    out = tmp_path / "o"
    f = tmp_path / "s.toml"
    f.write_text(f'out = "{out}"\ntasks = ["a", "b", "c"]\n'
                 + "".join(f'[task.{t}]\nenv = "Walker2d-v5"\nbehaviour = {{ agent = "Walker2d-v5" }}\n' for t in "abc")
                 + '[[runs]]\nalgorithms = ["gpdp"]\nseeds = [0]\nsteps = 1000\n')
    here = {"cpus": 2, "processor": "x86_64", "cpu_model": "AMD EPYC", "cpu_id": "AuthenticAMD family 25 model 17",
            "instruction_set": "AVX-512, float32"}
    monkeypatch.setattr(ckpt, "machine", lambda: here)
    for task, isa in (("a", "AVX2 + FMA, float32 (no AVX-512, no AMX)"), ("b", here["instruction_set"])):
        run = out / task / "runs" / "gpdp-seed0"
        run.mkdir(parents=True)
        (run / "loop.json").write_text(json.dumps({"step": 500}))
        machine = {k: v for k, v in here.items() if k != "cpu_id"} | {"instruction_set": isa}  # an older record
        (run / "history.json").write_text(json.dumps({"started": {"machine": machine}, "resumed": []}))
    run = out / "c" / "runs" / "gpdp-seed0"
    run.mkdir(parents=True)
    (run / "loop.json").write_text(json.dumps({"step": 500}))
    zen5 = here | {"cpu_id": "AuthenticAMD family 26 model 2"}
    (run / "history.json").write_text(json.dumps({"started": {"machine": here}, "resumed": [{"machine": zen5}]}))
    assert main(["sweep", str(f), "--dry-run"]) == 0
    warnings = [line for line in capsys.readouterr().out.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 2 and warnings[0].startswith("warning: a gpdp-seed0 last ran on AMD EPYC, AVX2 + FMA")
    assert all("continue it on the CPU type that made its dataset" in w for w in warnings)
    assert warnings[1].startswith("warning: c gpdp-seed0 last ran on AMD EPYC AuthenticAMD family 26 model 2, "
                                  "AVX-512, float32, this machine is AMD EPYC AuthenticAMD family 25 model 17, ")
    for task in "ac":
        make_dataset(env_id="Walker2d-v5").save(out / task / "dataset.npz")  # nothing is remade, resume decides
    assert main(["sweep", str(f), "--dry-run"]) == 0
    assert "warning:" not in capsys.readouterr().out
