"""The plan of a sweep (gpdp.sweep.plan): the rough work left in each step and its longest chain, the order
`--jobs` starts the steps in, and the scheduler of gpdp.sweep.local following it."""

import json

import pytest

import gpdp.sweep.local as sweep_local
from gpdp.cli import main
from gpdp.sweep import chain_seconds, load_sweep, remaining_seconds, start_order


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
        return sweep_local._Job(step, slot, Done(), None, None)

    monkeypatch.setattr(sweep_local, "_start_job", start)
    monkeypatch.setattr(sweep_local, "_job_result",
                        lambda job: ("done", {"name": job.step.name, "skipped": False, "seconds": 0.0}))
    sweep_local.run_parallel(sweep, 1, log=lambda *a: None, poll_s=0)
    assert started == order  # each step is ready by its turn here: its behaviour agent or dataset has ended
