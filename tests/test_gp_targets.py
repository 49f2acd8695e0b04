"""experiments/gp_targets.py: the GP-target comparison's table, from made-up evaluations whose numbers are chosen
so that every average, fall count, paired difference, claim and the sign test can be checked by hand."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import gp_targets  # noqa: E402

WINDOW = {"joints": [3, 4, 5], "first_step": 3, "num_steps": 2}  # episodes of 10 steps, failure at steps 3-4


def condition(returns: list[float], lengths: list[int] | None = None, walk: int = 0, shifted: bool = False) -> dict:
    """One episode per return (seeds 0, 1, ...); with `walk` the first that many shifted episodes walk again."""
    lengths = lengths or [10] * len(returns)
    eps = [{"seed": i, "return": r, "length": n, "rewards": [4.0] * 3 + [1.0] * 2 + [4.0 if i < walk else 0.0] * 5}
           for i, (r, n) in enumerate(zip(returns, lengths, strict=True))]
    out = {"average": sum(returns) / len(returns), "episodes": eps}
    if shifted:
        out["shift"] = WINDOW
    return out


def gpdp(normal, shifted, normal_lengths=None, walk=0) -> dict:
    return {"normal": condition(normal, normal_lengths), "shifted": condition(shifted, walk=walk, shifted=True)}


def task(tmp_path: Path, label: str, table: bool = True) -> Path:
    """A task whose altered-target GPDP falls twice and scores 100 / 200 / 300 shifted; the refitted one falls
    never and scores 50 more on every shifted episode."""
    folder = tmp_path / label
    folder.mkdir()
    altered = gpdp([400.0, 400.0, 100.0], [100.0, 200.0, 300.0], normal_lengths=[10, 4, 3])
    if table:
        recs = {"GPDP": [{"conditions": altered}]}
        for algo, avg in (("SAC-S", 180.0), ("SAC-D", 240.0), ("D-QL", 210.0)):
            recs[algo] = [{"conditions": {"shifted": {"average": avg}}}]
        (folder / "results.json").write_text(json.dumps({"kind": "gpdp-reproduce", "records": recs}))
    else:
        (folder / "control").mkdir()
        for c in ("normal", "shifted"):
            rec = {"kind": "gpdp-evaluation", "policy": f"gpdp:{folder}/runs/gpdp-seed0", "conditions": {c: altered[c]}}
            (folder / "control" / f"gpdp-{c}.json").write_text(json.dumps(rec))
    out = folder / gp_targets.VARIANT
    out.mkdir()
    new = {"kind": "gpdp-evaluation", "machine": {"cpu_model": "CPU", "instruction_set": "ISA"},
           "versions": {"mujoco": "4.0.1"},
           "conditions": gpdp([400.0, 400.0, 400.0], [150.0, 250.0, 350.0], walk=2)}
    (out / "evaluation.json").write_text(json.dumps(new))
    return folder


@pytest.fixture
def short_episodes(monkeypatch):
    monkeypatch.setattr(gp_targets, "HORIZON", 10)


def test_a_row_pairs_the_two_targets_on_the_same_episodes(tmp_path, short_episodes):
    folder = task(tmp_path, "ours-sac0")
    r = gp_targets.row("ours-sac0", folder, folder / gp_targets.VARIANT / "evaluation.json")
    assert r["altered"]["normal"] == pytest.approx(300.0) and r["dataset"]["normal"] == pytest.approx(400.0)
    assert (r["altered"]["normal_falls"], r["dataset"]["normal_falls"]) == (2, 0)
    assert r["altered"]["shifted"] == pytest.approx(200.0) and r["dataset"]["shifted"] == pytest.approx(250.0)
    assert (r["altered"]["walks_again"], r["dataset"]["walks_again"]) == (0, 2)
    d = r["shifted_difference"]
    assert d["mean"] == pytest.approx(50.0) and d["ci95"] == pytest.approx([50.0, 50.0]) and d["share_above"] == 1.0
    # SAC-D's 240 is the best baseline: 200 fails claim (1), 250 holds it
    assert r["best_baseline"] == "SAC-D" and r["claim1"] == {"altered": False, "dataset": True}


def test_the_control_evaluations_stand_in_for_a_missing_table(tmp_path, short_episodes):
    folder = task(tmp_path, "alpha-0.2-sac0", table=False)
    r = gp_targets.row("alpha-0.2-sac0", folder, folder / gp_targets.VARIANT / "evaluation.json")
    assert r["altered"]["shifted"] == pytest.approx(200.0) and "control" in r["altered_source"]
    assert r["best_baseline"] is None and r["claim1"] == {"altered": None, "dataset": None}


def test_other_episode_seeds_are_an_error_not_a_pairing(tmp_path, short_episodes):
    folder = task(tmp_path, "ours-sac0")
    f = folder / gp_targets.VARIANT / "evaluation.json"
    rec = json.loads(f.read_text())
    rec["conditions"]["shifted"]["episodes"][0]["seed"] = 99
    f.write_text(json.dumps(rec))
    with pytest.raises(gp_targets.GPDPError, match="other episode seeds"):
        gp_targets.row("ours-sac0", folder, f)


def test_the_sign_test_is_the_exact_binomial():
    assert gp_targets.sign_test(9, 9) == pytest.approx(2 / 512)
    assert gp_targets.sign_test(0, 9) == pytest.approx(2 / 512)
    assert gp_targets.sign_test(7, 9) == pytest.approx(2 * (1 + 9 + 36) / 512)
    assert gp_targets.sign_test(5, 10) == 1.0


def test_summary_only_writes_the_table_of_what_exists(tmp_path, short_episodes):
    for label in ("ours-sac0", "ours-sac1"):
        task(tmp_path, label)
    lines = ['tasks = ["ours-sac0", "ours-sac1", "ours-sac2"]']
    for label in ("ours-sac0", "ours-sac1", "ours-sac2"):
        lines += [f'[task."{label}"]', f'out = "{tmp_path / label}"']
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("\n".join(lines) + "\n")
    assert gp_targets.main(["--sweep", str(sweep), "--summary-only"]) == 0
    res = json.loads((tmp_path / "gp-targets.json").read_text())
    s = res["summary"]
    assert res["missing"] == ["ours-sac2"] and s["agents"] == 2
    assert s["shifted"]["difference_mean"] == pytest.approx(50.0) and s["shifted"]["dataset_higher"] == 2
    assert s["normal_falls"] == {"altered": 4, "dataset": 0} and s["claim1"] == {"altered": 0, "dataset": 2}
    table = (tmp_path / "gp-targets.md").read_text()
    assert "Not evaluated yet: ours-sac2." in table and "| `ours-sac0` | 300.0 / 400.0 | 2 / 0 |" in table
    assert gp_targets.main(["--sweep", str(sweep), "--tasks", "nope", "--summary-only"]) == 2
