import json

import numpy as np
import pytest

from gpdp.errors import GPDPError
from gpdp.report import (
    aggregate,
    bootstrap_ci,
    claims,
    paired_difference,
    poi_markdown,
    probability_of_improvement,
    t_interval,
    table1_markdown,
)


def test_probability_of_improvement_by_hand():
    # pairs (1,2) (1,2) (2,2) (2,2) (3,2) (3,2): 0 + 0 + .5 + .5 + 1 + 1 = 3 of 6
    assert probability_of_improvement([1, 2, 3], [2, 2]) == pytest.approx(0.5)
    assert probability_of_improvement([3, 4], [1, 2]) == 1.0
    assert probability_of_improvement([0], [5]) == 0.0
    # 4 pairs: (5>1) (5>6 no) (7>1) (7>6) -> 3/4
    assert probability_of_improvement([5, 7], [1, 6]) == pytest.approx(0.75)


def test_bootstrap_ci_by_hand():
    assert bootstrap_ci([3.0]) == (3.0, 3.0)
    assert bootstrap_ci([2.0, 2.0, 2.0]) == (2.0, 2.0)
    # two values 0 and 10: resampled means are 0, 5, 10 with probabilities 1/4, 1/2, 1/4
    lo, hi = bootstrap_ci([0.0, 10.0])
    assert (lo, hi) == (0.0, 10.0)
    lo, hi = bootstrap_ci(np.arange(100.0))
    assert lo < 49.5 < hi and hi - lo == pytest.approx(2 * 1.96 * np.std(np.arange(100.0)) / 10, rel=0.1)


@pytest.mark.parametrize("n", [3, 5])
def test_the_seed_interval_covers_what_it_says_and_the_bootstrap_would_not(n):
    """Normal seed averages: the nominal 95 % Student t interval covers the true mean 93-97 % of the time; the
    percentile bootstrap of the mean, what the tables used before, covers far less with a handful of seeds."""
    rng = np.random.default_rng(n)
    trials = 2000
    samples = rng.normal(4000.0, 150.0, size=(trials, n))
    t_cover = np.mean([lo <= 4000.0 <= hi for lo, hi in map(t_interval, samples)])
    assert 0.93 <= t_cover <= 0.97, t_cover
    boot = (bootstrap_ci(x, num_resamples=2000) for x in samples[:400])
    boot_cover = np.mean([lo <= 4000.0 <= hi for lo, hi in boot])
    assert boot_cover < 0.9, boot_cover  # about 75 % at n = 3
    lo, hi = t_interval([4232.0, 4257.3, 4152.9])  # the committed example: wider than [lowest, highest] seed
    assert lo < 4152.9 and hi > 4257.3
    with pytest.raises(ValueError):
        t_interval([1.0])


def test_paired_difference_by_hand():
    pd = paired_difference([10.0, 20.0, 30.0], [8.0, 21.0, 25.0])  # differences 2, -1, 5
    assert pd["pairs"] == 3 and pd["mean"] == pytest.approx(2.0) and pd["share_above"] == pytest.approx(2 / 3)
    lo, hi = pd["ci95"]
    assert lo == pytest.approx(2.0 - 4.302653 * 3.0 / np.sqrt(3), rel=1e-5) and hi > 2.0


def _seed(avg, rets):
    return {"conditions": {c: {"average": avg, "episodes": [{"return": r} for r in rets]}
                           for c in ("normal", "shifted")}}


def test_improvement_over_seeds_only_where_both_sides_have_several_runs():
    records = {"GPDP": [_seed(10.0, [9, 11]), _seed(20.0, [19, 21]), _seed(30.0, [29, 31])],
               "SAC-D": [_seed(15.0, [14, 16])],
               "D-QL": [_seed(5.0, [4, 6]), _seed(25.0, [24, 26])],
               "Diffusion (no guidance)": [_seed(8.0, [7, 9]), _seed(21.0, [20, 22]), _seed(25.0, [24, 26])]}
    md = poi_markdown(records)
    row = md.splitlines()[2].split(" | ")
    # SAC-D is one run: GPDP's six episodes against its two, 8 of 12 pairs higher
    assert f"{8 / 12:.2f} (episodes, vs one run)" in row[2]
    assert row[3] == f"{probability_of_improvement([10, 20, 30], [5, 25]):.2f}"  # over seeds: 4 of 6 pairs
    assert row[4].startswith("0.67 of seeds, +2 [") and row[4].endswith("(paired) |")
    assert "over training seeds" in md and "vs one run" in md and "seed by seed" in md


def _run(avg, mx, rets):
    return {"average": avg, "maximum": mx, "episodes": [{"return": r} for r in rets]}


def test_aggregate_and_claims_on_a_fixed_example():
    agg = {"SAC-S": {"normal": aggregate([_run(100.0, 120.0, [80, 120])]),
                     "shifted": aggregate([_run(50.0, 60.0, [40, 60])])},
           "GPDP": {"normal": aggregate([_run(90.0, 100.0, [80, 100]), _run(110.0, 130.0, [90, 130])]),
                    "shifted": aggregate([_run(70.0, 80.0, [60, 80]), _run(30.0, 40.0, [20, 40])])}}
    g = agg["GPDP"]["normal"]
    assert g["average"] == 100.0 and g["maximum"] == 115.0 and g["best_episode"] == 130.0
    assert g["ci_over"] == "training seeds" and agg["SAC-S"]["normal"]["ci_over"].startswith("evaluation")
    assert g["ci_method"] == "Student t over 2 training-seed averages" and g["ci95"] == t_interval([90.0, 110.0])
    assert g["seed_range"] == (90.0, 110.0)
    c = {x["claim"][:3]: x["holds"] for x in claims(agg)}
    assert c == {"(1)": False, "(2)": True, "(3)": False}  # 50 vs 50; 100 >= 95; 100 is not above 100
    md = table1_markdown(agg)
    assert "(4580.6)" in md and "| Distribution shift | maximum |" in md


@pytest.mark.slow
def test_reproduce_end_to_end_tiny(tiny_sac_dir, tmp_path):
    from gpdp.reproduce import Preset, reproduce

    p = Preset("test", "tiny", dataset_size=1500, gpdp_steps=100, dql_steps=20, seeds=(0, 1), episodes=2,
               gp_points=30, hidden=(16, 16, 16))
    out = tmp_path / "rep"
    res = reproduce(p, out, behaviour=str(tiny_sac_dir), progress=False, log=lambda *_: None)
    for f in ("table.md", "results.json", "fig_shifted_rewards.png", "fig_returns.png", "dataset.npz"):
        assert (out / f).exists(), f
    rec = json.loads((out / "results.json").read_text())
    assert set(rec["aggregate"]) == {"SAC-S", "SAC-D", "GPDP", "Diffusion (no guidance)", "D-QL"}
    assert rec["behaviour_recipe"] == "SAC recipe `ours` (alpha tuned automatically, every training episode from " \
        "its own start state; SAC seed 0, 1000000 steps)"  # SACConfig's defaults
    assert rec["behaviour_recipe"] in (out / "table.md").read_text()
    assert len(rec["records"]["GPDP"]) == 2 and len(res["claims"]) == 3
    mtime = (out / "evals" / "gpdp-seed0.json").stat().st_mtime
    reproduce(p, out, behaviour=str(tiny_sac_dir), progress=False, log=lambda *_: None)  # everything reused
    assert (out / "evals" / "gpdp-seed0.json").stat().st_mtime == mtime
    # more seeds than the plan had: accepted; --evaluate-only reports the finished runs and trains nothing
    from dataclasses import replace

    logs = []
    reproduce(replace(p, seeds=(0, 1, 2)), out, behaviour=str(tiny_sac_dir), progress=False, log=logs.append,
              evaluate_only=True)
    assert not (out / "runs" / "gpdp-seed2").exists()
    assert any("gpdp-seed2 has not finished training" in line for line in logs)
    assert len(json.loads((out / "results.json").read_text())["records"]["GPDP"]) == 2
    with pytest.raises(GPDPError, match="another plan"):  # another scale is another plan
        reproduce(replace(p, gpdp_steps=200), out, behaviour=str(tiny_sac_dir), progress=False,
                  log=lambda *_: None)
    with pytest.raises(GPDPError, match="another plan"):  # other test episodes are another plan too
        reproduce(p, out, behaviour=str(tiny_sac_dir), progress=False, log=lambda *_: None, evaluate_only=True,
                  episode_seeds="authors")
    # a sweep whose file now asks for more D-QL updates: its table follows the file and leaves out the D-QL
    # agents trained to the old scale (a run extended later is not mistaken for one of the new scale)
    logs = []
    reproduce(replace(p, dql_steps=40), out, behaviour=str(tiny_sac_dir), progress=False, log=logs.append,
              evaluate_only=True, replan=True)
    assert any("dql-seed0 has not finished training to 40 updates (its agent has 20)" in line for line in logs)
    assert "D-QL" not in json.loads((out / "results.json").read_text())["records"]
    assert json.loads((out / "plan.json").read_text())["preset"]["dql_steps"] == 40
    reproduce(p, out, behaviour=str(tiny_sac_dir), progress=False, log=lambda *_: None, evaluate_only=True,
              replan=True)  # and back: every evaluation is reused
    assert len(json.loads((out / "results.json").read_text())["records"]["D-QL"]) == 2
    assert (out / "evals" / "gpdp-seed0.json").stat().st_mtime == mtime
    with pytest.raises(GPDPError, match="unknown episode seeds"):
        reproduce(p, tmp_path / "bad", behaviour=str(tiny_sac_dir), progress=False, episode_seeds="other")
    assert not (tmp_path / "bad").exists()
    # the same agents from the authors' one start state, in a folder of their own (as experiments/authors_claims.py)
    one = tmp_path / "one-start"
    (one / "runs").mkdir(parents=True)
    (one / "dataset.npz").symlink_to(out / "dataset.npz")
    for run in ("gpdp-seed0", "dql-seed0"):
        (one / "runs" / run).symlink_to(out / "runs" / run)
    reproduce(p, one, behaviour=str(tiny_sac_dir), progress=False, log=lambda *_: None, evaluate_only=True,
              curves=False, episode_seeds="authors")
    rec = json.loads((one / "results.json").read_text())
    assert rec["episode_seeds"] == "authors" and len(rec["records"]["GPDP"]) == 1
    seeds = {e["seed"] for recs in rec["records"].values() for r in recs for c in r["conditions"].values()
             for e in c["episodes"]}
    assert seeds == {2203}
    assert "episode seeds `authors`" in (one / "table.md").read_text()
    assert json.loads((out / "results.json").read_text())["episode_seeds"] == "protocol"
    # the cross-task table reads the report: its P(GPDP > X) and recovery counts are the report's own
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import tasks_table

    tasks = tmp_path / "tasks"
    assert tasks_table.main(["--out", str(tasks), "--task", f"Walker2d-v5={out / 'results.json'}",
                             "--task", f"Hopper-v5={tmp_path / 'missing.json'}"]) == 0
    md = (tasks / "table.md").read_text()
    assert "Not run yet" in md and "Hopper-v5" in md.split("Not run yet")[1].splitlines()[0]
    summary = json.loads((tasks / "tasks.json").read_text())["tasks"]
    assert summary["Hopper-v5"] is None
    res = json.loads((out / "results.json").read_text())
    agg = res["aggregate"]
    poi = summary["Walker2d-v5"]["poi"]["D-QL"]["shifted"]
    assert poi["kind"] == "seeds" and float(poi["text"]) == pytest.approx(probability_of_improvement(
        agg["GPDP"]["shifted"]["run_averages"], agg["D-QL"]["shifted"]["run_averages"]), abs=0.005)
    assert summary["Walker2d-v5"]["poi"]["SAC-D"]["shifted"]["kind"] == "episodes"  # one behaviour agent
    cell = summary["Walker2d-v5"]["algorithms"]["GPDP"]["shifted"]
    assert cell["ci95"] == pytest.approx(t_interval(agg["GPDP"]["shifted"]["run_averages"]))
    assert cell["ci_method"].startswith("Student t over 2 training-seed averages")
    gpdp_row = next(ln for ln in (out / "table.md").read_text().splitlines() if ln.startswith("| GPDP | ")
                    and ln.count("|") == 7)
    r = summary["Walker2d-v5"]["algorithms"]["GPDP"]["recovery"]
    assert gpdp_row.endswith(f"| {r['recovered']}/{r['episodes']} |")
    assert (tasks / "fig_tasks.png").stat().st_size > 1000
    with pytest.raises(SystemExit) as exc:  # no "=": argparse's usage error, exit status 2
        tasks_table.main(["--out", str(tasks), "--task", "Walker2d-v5"])
    assert exc.value.code == 2


def test_curves_table_and_figure(tmp_path):
    from gpdp.report import curves_markdown, plot_curves

    pts = [{"algorithm": a, "training_seed": s, "updates": u,
            "conditions": {"normal": {"average": 100.0 * u / 50_000 + s}, "shifted": {"average": 10.0 * s}}}
           for a in ("GPDP", "D-QL") for s in (1, 2) for u in (50_000, 100_000)]
    md = curves_markdown(pts)
    assert md.splitlines()[0] == "| algorithm | seed | 50k | 100k |"
    assert "| GPDP | 2 | 102 / 20 | 202 / 20 |" in md
    plot_curves(pts, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_recovery_table_splits_the_shifted_episode_at_the_failure_window():
    from gpdp.report import recovery_markdown

    walk = [4.0] * 301 + [1.0] * 99 + [4.0] * 600  # recovers
    fall = [4.0] * 301 + [1.0] * 99 + [0.0] * 600  # stays down
    window = {"joints": [3, 4, 5], "first_step": 301, "num_steps": 99}
    recs = {"A": [{"conditions": {"shifted": {"episodes": [{"rewards": walk}, {"rewards": fall}], "shift": window}}}]}
    row = recovery_markdown(recs).splitlines()[2]
    assert row == "| A | 1204 | 99 | 1200 | 2400 | 1/2 |"


def test_recovery_split_and_figure_use_the_records_own_failure_window(tmp_path):
    """A run evaluated with `--shift-start 101 --shift-steps 49` is split at steps 101 and 150, not at the
    default 301 / 400; records of two windows cannot be split at one."""
    from gpdp.report import plot_shifted_rewards, recovery_markdown, recovery_split

    window = {"joints": [3, 4, 5], "first_step": 101, "num_steps": 49}
    ep = [3.0] * 101 + [1.0] * 49 + [2.0] * 850
    shifted = {"episodes": [{"rewards": ep, "return": sum(ep), "seed": 1}], "shift": window}
    r = recovery_split([{"conditions": {"shifted": shifted}}])
    assert (r["before"], r["during"], r["after"]) == (303.0, 49.0, 1700.0) and r["recovered"] == 1
    assert "| before (t < 101) | during (101 <= t < 150) |" in recovery_markdown({"A": [{"conditions": {
        "shifted": shifted}}]})
    plot_shifted_rewards({"A": shifted}, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
    other = dict(shifted, shift=dict(window, first_step=301))
    with pytest.raises(GPDPError, match="2 different failures"):
        recovery_split([{"conditions": {"shifted": shifted}}, {"conditions": {"shifted": other}}])


def test_dql_selection_on_test_picks_the_best_normal_snapshot_per_seed(tmp_path, monkeypatch):
    """The authors' D-QL column: per seed the checkpoint with the best normal average on the test episodes."""
    import json

    from gpdp import reproduce as rp

    runs = tmp_path / "runs"
    for seed in (0, 1):
        (runs / f"dql-seed{seed}").mkdir(parents=True)
        (runs / f"dql-seed{seed}" / "agent.json").write_text(json.dumps({"trained_steps": 150_000}))

    def rec(seed, normal, shifted):
        return {"algorithm": "D-QL", "training_seed": seed,
                "conditions": {"normal": {"average": normal}, "shifted": {"average": shifted}}}

    final = [rec(0, 4000.0, 1500.0), rec(1, 4100.0, 1600.0)]
    points = [{"algorithm": "D-QL", "run": "dql-seed0", "updates": 50_000, **rec(0, 4200.0, 1300.0)},
              {"algorithm": "D-QL", "run": "dql-seed0", "updates": 100_000, **rec(0, 4150.0, 1900.0)},
              {"algorithm": "D-QL", "run": "dql-seed1", "updates": 50_000, **rec(1, 3000.0, 2000.0)},
              {"algorithm": "GPDP", "run": "gpdp-seed1", "updates": 50_000, **rec(1, 9999.0, 9999.0)}]
    evaluated = []

    def fake_eval(f, algo, seed, make, *args, **kwargs):
        evaluated.append((f.name, seed))
        make(0)  # loads the snapshot the training loop wrote
        return rec(seed, 4200.0, 1300.0)

    from gpdp.agents import diffusion_ql
    from gpdp.agents.base import snapshot_dir

    (snapshot_dir(runs / "dql-seed0", 50_000)).mkdir(parents=True)
    loaded = []
    monkeypatch.setattr(diffusion_ql.DQLPolicy, "load", classmethod(lambda cls, d, **kw: loaded.append(d)))
    monkeypatch.setattr(rp, "evaluation_cached", fake_eval)
    chosen = rp.select_on_test(final, points, runs, "Walker2d-v5", 10, "protocol", tmp_path, False, print, {})
    assert [c["updates"] for c in chosen] == [50_000, 150_000]  # seed 0: the 50k snapshot; seed 1: its final agent
    assert evaluated == [("dql-selected-seed0-step-50000.json", 0)]  # only a snapshot needs its full evaluation
    assert loaded == [runs / "dql-seed0" / "snapshots" / "step-0050000"] and loaded[0].is_dir()
    assert all(c["algorithm"] == "D-QL (selected on test)" for c in chosen)
    assert chosen[1]["conditions"]["shifted"]["average"] == 1600.0


def test_a_cached_evaluation_is_redone_when_its_agent_or_settings_change(tmp_path):
    """A run trained further (or refitted, or replaced) after its evaluation must not keep the old record: the
    cache is keyed by the digests of the agent's files and by the evaluation's settings."""
    from gpdp.reproduce import evaluation_cached

    class Still:  # zero torques: a cheap, deterministic policy
        def act(self, obs):
            return np.zeros((len(obs), 3), np.float32)

    made = []

    def make(s):
        made.append(s)
        return Still()

    agent = tmp_path / "run"
    agent.mkdir()
    (agent / "agent.msgpack").write_bytes(b"weights at 100k updates")
    (agent / "agent.json").write_text("{}")
    f = tmp_path / "evals" / "gpdp-seed0.json"
    f.parent.mkdir()
    logs = []

    def cached(episodes=1, settings=None):
        return evaluation_cached(f, "GPDP", 0, make, "Hopper-v5", episodes, "protocol", False, logs.append,
                                 "evaluating", source=agent, settings=settings or {"guide_last_step": False})

    first = cached()
    assert len(made) == 1 and first["evaluated_on"]["agent_files"].keys() == {"agent.msgpack", "agent.json"}
    assert cached() == first and len(made) == 1  # same agent, same settings: read back
    (agent / "agent.msgpack").write_bytes(b"weights at 300k updates")  # trained further
    again = cached()
    assert len(made) == 2 and again["evaluated_on"] != first["evaluated_on"]
    assert any("another agent" in m for m in logs)
    cached(settings={"guide_last_step": True})  # other sampler settings
    cached(episodes=2)  # other episodes
    assert len(made) == 4
    rec = json.loads(f.read_text())
    del rec["evaluated_on"]  # a record from before the key existed cannot be trusted either
    f.write_text(json.dumps(rec))
    cached(episodes=2)
    assert len(made) == 5 and len(json.loads(f.read_text())["conditions"]["shifted"]["episodes"]) == 2


def test_dql_selection_on_test_is_refused_for_the_shipped_preset(tmp_path):
    import pytest

    from gpdp.errors import GPDPError
    from gpdp.reproduce import PRESETS, reproduce

    with pytest.raises(GPDPError, match="snapshots"):
        reproduce(PRESETS["shipped"], tmp_path / "out", dql_select_on_test=True)
    assert not (tmp_path / "out").exists()
