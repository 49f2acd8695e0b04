"""experiments/recipe_traits.py: each dataset trait on a hand-made dataset whose value is known, the rank
correlations and the Bonferroni verdict, and the errors."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import recipe_traits  # noqa: E402

from gpdp.collect import EXPERT, MEDIUM  # noqa: E402
from gpdp.data import OfflineDataset  # noqa: E402


def episode(length, source, height=1.25, pitch=0.0, dip_at=None, fall=False, action=0.0, reward=1.0):
    obs = np.zeros((length, 3), np.float32)
    obs[:, 0], obs[:, 1] = height, pitch
    if dip_at is not None:
        obs[dip_at, 0] = 0.85  # one state with the torso low
    acts = np.full((length, 2), action, np.float32)
    term = np.zeros(length, bool)
    trunc = np.zeros(length, bool)
    (term if fall else trunc)[-1] = True
    return {"observations": obs, "actions": acts, "rewards": np.full(length, reward, np.float32),
            "next_observations": obs, "terminations": term, "truncations": trunc,
            "sources": np.full(length, source, np.int64)}


def make(tmp_path: Path, name: str = "d.npz") -> Path:
    eps = [episode(200, EXPERT, dip_at=50),               # dips at 50, runs 150 more steps: recovered
           episode(200, EXPERT, dip_at=150),              # dips at 150, only 50 more: not counted
           episode(200, EXPERT, fall=True, dip_at=10),    # dips and falls: not counted
           episode(200, EXPERT, action=1.0, reward=2.0),  # every component at the bound
           episode(200, MEDIUM, pitch=-0.95),               # tilted all along (medium half)
           episode(200, MEDIUM)]
    arrays = {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}
    ds = OfflineDataset.from_arrays(arrays, {"env_id": "Walker2d-v5", "obs_dim": 3, "action_dim": 2,
                                             "action_low": [-1, -1], "action_high": [1, 1],
                                             "source_names": ["expert", "medium"]})
    return ds.save(tmp_path / name)


def test_each_trait_by_hand(tmp_path):
    path = make(tmp_path)
    t = recipe_traits.dataset_traits(path, neighbours=4, queries=50)
    assert t["expert_episodes"] == 4 and t["transitions"] == 1200
    assert t["expert_falls"] == pytest.approx(1 / 4)
    assert t["saturated"] == pytest.approx(1 / 4)          # one expert episode of four, both components
    assert t["low_torso"] == pytest.approx(3 / 1200)       # the three dips
    assert t["tilted"] == pytest.approx(200 / 1200)        # the tilted medium episode
    assert t["expert_low_torso"] == pytest.approx(3 / 800) and t["expert_tilted"] == 0.0
    assert t["expert_dips_recovered"] == pytest.approx(100 * 1 / 4)
    assert t["expert_return_sd"] == pytest.approx(np.std([200, 200, 200, 400], ddof=1))
    assert t["expert_return"] == pytest.approx(250)
    # longer recovery windows leave no dip recovered from; a lower height threshold sees no dip at all
    assert recipe_traits.dataset_traits(path, 4, 50, recovery_steps=160)["expert_dips_recovered"] == 0
    assert recipe_traits.dataset_traits(path, 4, 50, low_torso=0.8)["low_torso"] == 0
    assert recipe_traits.dataset_traits(path, 4, 50, tilted=0.96)["tilted"] == 0


def test_action_spread_is_zero_for_one_action_per_state_and_grows_with_noise(tmp_path):
    rng = np.random.default_rng(0)
    n = 2000
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    obs[:, 0] += 1.25
    base = {"observations": obs, "next_observations": obs, "rewards": np.ones(n, np.float32),
            "terminations": np.zeros(n, bool), "truncations": np.r_[np.zeros(n - 1, bool), True],
            "sources": np.full(n, EXPERT)}
    meta = {"env_id": "Walker2d-v5", "obs_dim": 3, "action_dim": 1, "action_low": [-1], "action_high": [1]}
    spreads = []
    for noise in (0.0, 0.1, 0.3):
        acts = np.clip(0.5 * np.tanh(obs[:, :1]) + noise * rng.normal(size=(n, 1)), -1, 1).astype(np.float32)
        p = OfflineDataset.from_arrays({**base, "actions": acts}, meta).save(tmp_path / f"s{noise}.npz")
        spreads.append(recipe_traits.dataset_traits(p, neighbours=8, queries=300)["action_spread"])
    assert spreads[0] < 0.05 and spreads[0] < spreads[1] < spreads[2]
    assert spreads[2] == pytest.approx(0.3, rel=0.25)  # the noise's own sd dominates the neighbours' spread


def test_correlations_and_the_verdict():
    rows = []
    for i in range(7):
        traits = {t: float((i * 3) % 7) for t in recipe_traits.TRAITS}  # unrelated to the outcome
        traits["saturated"] = float(i)  # the outcome rises with it
        rows.append({"traits": traits, "gpdp_shifted": 1000.0 + 100 * i, "gpdp_recovered": i})
    corr = recipe_traits.correlations(rows)
    assert corr["gpdp_shifted"]["saturated"]["rho"] == pytest.approx(1.0)
    assert corr["gpdp_shifted"]["saturated"]["p"] == pytest.approx(2 / 5040)  # of 7! orders, it and its reverse
    rho, p = recipe_traits.spearman([1, 2, 3, 4, 5], [2, 1, 4, 3, 5])
    from scipy import stats
    assert rho == pytest.approx(stats.spearmanr([1, 2, 3, 4, 5], [2, 1, 4, 3, 5])[0]) and 0.1 < p < 0.3
    best = recipe_traits.best_predictor(corr)
    assert best["trait"] == "saturated" and best["predicts"]
    assert best["threshold"] == pytest.approx(0.05 / len(recipe_traits.TRAITS))
    # four datasets: rho is 1 but 2 of the 24 orders rank as perfectly (p = 1/12), so no trait is named
    corr4 = recipe_traits.correlations(rows[:4])
    best4 = recipe_traits.best_predictor(corr4)
    assert best4["p"] == pytest.approx(2 / 24)
    assert best4["rho"] == pytest.approx(1.0) and not best4["predicts"] and best4["verdict"].startswith("none does")
    assert recipe_traits.best_predictor(recipe_traits.correlations(rows[:3]))["trait"] is None


def test_the_campaign_mode_reads_the_table_and_lists_what_it_has(tmp_path, capsys):
    make(tmp_path / "ours-sac0")
    (tmp_path / "ours-sac0" / "d.npz").rename(tmp_path / "ours-sac0" / "dataset.npz")
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('tasks = ["ours-sac0", "ours-sac1"]\n'
                     f'[task.ours-sac0]\nout = "{tmp_path / "ours-sac0"}"\n'
                     f'[task.ours-sac1]\nout = "{tmp_path / "ours-sac1"}"\n')
    (tmp_path / "results.json").write_text(json.dumps({"tasks": [
        {"label": "ours-sac0", "algorithms": {"GPDP": {"all": {"shifted": {"average": 1234.0}}}},
         "gpdp_recovery": {"recovered": 5, "episodes": 30}}]}))
    assert recipe_traits.main(["--sweep", str(sweep), "--neighbours", "4", "--queries", "50"]) == 0
    rec = json.loads((tmp_path / "traits.json").read_text())
    assert [r["name"] for r in rec["rows"]] == ["ours-sac0"]
    assert rec["rows"][0]["gpdp_shifted"] == 1234.0 and rec["rows"][0]["gpdp_recovered"] == 5
    assert rec["best_predictor"]["trait"] is None  # one dataset: nothing to correlate
    assert "| ours-sac0 |" in (tmp_path / "traits.md").read_text()
    assert (tmp_path / "fig_traits.png").stat().st_size > 1000
    # errors: a dataset that is not there, a bad option; nothing is written
    out = tmp_path / "other"
    assert recipe_traits.main(["--dataset", f"x={tmp_path / 'none.npz'}", "--out", str(out)]) == 2
    assert "no dataset at" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        recipe_traits.main(["--dataset", "x", "--out", str(out)])
    assert exc.value.code == 2 and "expects NAME=PATH, got 'x'" in capsys.readouterr().err
    assert recipe_traits.main(["--sweep", str(sweep), "--neighbours", "0", "--out", str(out)]) == 2
    assert not out.exists()


def test_saved_traits_stand_in_for_a_dataset_that_is_gone_and_must_match_it(tmp_path, capsys):
    folder = tmp_path / "ours-sac0"
    make(folder)
    (folder / "d.npz").rename(folder / "dataset.npz")
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'tasks = ["ours-sac0"]\n[task.ours-sac0]\nout = "{folder}"\n')
    opts = ["--sweep", str(sweep), "--neighbours", "4", "--queries", "50"]
    assert recipe_traits.main(opts) == 0
    first = json.loads((tmp_path / "traits.json").read_text())["rows"][0]["traits"]
    saved = json.loads((folder / recipe_traits.TRAITS_FILE).read_text())
    assert saved["traits"] == first and saved["settings"]["neighbours"] == 4
    stamp = (folder / recipe_traits.TRAITS_FILE).stat().st_mtime_ns
    assert recipe_traits.main(opts) == 0  # the same traits again: the saved file is not rewritten
    assert (folder / recipe_traits.TRAITS_FILE).stat().st_mtime_ns == stamp
    (folder / "dataset.npz").unlink()  # the dataset stays on the machine that made it
    assert recipe_traits.main(opts) == 0
    row = json.loads((tmp_path / "traits.json").read_text())["rows"][0]
    assert row["traits"] == first and "saved traits" in row["dataset"]
    # other settings cannot be computed from the saved traits: the dataset is left out, and then there is none
    assert recipe_traits.main(["--sweep", str(sweep), "--neighbours", "8", "--queries", "50"]) == 2
    assert "computed with other settings" in capsys.readouterr().err
    # a GPDP run of the task that trained on another dataset than the one whose traits these are
    (folder / "runs" / "gpdp-seed0").mkdir(parents=True)
    (folder / "runs" / "gpdp-seed0" / "config.json").write_text(json.dumps({"dataset_hash": "f" * 64}))
    assert recipe_traits.main(opts) == 2
    assert "make the runs and the traits from the same dataset" in capsys.readouterr().err
    (folder / "runs" / "gpdp-seed0" / "config.json").write_text(json.dumps({"dataset_hash": first["hash"] + "0" * 56}))
    assert recipe_traits.main(opts) == 0
    # saved by an older version without a trait added since: it cannot stand in
    old = {**saved, "traits": {k: v for k, v in saved["traits"].items() if k != "expert_return"}}
    (folder / recipe_traits.TRAITS_FILE).write_text(json.dumps(old))
    assert recipe_traits.main(opts) == 2
    assert "lacks traits added since it was written (expert_return)" in capsys.readouterr().err


def control_record(policy: str, shifted: bool = True) -> dict:
    """A `gpdp evaluate` record of the shifted condition: 3 episodes that walk again after the window (steps
    3-4), one that does not."""
    up, down = [4.0, 4.0, 4.0, 1.0, 1.0] + [4.0] * 5, [4.0, 4.0, 4.0, 1.0, 1.0] + [0.0] * 5
    eps = [{"seed": i, "return": float(sum(r)), "length": 10, "rewards": r} for i, r in enumerate([up, up, up, down])]
    cond = {"average": 29.0, "episodes": eps}
    if shifted:
        cond["shift"] = {"joints": [0], "first_step": 3, "num_steps": 2}
    return {"schema": 1, "kind": "gpdp-evaluation", "policy": policy, "conditions": {"shifted": cond}}


def test_a_control_evaluation_stands_in_for_a_row_the_table_has_not_yet(tmp_path, capsys):
    sweep = tmp_path / "sweep.toml"
    lines = ['tasks = ["ours-sac0", "ours-sac1"]']
    for label in ("ours-sac0", "ours-sac1"):
        make(tmp_path / label, "dataset.npz")
        lines += [f'[task.{label}]', f'out = "{tmp_path / label}"']
    sweep.write_text("\n".join(lines) + "\n")
    (tmp_path / "results.json").write_text(json.dumps({"tasks": [
        {"label": "ours-sac0", "algorithms": {"GPDP": {"all": {"shifted": {"average": 1234.0}}}},
         "gpdp_recovery": {"recovered": 5, "episodes": 30}}]}))
    control = tmp_path / "ours-sac1" / "control" / "gpdp-shifted.json"
    control.parent.mkdir()
    control.write_text(json.dumps(control_record(f"gpdp:{tmp_path / 'ours-sac1' / 'runs' / 'gpdp-seed0'}")))
    assert recipe_traits.main(["--sweep", str(sweep), "--neighbours", "4", "--queries", "50"]) == 0
    rows = {r["name"]: r for r in json.loads((tmp_path / "traits.json").read_text())["rows"]}
    assert rows["ours-sac0"]["gpdp_source"] == "table" and rows["ours-sac0"]["gpdp_shifted"] == 1234.0
    c = rows["ours-sac1"]
    assert c["gpdp_shifted"] == pytest.approx((3 * 34 + 14) / 4) and (c["gpdp_recovered"], c["episodes"]) == (3, 4)
    assert c["gpdp_source"] == str(control)
    md = (tmp_path / "traits.md").read_text()
    assert "| ours-sac1 (control) |" in md and "| ours-sac0 |" in md and "(control): GPDP's numbers" in md
    # the table's row wins over the control once it is there
    table = json.loads((tmp_path / "results.json").read_text())
    table["tasks"].append({"label": "ours-sac1", "algorithms": {"GPDP": {"all": {"shifted": {"average": 99.0}}}},
                           "gpdp_recovery": {"recovered": 1, "episodes": 30}})
    (tmp_path / "results.json").write_text(json.dumps(table))
    assert recipe_traits.main(["--sweep", str(sweep), "--neighbours", "4", "--queries", "50"]) == 0
    rows = {r["name"]: r for r in json.loads((tmp_path / "traits.json").read_text())["rows"]}
    assert rows["ours-sac1"]["gpdp_shifted"] == 99.0 and rows["ours-sac1"]["gpdp_source"] == "table"
    # a control of another run, or without the failure, is an error that writes nothing
    table["tasks"].pop()
    (tmp_path / "results.json").write_text(json.dumps(table))
    out = tmp_path / "other"
    for bad, says in ((control_record(f"gpdp:{tmp_path / 'ours-sac0' / 'runs' / 'gpdp-seed0'}"), "not gpdp:"),
                      (control_record(f"dql:{tmp_path / 'ours-sac1' / 'runs' / 'gpdp-seed0'}"), "not gpdp:"),
                      (control_record(f"gpdp:{tmp_path / 'ours-sac1' / 'runs' / 'gpdp-seed0'}", shifted=False),
                       "no shifted episodes")):
        control.write_text(json.dumps(bad))
        capsys.readouterr()
        assert recipe_traits.main(["--sweep", str(sweep), "--neighbours", "4", "--queries", "50",
                                   "--out", str(out)]) == 2
        assert says in capsys.readouterr().err and not out.exists()
