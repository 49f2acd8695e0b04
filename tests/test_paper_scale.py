"""experiments/paper_scale.py: the paper-scale campaign's learning curve, model selections and claim (1).

A tiny GPDP run with two snapshots and its final agent is evaluated for real (two episodes per condition): the
records, their reuse on a rerun and their agreement with `gpdp reproduce`'s learning curves. Made-up records of
30 episodes, whose numbers are chosen so that every selection, claim and the sentence can be checked by hand,
test the statistics."""

import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import make_dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import paper_scale  # noqa: E402

from gpdp.evaluation import episode_seed  # noqa: E402

SEEDS = [episode_seed(n) for n in range(30)]
WINDOW = [301, 400]


def sweep_file(tmp_path: Path, folders: dict[str, Path], steps: int) -> Path:
    lines = ["tasks = [" + ", ".join(f'"{t}"' for t in folders) + "]"]
    for t, f in folders.items():
        lines += [f'[task."{t}"]', 'env = "Walker2d-v5"', f'out = "{f}"']
    lines += ["[[runs]]", 'algorithms = ["gpdp"]', "seeds = [0]", f"steps = {steps}"]
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("\n".join(lines) + "\n")
    return sweep


# ---------------------------------------------------------------------------------------------------
# A real tiny run


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A task folder with its dataset and a GPDP run's two snapshots, written by the training's own snapshot
    saver (networks at two initialisations: the script evaluates what a snapshot holds, however trained)."""
    import jax

    from gpdp.agents.base import snapshot_saver
    from gpdp.agents.gpdp import GPDP, GPDPConfig, acting_params

    root = tmp_path_factory.mktemp("paper-scale")
    folder = root / "tiny-sac0"
    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    folder.mkdir()
    ds.save(folder / "dataset.npz")
    cfg = GPDPConfig(hidden=(16, 16, 16), gp_points=30, num_action_samples=4, gp_max_iter=20)
    agent = GPDP(cfg, 17, 6)
    save = snapshot_saver("gpdp", agent.config, ds, folder / "runs" / "gpdp-seed0", 0, None, acting_params)
    init = jax.jit(agent.init)  # one compilation instead of every layer's eagerly
    for step in (100, 200):
        save(init(jax.random.PRNGKey(step)), step)
    return root, folder, sweep_file(root, {"tiny-sac0": folder}, 400), ds


def test_every_snapshot_gets_a_compact_record_reused_on_rerun(tiny_run, capsys):
    root, folder, sweep, ds = tiny_run
    argv = ["--sweep", str(sweep), "--recipes", str(root / "no-recipes"), "--episodes", "2"]
    assert paper_scale.main(argv) == 0
    names = sorted(p.name for p in (folder / "curve").iterdir())
    assert names == [f"{p}-{k}.json" for p in ("step-0000100", "step-0000200") for k in ("diffusion", "gpdp")]
    for name in ("step-0000100", "step-0000200"):  # the guidance was fitted into each snapshot
        assert (folder / "runs" / "gpdp-seed0" / "snapshots" / name / "guidance.npz").exists()
    rec = json.loads((folder / "curve" / "step-0000100-gpdp.json").read_text())
    assert rec["algorithm"] == "GPDP" and rec["updates"] == 100 and rec["sampler"]["guided"]
    u = json.loads((folder / "curve" / "step-0000100-diffusion.json").read_text())
    assert u["algorithm"] == "Diffusion (no guidance)" and not u["sampler"]["guided"]
    text = (folder / "curve" / "step-0000100-gpdp.json").read_text()
    assert "rewards" not in text and "trace" not in text  # no per-step rewards, no traces file beside it
    assert not list((folder / "curve").glob("*.npz"))
    for c in ("normal", "shifted"):
        eps = rec["conditions"][c]["episodes"]
        assert [e["seed"] for e in eps] == SEEDS[:2] and all({"return", "length"} <= set(e) for e in eps)
    assert all(e["phases"]["window"] == WINDOW and "walks_again" in e["phases"]
               for e in rec["conditions"]["shifted"]["episodes"])
    assert "phases" not in rec["conditions"]["normal"]["episodes"][0]
    res = json.loads((root / "results.json").read_text())
    t = res["tasks"][0]
    assert [p["updates"] for p in t["points"]] == [100, 200] and not t["points"][-1]["final"]
    assert "(a) the final agent (400 updates): not reached yet: latest snapshot 200" in (root / "table.md").read_text()
    assert (root / "fig_tiny-sac0.png").stat().st_size > 1000
    assert res["episodes"] == 2 and res["git_commit"] and res["machine"]["cpus"]
    # a rerun evaluates nothing: every record matches its agent files, episodes and settings
    mtimes = {p.name: p.stat().st_mtime_ns for p in (folder / "curve").iterdir()}
    capsys.readouterr()
    assert paper_scale.main(argv) == 0
    assert "0 record(s) written, 4 kept" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in (folder / "curve").iterdir()} == mtimes


def test_the_records_have_the_learning_curves_evaluation_key(tiny_run, tmp_path):
    """`gpdp reproduce`'s learning curves take a record of this script, put in their cache, as their own
    evaluation of that snapshot: the same agent files, guidance, episodes, episode seeds and sampler settings."""
    import shutil

    from gpdp.agents.gpdp import GPDPConfig
    from gpdp.profiles import sampler_options
    from gpdp.reproduce import learning_curves

    root, folder, sweep, ds = tiny_run
    if not (folder / "curve" / "step-0000200-gpdp.json").exists():
        paper_scale.main(["--sweep", str(sweep), "--recipes", str(root / "none"), "--episodes", "2"])
    runs = tmp_path / "runs" / "gpdp-seed0" / "snapshots"
    runs.mkdir(parents=True)
    (runs / "step-0000200").symlink_to(folder / "runs" / "gpdp-seed0" / "snapshots" / "step-0000200")
    cache = tmp_path / "cache"
    cache.mkdir()
    for policy, tag in (("gpdp", "gpdp"), ("diffusion", "diffusion")):
        shutil.copy(folder / "curve" / f"step-0000200-{policy}.json", cache / f"gpdp-seed0-{tag}-step-0000200.json")
    logs = []
    pts = learning_curves(tmp_path / "runs", ds, "Walker2d-v5", 2, "protocol", cache, False, logs.append,
                          sampler_options("recommended", GPDPConfig))
    assert logs == [] and [p["algorithm"] for p in pts] == ["GPDP", "Diffusion (no guidance)"]  # nothing evaluated
    assert [p["point"] for p in pts] == ["step-0000200"] * 2


# ---------------------------------------------------------------------------------------------------
# Made-up records: 30 episodes, numbers chosen by hand


def condition(first10: float, other20: float, walks: int = 0, shifted: bool = False) -> dict:
    returns = [first10] * 10 + [other20] * 20
    eps = []
    for i, (s, r) in enumerate(zip(SEEDS, returns, strict=True)):
        e = {"seed": s, "return": r, "length": 1000}
        if shifted:
            e["phases"] = {"window": WINDOW, "before": 1000.0, "during": 300.0, "after": r - 1300.0,
                           "walks_again": i < walks}
        eps.append(e)
    return {"average": float(np.mean(returns)), "episodes": eps}


def point(folder: Path, updates: int, policy: str, normal: float, shifted: tuple[float, float], walks: int = 0,
          final: bool = False, params_hash: str = "p", guidance: str = "g", msgpack: str = "m",
          machine: dict | None = None) -> None:
    name = "final" if final else f"step-{updates:07d}"
    rec = {"kind": "gpdp-paper-scale-point", "task": folder.name, "point": name, "updates": updates, "final": final,
           "algorithm": paper_scale.NAMES[policy], "policy": policy, "source": f"{folder}/snap/{name}",
           "params_hash": params_hash, "dataset_hash": "d", "header_machine": {"cpus": 2, "cpu_model": "CPU A"},
           "guidance_arrays_sha256": guidance,
           "evaluated": {"git_commit": "abc1234", "machine": machine or {"cpus": 2, "cpu_model": "CPU B"},
                         "seconds": 60.0},
           "conditions": {"normal": condition(normal, normal), "shifted": condition(*shifted, walks, shifted=True)},
           "evaluated_on": {"agent_files": {"agent.msgpack": msgpack}}}
    (folder / "curve").mkdir(parents=True, exist_ok=True)
    (folder / "curve" / f"{name}-{policy}.json").write_text(json.dumps(rec))


def recipe(recipes: Path, label: str, params_hash: str = "p", msgpack: bytes = b"weights") -> None:
    """The recipe campaign's record: SAC-S 1200 on every shifted episode, SAC-D 2500 on the first 10 and 1000 on
    the others (1500 over 30), D-QL 1400; its GPDP 4000 / 1600, unguided 4000 / 2000."""
    shifted = {"SAC-S": (1200.0, 1200.0), "SAC-D": (2500.0, 1000.0), "D-QL": (1400.0, 1400.0),
               "GPDP": (1600.0, 1600.0), "Diffusion (no guidance)": (2000.0, 2000.0)}
    records = {a: [{"algorithm": a, "conditions": {"normal": condition(4000.0, 4000.0),
                                                   "shifted": condition(*s, walks=3, shifted=True)}}]
               for a, s in shifted.items()}
    d = recipes / label
    (d / "runs" / "gpdp-seed0").mkdir(parents=True)
    (d / "results.json").write_text(json.dumps({"kind": "gpdp-reproduce", "git_commit": "e4be24a",
                                                "machine": {"cpus": 2}, "records": records}))
    (d / "runs" / "gpdp-seed0" / "agent.json").write_text(json.dumps(
        {"params_hash": params_hash, "dataset_hash": "d", "trained_steps": 100_000,
         "provenance": {"machine": {"cpus": 2, "cpu_model": "CPU C", "instruction_set": "AVX-512, float32"}}}))
    (d / "runs" / "gpdp-seed0" / "agent.msgpack").write_bytes(msgpack)


def made_up(tmp_path: Path, updates=(100_000, 200_000, 300_000), **kw) -> tuple[Path, Path]:
    """GPDP shifted per (first 10, other 20): 100k (1000, 2000), 200k (3000, 1000), 300k (2000, 1500); normal
    4000, 4100, 4500. The unguided networks: 2000, 1500, 1000 on every shifted episode."""
    folder = tmp_path / "task-sac0"
    gpdp = {100_000: (4000.0, (1000.0, 2000.0), 5), 200_000: (4100.0, (3000.0, 1000.0), 8),
            300_000: (4500.0, (2000.0, 1500.0), 12)}
    unguided = {100_000: 2000.0, 200_000: 1500.0, 300_000: 1000.0}
    for n in updates:
        point(folder, n, "gpdp", *gpdp[n], **kw)
        point(folder, n, "diffusion", 4000.0, (unguided[n], unguided[n]), 2)
    recipe(tmp_path / "recipes", folder.name, msgpack=b"weights")
    return folder, sweep_file(tmp_path, {folder.name: folder}, 2_000_000)


def summary(tmp_path, folder, sweep) -> dict:
    assert paper_scale.main(["--sweep", str(sweep), "--recipes", str(tmp_path / "recipes"), "--summary-only"]) == 0
    return json.loads((sweep.parent / "results.json").read_text())["tasks"][0]


def test_selection_on_the_first_10_episodes_is_reported_on_the_other_20(tmp_path):
    folder, sweep = made_up(tmp_path)
    t = summary(tmp_path, folder, sweep)
    c = t["selections"]["best_shifted_first10"]
    # 200k has the best average on episodes 0-9 (3000) although its 30-episode average (1666.7) ties 100k's
    assert c["updates"] == 200_000 and c["selection_seeds"] == SEEDS[:10] and c["report_seeds"] == SEEDS[10:]
    assert c["selected_on_first10"] == 3000.0 and c["same_episodes_paper_practice"] == 3000.0
    assert c["reported_on_other"] == 1000.0 and c["reported_on_other_ci95"] == [1000.0, 1000.0]
    b = t["selections"]["best_normal"]
    assert b["updates"] == 300_000 and b["normal"] == 4500.0 and b["shifted"] == pytest.approx(5000 / 3)
    assert t["selections"]["final"] == {"point": None, "not_reached": True, "latest_snapshot": 300_000}
    md = (sweep.parent / "table.md").read_text()
    assert "(a) the final agent (2,000,000 updates): not reached yet: latest snapshot 300,000" in md
    assert "the paper's practice (selected and reported on the same episodes): 3000.0 on episodes 0-9" in md
    assert "its shifted average on the other 20 (episodes 10-29, disjoint from the selection): 1000.0" in md
    assert "| 200,000 | 4100.0 [4100, 4100] | 1666.7 [" in md and "| 8/30 / 2/30 |" in md


def test_a_curve_evaluated_on_two_cpu_types_says_which_points_each_evaluated(tmp_path):
    """Two EPYCs with the same model name and matmul route, told apart by their CPU ids: the 300k point (both its
    policies) was evaluated on the second, and the table names the stretches; one CPU type writes no such line."""
    folder, sweep = made_up(tmp_path)
    md = (summary(tmp_path, folder, sweep), (sweep.parent / "table.md").read_text())[1]
    assert "more than one CPU type" not in md
    zen5 = {"cpus": 2, "cpu_model": "AMD EPYC", "instruction_set": "AVX-512, float32",
            "cpu_id": "AuthenticAMD family 26 model 2 stepping 1"}
    point(folder, 300_000, "gpdp", 4500.0, (2000.0, 1500.0), 12, machine=zen5)
    point(folder, 300_000, "diffusion", 4000.0, (1000.0, 1000.0), 2, machine=zen5)
    t = summary(tmp_path, folder, sweep)
    z = "2 CPUs, AMD EPYC (AVX-512, float32) AuthenticAMD family 26 model 2 stepping 1"
    assert t["evaluated_on"] == [{"cpus": ["2 CPUs, CPU B"], "first": 100_000, "last": 200_000},
                                 {"cpus": [z], "first": 300_000, "last": 300_000}]
    md = (sweep.parent / "table.md").read_text()
    assert (f"These points were evaluated on more than one CPU type: 100,000-200,000 on 2 CPUs, CPU B; 300,000 on "
            f"{z}.") in md
    assert z in t["evaluated_on_machines"]


def test_claim_1_against_the_recipe_baselines_on_the_same_episodes(tmp_path):
    folder, sweep = made_up(tmp_path)
    claims = {c["where"].split(" (")[0]: c for c in summary(tmp_path, folder, sweep)["claims"]}
    latest = claims["the latest point"]  # 1666.7 against 1200 / 1500 / 1400
    assert latest["holds"] and latest["best_baseline"] == "SAC-D" and latest["baselines"]["SAC-D"] == 1500.0
    assert claims["(b) the snapshot with the best normal average"]["holds"]
    # on episodes 10-29 GPDP's 1000 is not above SAC-D's 1000 there (nor D-QL's 1400)
    disjoint = claims["(c) the snapshot with the best shifted average on episodes 0-9"]
    assert disjoint["holds"] is False and disjoint["gpdp"] == 1000.0
    assert disjoint["baselines"] == {"SAC-S": 1200.0, "SAC-D": 1000.0, "D-QL": 1400.0}
    # on episodes 0-9, as the paper selects and reports, GPDP's 3000 beats SAC-D's 2500 there
    paper = claims["(c) the same snapshot, the paper's practice: selected and reported on episodes 0-9"]
    assert paper["holds"] and paper["baselines"]["SAC-D"] == 2500.0
    md = (sweep.parent / "table.md").read_text()
    assert "- DOES NOT HOLD, (c) the snapshot with the best shifted average on episodes 0-9 (200,000 updates)" in md


def test_the_sentence_on_training_length_is_made_from_the_numbers(tmp_path):
    folder, sweep = made_up(tmp_path)
    t = summary(tmp_path, folder, sweep)
    s = t["sentence"]
    # unguided 2000 -> 1000 on every episode: falls; GPDP +1000 on 10 episodes and -500 on 20: no change
    assert t["training_length"]["unguided"]["verdict"] == "falls"
    assert t["training_length"]["gpdp"]["verdict"] == "no change"
    assert t["training_length"]["gpdp"]["difference"] == pytest.approx(0.0)
    assert s.startswith("task-sac0: from 100,000 to 300,000 updates the unguided networks' shifted average falls "
                        "(2000 [2000, 2000] -> 1000 [1000, 1000], paired difference -1000 [-1000, -1000]")
    assert "and GPDP's holds" in s and "the guidance keeps GPDP from it" in s
    assert s.endswith("so far (300,000 of 2,000,000 updates).")
    assert "Training length: " + s in (sweep.parent / "table.md").read_text()


def test_two_snapshots_are_too_early_to_tell(tmp_path):
    folder, sweep = made_up(tmp_path, updates=(100_000, 200_000))
    t = summary(tmp_path, folder, sweep)
    assert t["sentence"] == ("task-sac0: too early to tell: 2 snapshots evaluated (up to 200,000 updates), the trend "
                             "needs at least 3.")
    assert t["training_length"]["verdict"] == "too early to tell"


def test_the_free_check_reports_what_it_measures(tmp_path):
    import hashlib

    folder, sweep = made_up(tmp_path, msgpack=hashlib.sha256(b"weights").hexdigest())
    fc = summary(tmp_path, folder, sweep)["free_check"]
    assert fc["params_hash"]["identical"] and fc["agent_msgpack_sha256"]["identical"]
    assert fc["guidance_arrays_sha256"] == {"snapshot": "g", "recipe": None, "identical": False,
                                            "about": "every array of guidance.npz but its fit time"}
    e = fc["evaluations"]["GPDP"]
    assert e["shifted"]["snapshot"] == pytest.approx(5000 / 3) and e["shifted"]["recipe"] == 1600.0
    assert e["normal"]["difference"] == 0.0 and e["normal"]["identical_episodes"] == 30
    assert e["shifted"]["identical_episodes"] == 0 and e["walks_again"] == {"snapshot": 5, "recipe": 3}
    md = (sweep.parent / "table.md").read_text()
    assert "- acting parameters (`params_hash`): identical (p / p); agent.msgpack bytes identical" in md
    assert "GPDP, this snapshot vs the recipe table: normal 4000.0 vs 4000.0 (+0.0; 30/30 episodes" in md
    # other parameters: said so, with the same comparison of the evaluations
    point(folder, 100_000, "gpdp", 4000.0, (1000.0, 2000.0), 5, params_hash="q")
    fc = summary(tmp_path, folder, sweep)["free_check"]
    assert not fc["params_hash"]["identical"] and fc["evaluations"]["GPDP"]["shifted"]["difference"] == \
        pytest.approx(5000 / 3 - 1600)
    assert "- acting parameters (`params_hash`): different (q / p)" in (sweep.parent / "table.md").read_text()


def test_the_final_agent_is_selection_a_and_its_claim(tmp_path):
    folder, sweep = made_up(tmp_path)
    point(folder, 2_000_000, "gpdp", 4200.0, (1000.0, 1000.0), 1, final=True)
    t = summary(tmp_path, folder, sweep)
    a = t["selections"]["final"]
    assert a["updates"] == 2_000_000 and a["shifted"] == 1000.0
    assert a["claim1"]["holds"] is False and a["claim1"]["where"] == "(a) the final agent (2,000,000 updates)"
    assert "(a) the final agent (2,000,000 updates): normal 4200.0" in (sweep.parent / "table.md").read_text()


def _snapshot_files(folder: Path, updates: int, tag: bytes) -> dict:
    """A made-up snapshot on disk, its record pointing at its files' SHA-256 as a real evaluation's does."""
    import hashlib

    snap = folder / "runs" / "gpdp-seed0" / "snapshots" / f"step-{updates:07d}"
    snap.mkdir(parents=True, exist_ok=True)
    for name in paper_scale.KEPT_FILES:
        (snap / name).write_bytes(tag + name.encode())
    digests = {n: hashlib.sha256((snap / n).read_bytes()).hexdigest() for n in paper_scale.KEPT_FILES}
    f = folder / "curve" / f"step-{updates:07d}-gpdp.json"
    rec = json.loads(f.read_text())
    rec["evaluated_on"] = {"agent_files": digests}
    f.write_text(json.dumps(rec))
    return digests


def test_the_selected_snapshots_are_kept_and_a_superseded_one_goes(tmp_path):
    folder, sweep = made_up(tmp_path)  # (b) picks 300k, (c) picks 200k
    for n, tag in ((100_000, b"a"), (200_000, b"b"), (300_000, b"c")):
        _snapshot_files(folder, n, tag)
    t = summary(tmp_path, folder, sweep)
    kept = folder / "selected"
    assert sorted(x.name for x in kept.iterdir()) == ["step-0200000", "step-0300000"]
    assert (kept / "step-0300000" / "agent.msgpack").read_bytes() == b"cagent.msgpack"
    assert t["kept"] == {"step-0200000": {"kept": str(kept / "step-0200000")},
                         "step-0300000": {"kept": str(kept / "step-0300000")}}
    assert f"- kept in git: `{kept / 'step-0200000'}`" in (sweep.parent / "table.md").read_text()
    # the snapshots are gone (a fresh machine): the copies are what is kept, and still the evaluated files
    import shutil
    shutil.rmtree(folder / "runs" / "gpdp-seed0" / "snapshots")
    assert summary(tmp_path, folder, sweep)["kept"] == t["kept"]
    # a 400k snapshot now has the best normal average: it is kept and 300k's copy goes; a copy whose bytes
    # are not the evaluated ones is never kept
    point(folder, 400_000, "gpdp", 4800.0, (1000.0, 1000.0))
    point(folder, 400_000, "diffusion", 4000.0, (900.0, 900.0))
    _snapshot_files(folder, 400_000, b"d")
    t = summary(tmp_path, folder, sweep)
    assert sorted(x.name for x in kept.iterdir()) == ["step-0200000", "step-0400000"]
    (kept / "step-0400000" / "agent.msgpack").write_bytes(b"changed")
    shutil.rmtree(folder / "runs" / "gpdp-seed0" / "snapshots")
    k = summary(tmp_path, folder, sweep)["kept"]["step-0400000"]
    assert k["kept"] is None and k["why"] == "its snapshot is not on this machine"
    assert k["remake"].startswith("gpdp train gpdp --dataset ") and "--steps 400000" in k["remake"]
    assert not (kept / "step-0400000").exists()  # the changed copy is not left to pass for the agent
    assert "step-0400000 is not kept: its snapshot is not on this machine" in (sweep.parent / "table.md").read_text()


def test_a_missing_task_folder_is_one_line_and_a_non_zero_exit(tmp_path, capsys):
    sweep = sweep_file(tmp_path, {"gone-sac0": tmp_path / "gone-sac0"}, 200)
    assert paper_scale.main(["--sweep", str(sweep), "--summary-only"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("paper_scale: error: no task folder") and "gone-sac0" in err
    assert paper_scale.main(["--sweep", str(sweep), "--tasks", "other"]) == 2
    assert "has no task other" in capsys.readouterr().err


def fake_snapshot(tmp_path: Path) -> Path:
    folder = tmp_path / "task-sac0"
    snap = folder / "runs" / "gpdp-seed0" / "snapshots" / "step-0000100"
    snap.mkdir(parents=True)
    (snap / "agent.json").write_text(json.dumps({"trained_steps": 100}))
    np.savez(snap / "guidance.npz", x=np.zeros(1))  # no fit: the evaluation or the write is interrupted
    return folder


def fake_evaluation(calls: list | None = None):
    cond = {c: {"average": 1.0, "episodes": [{"seed": 2203, "return": 1.0, "length": 1, "rewards": [1.0]}],
                "shift": None} for c in ("normal", "shifted")}

    def evaluate(snap, algo, dataset, env, episodes, episode_seeds, settings, *a, **k):
        from gpdp.reproduce import evaluation_key

        if calls is not None:
            calls.append((snap.name, algo, episodes))
        return {"evaluated_on": evaluation_key(snap, algo, env, episodes, episode_seeds, settings), "sampler": {},
                "conditions": cond}
    return evaluate


def test_a_record_of_other_episodes_or_another_agent_is_evaluated_again(tmp_path, monkeypatch):
    import gpdp.reproduce

    folder = fake_snapshot(tmp_path)
    calls = []
    monkeypatch.setattr(gpdp.reproduce, "evaluate_snapshot", fake_evaluation(calls))
    sweep = sweep_file(tmp_path, {folder.name: folder}, 200)
    argv = ["--sweep", str(sweep), "--recipes", str(tmp_path)]
    assert paper_scale.main(argv) == 0 and len(calls) == 2
    assert paper_scale.main(argv) == 0 and len(calls) == 2  # nothing changed: nothing evaluated
    assert paper_scale.main([*argv, "--episodes", "3"]) == 0 and calls[2:] == [
        ("step-0000100", "GPDP", 3), ("step-0000100", "Diffusion (no guidance)", 3)]
    np.savez(folder / "runs" / "gpdp-seed0" / "snapshots" / "step-0000100" / "guidance.npz", x=np.ones(1))
    assert paper_scale.main([*argv, "--episodes", "3"]) == 0  # another guidance: both again (its digest keys both)
    assert len(calls) == 6
    assert paper_scale.main([*argv, "--episodes", "3", "--summary-only"]) == 0 and len(calls) == 6


def test_a_signal_during_an_evaluation_leaves_no_record(tmp_path, monkeypatch):
    import gpdp.reproduce

    folder = fake_snapshot(tmp_path)

    def evaluate(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("the signal should have stopped the evaluation")

    monkeypatch.setattr(gpdp.reproduce, "evaluate_snapshot", evaluate)
    sweep = sweep_file(tmp_path, {folder.name: folder}, 200)
    assert paper_scale.main(["--sweep", str(sweep), "--recipes", str(tmp_path)]) == 128 + signal.SIGTERM
    assert not (folder / "curve").exists() or not list((folder / "curve").iterdir())
    assert signal.getsignal(signal.SIGTERM) is not None  # the handlers are given back


def test_a_signal_while_a_record_is_written_finishes_the_write(tmp_path, monkeypatch):
    import gpdp.reproduce

    folder = fake_snapshot(tmp_path)
    monkeypatch.setattr(gpdp.reproduce, "evaluate_snapshot", fake_evaluation())
    real = paper_scale.write_record

    def write(path, doc):
        os.kill(os.getpid(), signal.SIGTERM)
        return real(path, doc)

    monkeypatch.setattr(paper_scale, "write_record", write)
    sweep = sweep_file(tmp_path, {folder.name: folder}, 200)
    assert paper_scale.main(["--sweep", str(sweep), "--recipes", str(tmp_path)]) == 128 + signal.SIGTERM
    assert [p.name for p in (folder / "curve").iterdir()] == ["step-0000100-gpdp.json"]  # whole, and no .tmp
    assert json.loads((folder / "curve" / "step-0000100-gpdp.json").read_text())["updates"] == 100


def test_a_free_check_readme_of_the_selected_snapshots_alone_says_the_check_itself_was_not_made():
    """`free_check.py --selected` without --task: the README compares the selected snapshots' evaluations on the
    two CPU types and does not describe a 100k check that was not made."""
    import free_check

    genoa = {"cpus": 2, "cpu_model": "AMD EPYC", "instruction_set": "AVX-512, float32",
             "cpu_id": "AuthenticAMD family 25 model 17 stepping 1"}
    zen5 = genoa | {"cpu_id": "AuthenticAMD family 26 model 2 stepping 1"}
    cond = {"then": 2841.0, "now": 2774.7, "identical_episodes": 9, "episodes": 30,
            "first_10": {"then": 3125.5, "now": 3011.7}, "other_20": {"then": 2698.7, "now": 2656.2}}
    row = {"task": "authors-sac0", "point": "step-0400000", "updates": 400_000, "algorithm": "GPDP",
           "then_machine": genoa, "now_machine": zen5, "walks_again": {"then": 20, "now": 18},
           "normal": {"then": 4494.6, "now": 4493.5, "identical_episodes": 29, "episodes": 30}, "shifted": cond}
    md = free_check.markdown([], {"machine": zen5, "git_commit": "1ba6ef5abc"}, {"command": "c", "rows": [row]})
    assert md.startswith("# The free check on AMD EPYC (AuthenticAMD family 26 model 2 stepping 1, AVX-512")
    assert "was not made on this CPU type" in md and "The runs checked were trained here" not in md
    assert "first evaluated on 2 CPUs, AMD EPYC (AVX-512, float32) AuthenticAMD family 25 model 17" in md
    assert "| authors-sac0 | 400,000 | GPDP | 4494.6 / 4493.5 | 2841.0 / 2774.7 |" in md and "29/30, 9/30" in md


def test_free_check_only_names_a_selected_snapshot_that_is_there(tmp_path, capsys):
    """`--only LABEL:UPDATES` narrows `--selected` to one snapshot; one that is not selected is refused before any
    evaluation, with the ones there are, and nothing is written; without `--selected` it is a usage error."""
    import free_check

    folder, sweep = made_up(tmp_path)
    keep = folder / "selected" / "step-0200000"
    keep.mkdir(parents=True)
    out = tmp_path / "fc"
    assert free_check.main(["--selected", "--only", f"{folder.name}:300000", "--sweep", str(sweep),
                            "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--only {folder.name}:300000: no such selected snapshot" in err and f"{folder.name}:200000" in err
    assert not out.exists()
    with pytest.raises(SystemExit):
        free_check.main(["--only", f"{folder.name}:200000", "--out", str(out)])
    assert "give --selected with it" in capsys.readouterr().err


def test_free_check_names_the_cpu_and_finds_where_two_trainings_part(tmp_path, capsys):
    """experiments/free_check.py: a folder per CPU type, the logged losses compared step by step (equal rows, the
    first different one and its relative size), and a run without its 100k snapshot is one line and exit 2."""
    import free_check

    assert free_check.cpu_slug({"cpu_id": "AuthenticAMD family 25 model 17 stepping 1",
                                "instruction_set": "AVX-512, float32"}) == "amd-25-17-avx-512"
    assert free_check.cpu_slug({"cpu_model": "AMD EPYC",
                                "instruction_set": "AVX2 + FMA, float32 (no AVX-512, no AMX)"}) == "amd-avx2-fma"
    head = "step,eps_loss,q_loss,q_mean,v_loss,v_mean,updates_per_s\n"
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    for d, rows in ((ours, ["5000,0.5,2.0,10,1.0,9,70", "10000,0.25,3.0,11,1.5,10,71", "200000,1,1,1,1,1,1"]),
                    (theirs, ["5000,0.5,2.0,10,1.0,9,60", "10000,0.25,3.3,11,1.5,10,61", "200000,2,2,2,2,2,2"])):
        d.mkdir()
        (d / "progress.csv").write_text(head + "\n".join(rows) + "\n")
    drift = free_check.loss_drift(ours, theirs, 100_000)
    assert [d["step"] for d in drift] == [5000, 10000]  # the speed column is not compared; past 100k not either
    assert drift[0] == {"step": 5000, "max_relative_difference": 0.0, "identical": True}
    assert not drift[1]["identical"] and drift[1]["max_relative_difference"] == pytest.approx(0.3 / 3.3)
    (ours / "snapshots").mkdir()
    rc = free_check.main(["--task", "authors-sac0", "--run", str(ours), "--dataset", str(tmp_path / "d.npz"),
                          "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and "has no 100,000-update snapshot" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_the_training_record_counts_each_calls_hours_and_names_its_machines(tmp_path):
    """Hours from progress.csv, whose elapsed_s restarts with every call; machines and resume steps from history."""
    run = tmp_path / "runs" / "gpdp-seed0"
    run.mkdir(parents=True)
    avx2 = {"cpus": 2, "cpu_model": "AMD EPYC", "instruction_set": "AVX2 + FMA, float32"}
    avx512 = {"cpus": 2, "cpu_model": "AMD EPYC", "instruction_set": "AVX-512, float32",
              "cpu_id": "AuthenticAMD family 25 model 17 stepping 1"}
    (run / "history.json").write_text(json.dumps({
        "started": {"created": "2026-12-23T10:00:00+00:00", "git_commit": "a", "machine": avx2},
        "resumed": [{"created": "2026-12-24T08:00:00+00:00", "git_commit": "b", "machine": avx2},
                    {"created": "2026-12-25T08:00:00+00:00", "git_commit": "c", "machine": avx512,
                     "from_step": 20}]}))
    rows = [(5, 100.0), (10, 200.0), (15, 50.0), (20, 1900.0), (25, 30.0), (30, 1700.0)]  # three calls
    (run / "progress.csv").write_text("step,eps_loss,elapsed_s\n" + "".join(f"{s},0.1,{t}\n" for s, t in rows))
    t = paper_scale.training_record(run)
    assert t["hours"] == round((200 + 1900 + 1700) / 3600, 2) and t["logged_calls"] == 3 and t["logged_step"] == 30
    assert [c["from_step"] for c in t["calls"]] == [0, None, 20]  # the second call's history did not keep it
    assert [c["git_commit"] for c in t["calls"]] == ["a", "b", "c"]
    assert "AVX2 + FMA" in t["calls"][0]["machine"] and t["calls"][2]["cpu_id"].endswith("model 17 stepping 1")
    nothing = paper_scale.training_record(tmp_path / "none")
    assert nothing == {"calls": [], "logged_calls": 0, "hours": 0.0, "logged_step": None}


def test_the_paired_differences_are_over_the_same_episodes(tmp_path):
    """200k: GPDP (3000 on episodes 0-9, 1000 on 10-29) against SAC-D (2500, 1000), D-QL (1400) and its unguided
    networks (1500): per-episode differences, not differences of averages over other episodes."""
    folder, sweep = made_up(tmp_path)
    rows = {r["updates"]: r["gpdp_minus"] for r in summary(tmp_path, folder, sweep)["paired_shifted"]}
    assert sorted(rows) == [100_000, 200_000, 300_000]
    at = rows[200_000]
    assert at["SAC-D"]["difference"] == pytest.approx(500 / 3) and at["SAC-D"]["episodes"] == 30
    assert at["D-QL"]["difference"] == pytest.approx((1600 * 10 - 400 * 20) / 30)
    assert at["unguided"]["difference"] == pytest.approx((1500 * 10 - 500 * 20) / 30)
    lo, hi = at["SAC-D"]["ci95"]
    assert 0 <= lo < 500 / 3 < hi <= 500  # a tenth of the episodes 500 up, the rest level
    assert rows[100_000]["unguided"]["difference"] == pytest.approx(-1000 / 3)
    md = (sweep.parent / "table.md").read_text()
    assert "| updates | GPDP - SAC-S | GPDP - SAC-D | GPDP - D-QL | GPDP - unguided |" in md
    assert f"| 200,000 | {at['SAC-S']['difference']:+.0f} " in md


def test_the_difference_from_the_unguided_networks_is_split_by_phase_of_the_episode(tmp_path):
    """made_up's phase sums: 1000 before the failure window, 300 during it, the rest after, for both policies; so
    the whole paired difference is after the window (at 200k: +1500 on episodes 0-9, -500 on the others)."""
    folder, sweep = made_up(tmp_path)
    t = summary(tmp_path, folder, sweep)
    rows = {r["updates"]: r for r in t["phases_gpdp_minus_unguided"]}
    assert sorted(rows) == [100_000, 200_000, 300_000] and rows[200_000]["window"] == WINDOW
    at = rows[200_000]
    assert at["before"]["difference"] == 0.0 and at["during"]["difference"] == 0.0
    assert at["after"]["difference"] == pytest.approx((1500 * 10 - 500 * 20) / 30) and at["after"]["episodes"] == 30
    assert at["after"]["difference"] == pytest.approx(t["paired_shifted"][1]["gpdp_minus"]["unguided"]["difference"])
    assert "phases" not in t["points"][0]["gpdp"]["shifted"]  # results.json keeps the sums in the records only
    md = (sweep.parent / "table.md").read_text()
    assert "during and after the failure window (steps 0-300, 301-399 and 400 on, counted from 0)" in md
    assert f"| 200,000 | +0 [0, 0] | +0 [0, 0] | +{at['after']['difference']:.0f} [" in md
    for f in (folder / "curve").glob("*-diffusion.json"):  # records without phase sums: no row, no table
        rec = json.loads(f.read_text())
        for e in rec["conditions"]["shifted"]["episodes"]:
            e.pop("phases")
        f.write_text(json.dumps(rec))
    t = summary(tmp_path, folder, sweep)
    assert t["phases_gpdp_minus_unguided"] == []
    assert "Where GPDP and its unguided networks differ" not in (sweep.parent / "table.md").read_text()


# ---------------------------------------------------------------------------------------------------
# D-QL at the same length (issue 46, item 4)


def with_dql(tmp_path: Path) -> tuple[Path, Path]:
    """made_up's GPDP, and a D-QL run the sweep trains to 2e6 on the task. D-QL shifted per (first 10, other 20):
    100k (1400, 1400), 200k (2000, 1200), 300k (1500, 1800); normal 3000, 3500, 3200."""
    folder, sweep = made_up(tmp_path)
    for n, normal, shifted in ((100_000, 3000.0, (1400.0, 1400.0)), (200_000, 3500.0, (2000.0, 1200.0)),
                               (300_000, 3200.0, (1500.0, 1800.0))):
        point(folder, n, "dql", normal, shifted, 1)
    sweep.write_text(sweep.read_text() + '[[runs]]\nalgorithms = ["dql"]\nseeds = [0]\nsteps = 2000000\n')
    run = tmp_path / "recipes" / folder.name / "runs" / "dql-seed0"
    run.mkdir(parents=True)
    (run / "agent.json").write_text(json.dumps({"params_hash": "p", "dataset_hash": "d", "trained_steps": 100_000}))
    (run / "agent.msgpack").write_bytes(b"weights")
    return folder, sweep


def test_claim_1_with_d_ql_trained_as_long_as_gpdp(tmp_path):
    """Where the sweep trains D-QL on a task: claim (1) against D-QL at the same updates, and with each selection
    applied to each algorithm's own curve; the recipe campaign's 100k D-QL stays the plain claims' baseline."""
    folder, sweep = with_dql(tmp_path)
    t = summary(tmp_path, folder, sweep)
    assert t["dql_steps"] == 2_000_000
    claims = {c["where"].split(" (")[0].split(":")[0]: c for c in t["claims"]}
    assert claims["the latest point"]["holds"] and claims["the latest point"]["baselines"]["D-QL"] == 1400.0
    same = [c for c in t["claims"] if c["where"].startswith("D-QL at the same length")]
    assert len(same) == 3
    latest, b, c = same
    # 300k: GPDP 1666.7 against D-QL's own 300k snapshot, 1700: the claim that held against D-QL at 100k fails
    assert latest["holds"] is False and latest["baselines"]["D-QL"] == pytest.approx(1700.0)
    assert "(300,000 updates)" in latest["where"]
    # (b): GPDP's best normal (300k, 1666.7) against D-QL's best normal (200k, 1466.7) and SAC-D's 1500
    assert b["holds"] and b["baselines"]["D-QL"] == pytest.approx(4400 / 3) and "D-QL at 200,000" in b["where"]
    # (c): each selected on episodes 0-9 (both 200k), reported on 10-29: GPDP 1000, SAC-D 1000, D-QL 1200
    assert c["holds"] is False and c["gpdp"] == 1000.0
    assert c["baselines"] == {"SAC-S": 1200.0, "SAC-D": 1000.0, "D-QL": 1200.0}
    q = t["dql_selections"]
    assert q["best_normal"]["updates"] == 200_000 and q["best_shifted_first10"]["reported_on_other"] == 1200.0
    assert not any(k.startswith("claim1") for v in q.values() for k in v)  # D-QL's selections claim nothing
    rows = {r["updates"]: r["gpdp_minus"] for r in t["paired_shifted"]}
    assert rows[300_000][paper_scale.SAME]["difference"] == pytest.approx((500 * 10 - 300 * 20) / 30)
    assert rows[300_000]["D-QL"]["difference"] == pytest.approx(1666.7 - 1400, abs=0.1)  # the recipe's 100k
    trend = t["training_length"]["dql"]
    assert trend["verdict"] == "rises" and trend["difference"] == pytest.approx(300.0)
    fc = t["dql_free_check"]
    assert fc["done"] and fc["params_hash"]["identical"] and "guidance_arrays_sha256" not in fc
    assert fc["evaluations"]["D-QL"]["shifted"]["identical_episodes"] == 30
    md = (sweep.parent / "table.md").read_text()
    assert "| unguided shifted | D-QL normal | D-QL shifted | walks again (GPDP / unguided / D-QL) |" in md
    assert "| 300,000 | 4500.0 [4500, 4500] |" in md and "| 3200.0 [3200, 3200] | 1700.0 [" in md
    assert "Model selections (D-QL, the same rules on its own curve" in md
    assert "- DOES NOT HOLD, D-QL at the same length: the latest point with both (300,000 updates)" in md
    assert "| GPDP - D-QL | GPDP - D-QL (same updates) | GPDP - unguided |" in md
    assert "D-QL's shifted average from 100,000 to 300,000 updates: 1400 [1400, 1400] -> 1700" in md
    assert "D-QL free check (the D-QL 100,000-update snapshot" in md
    # without the D-QL block the same records give the plain claims only
    made_up_sweep = sweep.read_text().split("[[runs]]\nalgorithms = [\"dql\"]")[0]
    sweep.write_text(made_up_sweep)
    t = summary(tmp_path, folder, sweep)
    assert t["dql_steps"] is None and t["points"][0]["dql"] is not None  # the records are still read
    assert t["dql_selections"] and "dql_free_check" in t  # from the records there are, whatever the file says


def test_the_d_ql_runs_snapshots_and_final_agent_are_evaluated_with_its_sampling_settings(tmp_path, monkeypatch):
    import gpdp.reproduce
    from gpdp.agents.diffusion_ql import DQLConfig
    from gpdp.profiles import sampler_options

    folder = fake_snapshot(tmp_path)
    dql = folder / "runs" / "dql-seed0"
    (dql / "snapshots" / "step-0000100").mkdir(parents=True)
    (dql / "snapshots" / "step-0000100" / "agent.json").write_text(json.dumps({"trained_steps": 100}))
    (dql / "snapshots" / "step-0000200").mkdir()  # no agent.json yet: still being written
    (dql / "agent.json").write_text(json.dumps({"trained_steps": 150}))  # a checkpoint short of the file's 200
    calls, settings = [], []
    fake = fake_evaluation(calls)

    def evaluate(snap, algo, dataset, env, episodes, episode_seeds, sampling, *a, **k):
        settings.append((algo, sampling))
        return fake(snap, algo, dataset, env, episodes, episode_seeds, sampling, *a, **k)

    monkeypatch.setattr(gpdp.reproduce, "evaluate_snapshot", evaluate)
    sweep = sweep_file(tmp_path, {folder.name: folder}, 200)
    sweep.write_text(sweep.read_text() + '[[runs]]\nalgorithms = ["dql"]\nseeds = [0]\nsteps = {dql = 200}\n')
    argv = ["--sweep", str(sweep), "--recipes", str(tmp_path)]
    assert paper_scale.main(argv) == 0
    assert calls == [("step-0000100", "GPDP", 30), ("step-0000100", "Diffusion (no guidance)", 30),
                     ("step-0000100", "D-QL", 30)]
    assert dict(settings)["D-QL"] == sampler_options("recommended", DQLConfig)
    rec = json.loads((folder / "curve" / "step-0000100-dql.json").read_text())
    assert rec["algorithm"] == "D-QL" and rec["policy"] == "dql" and rec["guidance"] is None
    assert rec["source"].endswith("runs/dql-seed0/snapshots/step-0000100")
    (dql / "agent.json").write_text(json.dumps({"trained_steps": 200}))  # the run has finished
    assert paper_scale.main(argv) == 0 and calls[3:] == [("dql-seed0", "D-QL", 30)]
    assert json.loads((folder / "curve" / "final-dql.json").read_text())["final"]


def test_follow_evaluates_each_snapshot_as_it_appears_until_the_final_agent(tmp_path, monkeypatch, capsys):
    """--follow: evaluate, write the table, wait; a snapshot written while it waits is evaluated at the next look,
    and it ends once every run's final agent has its records. SIGTERM while it waits stops it at once."""
    import gpdp.reproduce

    folder = fake_snapshot(tmp_path)
    calls = []
    monkeypatch.setattr(gpdp.reproduce, "evaluate_snapshot", fake_evaluation(calls))
    sweep = sweep_file(tmp_path, {folder.name: folder}, 200)
    run = folder / "runs" / "gpdp-seed0"
    looks = []

    def sleep(seconds):  # the training goes on while the script waits: a snapshot, then the final agent
        looks.append(seconds)
        if len(looks) == 1:
            snap = run / "snapshots" / "step-0000200"
            snap.mkdir()
            (snap / "agent.json").write_text(json.dumps({"trained_steps": 200}))
            np.savez(snap / "guidance.npz", x=np.zeros(1))
        else:
            (run / "agent.json").write_text(json.dumps({"trained_steps": 200}))
            np.savez(run / "guidance.npz", x=np.zeros(1))

    monkeypatch.setattr(paper_scale, "wait", sleep)
    argv = ["--sweep", str(sweep), "--recipes", str(tmp_path), "--episodes", "1", "--follow", "60"]
    assert paper_scale.main(argv) == 0
    assert looks == [60.0, 60.0]
    assert [c[0] for c in calls] == ["step-0000100"] * 2 + ["step-0000200"] * 2 + ["gpdp-seed0"] * 2
    out = capsys.readouterr().out
    assert out.count("waiting for task-sac0 gpdp-seed0") == 2 and "every run's final agent is evaluated" in out
    assert "| updates |" not in out  # the table goes to table.md, not to the terminal, while it follows
    res = json.loads((tmp_path / "results.json").read_text())
    assert [p["point"] for p in res["tasks"][0]["points"]] == ["step-0000100", "step-0000200", "final"]
    for f in (run / "agent.json", run / "guidance.npz"):  # the final agent is gone again: the script waits
        f.unlink()
    (folder / "curve" / "final-gpdp.json").unlink()
    (folder / "curve" / "final-diffusion.json").unlink()
    monkeypatch.setattr(paper_scale, "wait", lambda s: os.kill(os.getpid(), signal.SIGTERM))
    assert paper_scale.main(argv) == 128 + signal.SIGTERM
    assert len(calls) == 6  # nothing new to evaluate, nothing half-written
    for bad in ([*argv[:-2], "--follow", "0"], [*argv, "--summary-only"]):
        with pytest.raises(SystemExit) as exc:
            paper_scale.main(bad)
        assert exc.value.code == 2
    assert "--follow takes a positive number of seconds, and no --summary-only" in capsys.readouterr().err


def test_the_curves_halves_are_compared_over_every_snapshot(tmp_path):
    """Four snapshots: the first two against the last two, per episode seed averaged over each half. GPDP 3000,
    3000 then 1000, 2000 on every shifted episode; the unguided networks 3000, 2000 then 1000, 1000: both fall by
    1500 and the guidance changes nothing. The endpoints alone (3000 -> 2000 and 3000 -> 1000) say otherwise."""
    folder = tmp_path / "task-sac0"
    gpdp = {100_000: 3000.0, 200_000: 3000.0, 300_000: 1000.0, 400_000: 2000.0}
    unguided = {100_000: 3000.0, 200_000: 2000.0, 300_000: 1000.0, 400_000: 1000.0}
    for n in gpdp:
        point(folder, n, "gpdp", 4000.0, (gpdp[n], gpdp[n]), 5)
        point(folder, n, "diffusion", 4000.0, (unguided[n], unguided[n]), 2)
    recipe(tmp_path / "recipes", folder.name, msgpack=b"weights")
    sweep = sweep_file(tmp_path, {folder.name: folder}, 2_000_000)
    t = summary(tmp_path, folder, sweep)
    h = t["training_length"]["halves"]
    assert h["first"] == {"from": 100_000, "to": 200_000, "snapshots": 2}
    assert h["second"] == {"from": 300_000, "to": 400_000, "snapshots": 2} and h["episodes"] == 30
    assert h["unguided"]["first"] == 2500.0 and h["unguided"]["second"] == 1000.0
    assert h["unguided"]["difference"] == -1500.0 and h["unguided"]["verdict"] == "falls"
    assert h["gpdp"]["first"] == 3000.0 and h["gpdp"]["second"] == 1500.0 and h["gpdp"]["verdict"] == "falls"
    assert h["gpdp_minus_unguided"] == {"difference": 0.0, "difference_ci95": [0.0, 0.0]}
    assert h["verdict"] == "the unguided networks fall and GPDP falls with them"
    assert t["training_length"]["gpdp"]["difference"] == -1000.0  # the endpoints: 3000 -> 2000
    md = (sweep.parent / "table.md").read_text()
    assert ("task-sac0, the second half of the curve against the first (every snapshot, not two): the shifted return "
            "averaged per episode over the snapshots at 300,000-400,000 updates against those at 100,000-200,000 "
            "(2 each), paired over 30 episodes: unguided 2500 -> 1000, -1500 [-1500, -1500] ([-2000, -1000] over "
            "snapshots), GPDP 3000 -> 1500, -1500 [-1500, -1500] ([-2000, -1000] over snapshots); GPDP's change minus "
            "the unguided networks' +0 [0, 0]: the unguided networks fall and GPDP falls with them (by the paired "
            "intervals;") in md
    # over snapshots: the first half's unguided averages 3000 and 2000 resample to 2000-3000, the second's to 1000
    assert h["unguided"]["over_snapshots_ci95"] == [-2000.0, -1000.0]
    assert h["gpdp"]["over_snapshots_ci95"] == [-2000.0, -1000.0]


def test_three_snapshots_have_no_halves(tmp_path):
    folder, sweep = made_up(tmp_path)
    t = summary(tmp_path, folder, sweep)
    assert t["training_length"]["halves"] is None
    assert "the second half of the curve" not in (sweep.parent / "table.md").read_text()


def test_d_ql_trained_as_long_has_its_halves_over_the_snapshots_both_runs_have(tmp_path):
    """GPDP at five snapshots, D-QL at the first four only (still training): the halves are D-QL's 100k-200k
    against 300k-400k, and GPDP's over the same four, not its fifth. D-QL 2000, 2000 then 1000, 1000 on every
    shifted episode falls by 1000; GPDP 1500, 1500, 1500, 1500 holds: GPDP's change minus D-QL's is +1000. Its
    unguided networks over the same four, 1200, 1200, 900, 900, fall by 300 (the 500k snapshot left out again)."""
    folder = tmp_path / "task-sac0"
    for n in (100_000, 200_000, 300_000, 400_000, 500_000):
        point(folder, n, "gpdp", 4000.0, (1500.0, 1500.0) if n < 500_000 else (500.0, 500.0), 5)
        point(folder, n, "diffusion", 4000.0, (1200.0, 1200.0) if n < 300_000 else (900.0, 900.0), 2)
    for n, q in ((100_000, 2000.0), (200_000, 2000.0), (300_000, 1000.0), (400_000, 1000.0)):
        point(folder, n, "dql", 4000.0, (q, q), 1)
    recipe(tmp_path / "recipes", folder.name, msgpack=b"weights")
    sweep = sweep_file(tmp_path, {folder.name: folder}, 2_000_000)
    sweep.write_text(sweep.read_text() + '[[runs]]\nalgorithms = ["dql"]\nseeds = [0]\nsteps = 2000000\n')
    t = summary(tmp_path, folder, sweep)
    h = t["training_length"]["dql_halves"]
    assert h["first"] == {"from": 100_000, "to": 200_000, "snapshots": 2}
    assert h["second"] == {"from": 300_000, "to": 400_000, "snapshots": 2} and h["episodes"] == 30
    assert h["dql"]["first"] == 2000.0 and h["dql"]["second"] == 1000.0 and h["dql"]["verdict"] == "falls"
    assert h["gpdp"]["difference"] == 0.0 and h["gpdp"]["verdict"] == "no change"  # the 500k snapshot left out
    assert h["gpdp_minus_dql"] == {"difference": 1000.0, "difference_ci95": [1000.0, 1000.0]}
    assert h["verdict"] == "D-QL falls and GPDP holds better"
    md = (sweep.parent / "table.md").read_text()
    assert ("task-sac0, D-QL trained as long, its second half against its first: the shifted return averaged per "
            "episode over the snapshots at 300,000-400,000 updates against those at 100,000-200,000 (2 each), paired "
            "over 30 episodes: D-QL 2000 -> 1000, -1000 [-1000, -1000] ([-1000, -1000] over snapshots), GPDP over "
            "the same snapshots 1500 -> 1500, +0 [0, 0] ([0, 0] over snapshots); GPDP's change minus D-QL's +1000 "
            "[1000, 1000]: D-QL falls and GPDP holds better. GPDP's networks unguided over the same snapshots: "
            "1200 -> 900, -300 [-300, -300] ([-300, -300] over snapshots).") in md
    assert h["unguided"]["difference"] == -300.0 and h["unguided"]["verdict"] == "falls"
    assert h["unguided"]["episodes"] == 30
    # GPDP's own halves still use all five of its snapshots (the middle one left out)
    assert t["training_length"]["halves"]["second"] == {"from": 400_000, "to": 500_000, "snapshots": 2}


def test_d_ql_with_three_snapshots_has_no_halves(tmp_path):
    folder, sweep = with_dql(tmp_path)
    t = summary(tmp_path, folder, sweep)
    assert t["training_length"]["dql_halves"] is None
    assert "D-QL trained as long, its second half" not in (sweep.parent / "table.md").read_text()


# ---------------------------------------------------------------------------------------------------
# The guidance over the whole curve


def four_snapshots_with_guidance(tmp_path: Path) -> tuple[Path, Path]:
    """GPDP 2000 on every shifted episode at 100k-400k; its unguided networks 1000 at 100k-300k and 3000 at 400k:
    GPDP minus unguided +1000 at three snapshots and -1000 at the fourth, +500 on every episode over the four. A
    final agent at 400k (the last snapshot's parameters) with other numbers must not count twice."""
    folder = tmp_path / "task-sac0"
    for n, u in ((100_000, 1000.0), (200_000, 1000.0), (300_000, 1000.0), (400_000, 3000.0)):
        point(folder, n, "gpdp", 4000.0, (2000.0, 2000.0), 5)
        point(folder, n, "diffusion", 4000.0, (u, u), 2)
    point(folder, 400_000, "gpdp", 4000.0, (9000.0, 9000.0), 5, final=True)
    point(folder, 400_000, "diffusion", 4000.0, (0.0, 0.0), 2, final=True)
    recipe(tmp_path / "recipes", folder.name, msgpack=b"weights")
    return folder, sweep_file(tmp_path, {folder.name: folder}, 2_000_000)


def test_the_guidance_is_compared_over_every_snapshot_per_episode_and_per_part(tmp_path):
    folder, sweep = four_snapshots_with_guidance(tmp_path)
    for f in (folder / "curve").glob("step-*-gpdp.json"):  # GPDP 50 less during the failure window, 50 more after
        rec = json.loads(f.read_text())
        for e in rec["conditions"]["shifted"]["episodes"]:
            e["phases"]["during"] -= 50.0
            e["phases"]["after"] += 50.0
        f.write_text(json.dumps(rec))
    g = summary(tmp_path, folder, sweep)["guidance_over_curve"]
    assert (g["from"], g["to"], g["snapshots"], g["episodes"]) == (100_000, 400_000, 4, 30)
    assert g["return"]["difference"] == 500.0 and g["return"]["difference_ci95"] == [500.0, 500.0]
    assert g["return"]["verdict"] == "GPDP above" and g["return"]["snapshots_above"] == 3
    lo, hi = g["return"]["over_snapshots_ci95"]  # four snapshot means +1000, +1000, +1000, -1000, resampled
    assert -1000.0 <= lo < 500.0 < hi <= 1000.0
    assert g["before"]["difference"] == 0.0 and g["before"]["verdict"] == "within the episode noise"
    assert g["during"]["difference"] == -50.0 and g["during"]["verdict"] == "GPDP below"
    assert g["after"]["difference"] == 550.0 and g["after"]["verdict"] == "GPDP above"
    md = (sweep.parent / "table.md").read_text()
    assert ("task-sac0, the guidance over the whole curve: GPDP's shifted return minus its unguided networks', "
            "averaged per episode over the 4 snapshots at 100,000-400,000 updates and paired over 30 episodes: +500 "
            "[500, 500] (") in md
    assert ("GPDP above at 3 of 4): the guidance adds to the shifted return; by part of the episode, before +0 "
            "[0, 0], during -50 [-50, -50], after +550 [550, 550] (verdict by the interval over episodes; the one over "
            "snapshots keeps these 30 episodes and resamples the snapshots).") in md


def test_a_guidance_that_helps_some_episodes_and_costs_others_is_within_the_noise(tmp_path):
    """GPDP +1500 on episodes 0-9 and -750 on the others at every snapshot: +0 on average, an interval either side."""
    folder = tmp_path / "task-sac0"
    for n in (100_000, 200_000, 300_000, 400_000):
        point(folder, n, "gpdp", 4000.0, (3000.0, 750.0), 5)
        point(folder, n, "diffusion", 4000.0, (1500.0, 1500.0), 2)
    recipe(tmp_path / "recipes", folder.name, msgpack=b"weights")
    sweep = sweep_file(tmp_path, {folder.name: folder}, 2_000_000)
    g = summary(tmp_path, folder, sweep)["guidance_over_curve"]
    lo, hi = g["return"]["difference_ci95"]
    assert g["return"]["difference"] == 0.0 and lo < 0.0 < hi
    assert g["return"]["verdict"] == "within the episode noise" and g["return"]["snapshots_above"] == 0
    assert "the guidance's effect on the shifted return is within the episode noise" in (
        sweep.parent / "table.md").read_text()


def test_three_snapshots_or_records_without_phase_sums_have_no_comparison_over_the_curve(tmp_path):
    folder, sweep = made_up(tmp_path)
    assert summary(tmp_path, folder, sweep)["guidance_over_curve"] is None
    assert "the guidance over the whole curve" not in (sweep.parent / "table.md").read_text()
    folder, sweep = four_snapshots_with_guidance(tmp_path / "phaseless")
    for f in (folder / "curve").glob("*-diffusion.json"):
        rec = json.loads(f.read_text())
        for e in rec["conditions"]["shifted"]["episodes"]:
            e.pop("phases")
        f.write_text(json.dumps(rec))
    assert summary(tmp_path / "phaseless", folder, sweep)["guidance_over_curve"] is None


# ---------------------------------------------------------------------------------------------------
# Claims (2) and (3), under normal conditions


def test_claims_2_and_3_at_the_latest_point_then_at_the_final_agent_and_against_d_ql_trained_as_long(tmp_path):
    """with_dql: GPDP normal 4000, 4100, 4500 at 100k-300k, D-QL 3000, 3500, 3200, every recipe baseline 4000.
    Before a final agent the latest point (300k) stands in for it; a final agent at 3800 is exactly 5 % below
    the best baseline (claim (2) holds, the rule is 'within 5 %') and below SAC-S (claim (3) fails)."""
    folder, sweep = with_dql(tmp_path)
    t = summary(tmp_path, folder, sweep)
    c = {(x["claim"], x["where"].split(" (")[0].split(":")[0]): x for x in t["normal_claims"]}
    assert [x["claim"] for x in t["normal_claims"]] == ["(2)", "(3)", "(2)", "(2)"]
    two = c[("(2)", "the latest point")]
    assert two["holds"] and two["gpdp"] == 4500.0 and two["detail"] == "GPDP 4500.0 vs SAC-S 4000.0 (+12.5 %)"
    assert "no final agent yet" in two["where"] and c[("(3)", "the latest point")]["holds"]
    same, b = [x for x in t["normal_claims"] if x["where"].startswith("D-QL at the same length")]
    assert same["baselines"]["D-QL"] == 3200.0 and "(300,000 updates)" in same["where"] and same["holds"]
    assert b["baselines"]["D-QL"] == 3500.0 and "GPDP at 300,000, D-QL at 200,000" in b["where"]
    point(folder, 300_000, "gpdp", 3800.0, (1000.0, 1000.0), 1, final=True)
    t = summary(tmp_path, folder, sweep)
    two, three = t["normal_claims"][:2]
    assert two["where"] == three["where"] == "(a) the final agent (300,000 updates)"
    assert two["holds"] is True and two["detail"] == "GPDP 3800.0 vs SAC-S 4000.0 (-5.0 %)"
    assert three["holds"] is False and three["detail"] == "GPDP 3800.0 vs SAC-S 4000.0"
    md = (sweep.parent / "table.md").read_text()
    assert "Claims (2) and (3) under normal conditions" in md
    assert "- DOES NOT HOLD, (3), (a) the final agent (300,000 updates): GPDP 3800.0 vs SAC-S 4000.0" in md


def test_no_recipe_baselines_no_claims_under_normal_conditions(tmp_path):
    folder, sweep = made_up(tmp_path)
    (tmp_path / "recipes" / folder.name / "results.json").unlink()
    t = summary(tmp_path, folder, sweep)
    assert t["normal_claims"] == []
    assert "Claims (2) and (3)" not in (sweep.parent / "table.md").read_text()
