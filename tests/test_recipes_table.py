"""experiments/recipes_table.py: the behaviour-recipe campaign's table, from made-up task reports whose numbers
are chosen so that every cell, count, probability and the decision can be checked by hand."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import recipes_table  # noqa: E402

WINDOW = {"joints": [3, 4, 5], "first_step": 3, "num_steps": 2}  # a short failure so the episodes are 10 steps
RECIPES = ("ours", "authors", "alpha-0.2")
# GPDP's shifted average per behaviour seed; every baseline's shifted average is BASE (SAC-D's is the best)
GPDP_SHIFTED = {"ours": (1000.0, 1100.0, 1200.0), "authors": (2000.0, 2500.0, 1500.0),
                "alpha-0.2": (1050.0, 1150.0, 1900.0)}
BASE = {"SAC-S": 1700.0, "SAC-D": 1800.0, "D-QL": 1600.0, "Diffusion (no guidance)": 900.0}


def condition(average: float, recovered: int | None = None, shifted: bool = False) -> dict:
    """30 episodes averaging `average`: the first 10 at average + 30 (so the protocol's 10 average that), the
    other 20 at average - 15; with `recovered` the first that many episodes walk again after the window."""
    returns = [average + 30.0] * 10 + [average - 15.0] * 20
    eps = []
    for i, r in enumerate(returns):
        after = 4.0 if recovered is not None and i < recovered else 0.0
        eps.append({"seed": i, "return": r, "length": 10, "rewards": [4.0] * 3 + [1.0] * 2 + [after] * 5})
    out = {"average": float(np.mean(returns)), "episodes": eps, "policy_rows": 16}
    if shifted:
        out["shift"] = WINDOW
    return out


def report(recipe: str, seed: int, runs: int = 1) -> dict:
    records = {}
    for algo in ("SAC-S", "SAC-D", "D-QL", "Diffusion (no guidance)", "GPDP"):
        g = algo == "GPDP"
        shifted = GPDP_SHIFTED[recipe][seed] if g else BASE[algo]
        records[algo] = [{"algorithm": algo, "training_seed": 0,
                          "conditions": {"normal": condition(4000.0 + seed),
                                         "shifted": condition(shifted, recovered=seed + 2 if g else 0, shifted=True)}}
                         ] * runs
    return {"kind": "gpdp-reproduce", "git_commit": "abc1234", "created": "2026-12-18T00:00:00+00:00",
            "machine": {"cpus": 2, "processor": "x86_64"}, "profile": "recommended", "episode_seeds": "protocol",
            "preset": {"dataset_size": 1000, "gpdp_steps": 100, "dql_steps": 100, "episodes": 30}, "records": records}


def campaign(tmp_path: Path, skip: tuple[str, ...] = ()) -> Path:
    labels = [f"{r}-sac{s}" for r in RECIPES for s in range(3)]
    lines = ["tasks = [" + ", ".join(f'"{x}"' for x in labels) + "]"]
    for label in labels:
        recipe, seed = label.rsplit("-sac", 1)
        folder = tmp_path / label
        lines += [f'[task."{label}"]', 'env = "Walker2d-v5"', f'out = "{folder}"']
        if label not in skip:
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "results.json").write_text(json.dumps(report(recipe, int(seed))))
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("\n".join(lines) + "\n")
    return sweep


def reference(tmp_path: Path, averages=(1400.0, 1500.0, 1300.0)) -> Path:
    res = report("ours", 0)
    res["records"]["GPDP"] = [{"training_seed": s, "conditions": {"shifted": condition(a, shifted=True)}}
                              for s, a in enumerate(averages)]
    f = tmp_path / "ref.json"
    f.write_text(json.dumps(res))
    return f


def run(tmp_path, sweep, ref=None, capsys=None):
    out = tmp_path / "table"
    argv = ["--sweep", str(sweep), "--out", str(out), "--reference", f"one dataset={ref or tmp_path / 'none.json'}"]
    return recipes_table.main(argv), out


def test_an_unfinished_campaign_lists_what_is_missing_and_decides_nothing(tmp_path):
    # alpha-0.2's seed 0 fails claim (1) (1050 against SAC-D's 1800) and seed 1 fails too: without seed 0 one
    # failure of two leaves the rule open
    rc, out = run(tmp_path, campaign(tmp_path, skip=("alpha-0.2-sac0",)))
    assert rc == 0
    md = (out / "table.md").read_text()
    assert "Not evaluated yet (1 of 9): alpha-0.2-sac0." in md
    rec = json.loads((out / "results.json").read_text())
    assert rec["missing"] == ["alpha-0.2-sac0"] and len(rec["tasks"]) == 8
    assert rec["decision"]["outcome"] == "undecided"
    assert rec["decision"]["recipes"]["alpha-0.2"]["state"] == "undecided"
    assert rec["decision"]["recipes"]["alpha-0.2"]["why"].startswith("2 of 3 behaviour agents evaluated")
    # the authors' recipe is complete and so is the reference: it is decided already
    assert rec["decision"]["recipes"]["authors"]["state"] == "qualifies"
    assert "| alpha-0.2 | 2 of 3 |" in md


def test_a_recipe_that_fails_claim_1_on_two_agents_is_out_before_its_third_is_evaluated(tmp_path):
    # seeds 0 and 1 of alpha-0.2 both fail: no third agent can give it claim (1) on 2 of 3
    rc, out = run(tmp_path, campaign(tmp_path, skip=("alpha-0.2-sac2", "ours-sac0")))
    assert rc == 0
    d = json.loads((out / "results.json").read_text())["decision"]
    a = d["recipes"]["alpha-0.2"]
    assert a["state"] == "does not qualify" and a["early"] and a["claim1"] == "0 of 2"
    assert a["why"].startswith("claim (1) fails on 2 of its 2 behaviour agents evaluated")
    # the authors' recipe waits for the reference's missing agent, so the outcome does too
    assert d["recipes"]["authors"]["state"] == "undecided" and d["outcome"] == "undecided"
    md = (out / "table.md").read_text()
    assert "- `alpha-0.2`: does not qualify: claim (1) fails on 2 of its 2" in md
    # once the authors' recipe is out as well (its seed 0 made to fail beside its seed 2), the default stays
    # although the reference is still incomplete
    rep = report("authors", 0)
    rep["records"]["GPDP"][0]["conditions"]["shifted"] = condition(1000.0, recovered=2, shifted=True)
    (tmp_path / "authors-sac0" / "results.json").write_text(json.dumps(rep))
    rc, out = run(tmp_path, tmp_path / "sweep.toml")
    d = json.loads((out / "results.json").read_text())["decision"]
    assert rc == 0 and d["recipes"]["authors"]["early"] and d["recipes"]["authors"]["claim1"] == "1 of 3"
    assert d["outcome"] == "no recipe qualifies: the default (ours) stays"


def test_every_number_of_a_finished_campaign_by_hand(tmp_path):
    rc, out = run(tmp_path, campaign(tmp_path), reference(tmp_path))
    assert rc == 0
    rec = json.loads((out / "results.json").read_text())
    md = (out / "table.md").read_text()
    rows = {r["label"]: r for r in rec["tasks"]}
    a1 = rows["authors-sac1"]
    # all 30 episodes average the designed value, the protocol's first 10 sit 30 above it
    assert a1["algorithms"]["GPDP"]["all"]["shifted"]["average"] == pytest.approx(2500.0)
    assert a1["algorithms"]["GPDP"]["first"]["shifted"]["average"] == pytest.approx(2530.0)
    assert a1["gpdp_recovery"] == pytest.approx({**a1["gpdp_recovery"], "recovered": 3, "episodes": 30})
    all30, first10 = md.split("## All 30 episodes")[1].split("## The protocol's first 10 episodes")
    assert ("| authors | 1 | 4001 / 1800 | 4001 / 2500 | 4001 / 900 | 4001 / 1600 | 3/30 | "
            "holds (2500 vs SAC-D 1800) |") in all30
    assert ("| authors | 1 | 4031 / 1830 | 4031 / 2530 | 4031 / 930 | 4031 / 1630 | 3/10 | "
            "holds (2530 vs SAC-D 1830) |") in first10
    # claim (1) against SAC-D's 1800: ours 0 of 3, authors 2 of 3 (1500 fails), alpha-0.2 1 of 3 (1900)
    s = rec["recipes"]
    assert [s[r]["claim1"]["holds"] for r in RECIPES] == [0, 2, 1]
    assert s["authors"]["cells"]["GPDP/shifted"]["mean"] == pytest.approx(2000.0)
    assert s["authors"]["cells"]["GPDP/shifted"]["ci95"] == pytest.approx(
        recipes_table.bootstrap_ci([2000.0, 2500.0, 1500.0]))
    assert s["ours"]["gpdp_recovered"]["mean"] == pytest.approx(3.0)  # 2, 3, 4 episodes
    # P(GPDP on the recipe > GPDP on ours) over the 9 pairs: authors all 9; alpha-0.2: 1050 beats 1000 (1 pair),
    # 1150 beats 1000 and 1100 (2), 1900 beats all three (3): 6 of 9
    assert s["authors"]["against_reference"]["p_above"] == 1.0
    assert s["alpha-0.2"]["against_reference"]["p_above"] == pytest.approx(6 / 9)
    assert s["alpha-0.2"]["against_reference"]["difference"] == pytest.approx(np.mean([1050, 1150, 1900]) - 1100)
    assert "| authors | 3 of 3 |" in md and "| 2 of 3 | 1.00 | +900 [" in md
    # the decision: authors has claim (1) on 2 of 3 and an interval above ours' 1100; alpha-0.2 has 1 of 3
    d = rec["decision"]
    assert d["recipes"]["authors"]["state"] == "qualifies"
    assert d["recipes"]["alpha-0.2"]["state"] == "does not qualify"
    assert not d["recipes"]["alpha-0.2"]["claim1_ok"]
    assert d["outcome"] == "authors replaces the default" and "Outcome: **authors replaces the default**." in md
    # variance between behaviour seeds: the three recipes' sample variances pooled with equal weights; episode
    # noise is the episodes' variance (10 at +30, 20 at -15) over 30, the same in every run
    raw = np.mean([np.var(GPDP_SHIFTED[r], ddof=1) for r in RECIPES])
    noise = np.var([30.0] * 10 + [-15.0] * 20, ddof=1) / 30
    v = rec["variance"]["behaviour_seeds"]
    assert v["variance_of_averages"] == pytest.approx(raw) and v["episode_noise"] == pytest.approx(noise)
    assert v["between_seeds"] == pytest.approx(raw - noise) and v["runs"] == 9 and v["groups"] == 3
    t = rec["variance"]["training_seeds"]
    assert t["variance_of_averages"] == pytest.approx(np.var([1400, 1500, 1300], ddof=1)) and t["groups"] == 1
    assert rec["variance"]["training_seed_sources"]["one dataset"]["averages"] == pytest.approx([1400, 1500, 1300])
    assert (out / "fig_recipes.png").stat().st_size > 1000
    assert rec["tasks"][0]["algorithms"]["GPDP"]["returns"]["shifted"][:2] == [1030.0, 1030.0]


def test_a_campaign_where_no_recipe_qualifies_keeps_the_default(tmp_path, monkeypatch):
    monkeypatch.setitem(GPDP_SHIFTED, "authors", (1000.0, 1900.0, 1950.0))  # claim on 2 of 3, interval reaches 1000
    monkeypatch.setitem(GPDP_SHIFTED, "alpha-0.2", (900.0, 1000.0, 1050.0))
    rc, out = run(tmp_path, campaign(tmp_path))
    rec = json.loads((out / "results.json").read_text())
    assert rc == 0
    assert rec["decision"]["recipes"]["authors"]["claim1_ok"]
    assert not rec["decision"]["recipes"]["authors"]["above_reference_ok"]
    assert rec["decision"]["outcome"] == "no recipe qualifies: the default (ours) stays"
    assert rec["variance"]["training_seeds"] is None  # no reference report: the table says so
    assert "| GPDP's training seed | - | - | - | - | not enough runs |" in (out / "table.md").read_text()


def test_bad_input_is_an_error_that_writes_nothing(tmp_path, capsys):
    sweep = campaign(tmp_path)
    bad = tmp_path / "authors-sac1" / "results.json"
    bad.write_text(json.dumps(report("authors", 1, runs=2)))
    rc, out = run(tmp_path, sweep)
    assert rc == 2 and "SAC-S has 2 training runs" in capsys.readouterr().err
    assert not out.exists()
    bad.write_text("{not json")
    assert run(tmp_path, sweep)[0] == 2 and "is not valid JSON" in capsys.readouterr().err
    sweep.write_text('tasks = ["walker"]\n[task.walker]\nout = "x"\n')
    assert run(tmp_path, sweep)[0] == 2 and "is not RECIPE-sacSEED" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # argparse's usage error: exit status 2, the form in the message
        recipes_table.main(["--sweep", str(sweep), "--reference", "no-equals-sign"])
    assert exc.value.code == 2 and "expects NAME=RESULTS_JSON, got 'no-equals-sign'" in capsys.readouterr().err
    assert not out.exists()


def test_a_recipe_with_no_agent_evaluated_is_undecided(tmp_path):
    rc, out = run(tmp_path, campaign(tmp_path, skip=tuple(f"alpha-0.2-sac{s}" for s in range(3))))
    d = json.loads((out / "results.json").read_text())["decision"]
    assert rc == 0 and d["recipes"]["alpha-0.2"]["state"] == "undecided" and d["outcome"] == "undecided"
    assert d["recipes"]["alpha-0.2"]["why"].startswith("0 of 3 behaviour agents evaluated")


def write_control(tmp_path: Path, label: str, average: float) -> Path:
    """A task's control evaluation of its GPDP run (the record `gpdp evaluate --out` writes), 30 episodes."""
    folder = tmp_path / label
    f = folder / "control" / "gpdp-shifted.json"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(json.dumps({"kind": "gpdp-evaluation", "policy": f"gpdp:{folder / 'runs' / 'gpdp-seed0'}",
                             "conditions": {"shifted": condition(average, recovered=1, shifted=True)}}))
    return f


def test_control_evaluations_settle_the_interval_half_of_the_rule_before_the_rows(tmp_path):
    # alpha-0.2's seed 0 and the reference's seed 0 wait for their D-QL runs; their controls give GPDP 1050 and
    # 1000. alpha-0.2 then has 1050, 1150, 1900 (mean 1367, the bootstrap's lower end its lowest agent, 1050)
    # against ours' 1000, 1100, 1200 (mean 1100): the interval does not exclude 1100, so alpha-0.2 is out
    sweep = campaign(tmp_path, skip=("alpha-0.2-sac0", "ours-sac0"))
    write_control(tmp_path, "alpha-0.2-sac0", 1050.0)
    write_control(tmp_path, "ours-sac0", 1000.0)
    rc, out = run(tmp_path, sweep)
    rec = json.loads((out / "results.json").read_text())
    a = rec["decision"]["recipes"]["alpha-0.2"]
    assert rc == 0 and a["state"] == "does not qualify" and a["early"] and not a["above_reference_ok"]
    assert a["gpdp_shifted"] == pytest.approx(np.mean([1050, 1150, 1900]))
    assert a["reference_mean"] == pytest.approx(1100)
    assert a["ci95"] == pytest.approx(recipes_table.bootstrap_ci([1050.0, 1150.0, 1900.0]))
    assert a["controls"] == ["alpha-0.2-sac0", "ours-sac0"]
    assert set(rec["controls"]) == {"alpha-0.2-sac0", "ours-sac0"} and rec["controls"]["ours-sac0"]["recovered"] == 1
    assert rec["missing"] == ["ours-sac0", "alpha-0.2-sac0"]  # the rows themselves are still missing
    assert "standing in for their rows" in (out / "table.md").read_text()
    # a control that would put the interval above the reference decides nothing before the rows: claim (1) on
    # the missing row is not known without its D-QL run
    write_control(tmp_path, "alpha-0.2-sac0", 5000.0)
    rc, out = run(tmp_path, sweep)
    assert json.loads((out / "results.json").read_text())["decision"]["recipes"]["alpha-0.2"]["state"] == "undecided"
    # a control of another run is an error, not a stand-in
    f = write_control(tmp_path, "alpha-0.2-sac0", 1050.0)
    f.write_text(f.read_text().replace("alpha-0.2-sac0/runs", "alpha-0.2-sac1/runs"))
    assert run(tmp_path, sweep)[0] == 2
