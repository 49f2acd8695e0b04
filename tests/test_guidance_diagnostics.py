"""experiments/guidance_diagnostics.py: where GPDP's guidance acts, along the protocol's own trajectories."""

import json
import sys
from pathlib import Path

import pytest
from conftest import make_dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import guidance_diagnostics  # noqa: E402

import gpdp  # noqa: E402


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    out = tmp_path_factory.mktemp("diag") / "gpdp-run"
    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    gpdp.train_gpdp(ds, out, steps=20, hidden=(16, 16, 16), gp_points=30, gp_max_iter=20, num_action_samples=4,
                    updates_per_dispatch=10, checkpoint_every=10, log_every=10, progress=False)
    return out


def test_the_diagnostics_follow_the_evaluations_own_episodes(agent, tmp_path):
    """The recorded trajectories are the protocol evaluation's: the same returns episode by episode, the
    failure's phases split as the records split them, and the guidance's effect measured against the unguided
    networks with the same noise."""
    d = guidance_diagnostics.run(agent, episodes=3)
    ev = gpdp.evaluate(gpdp.load_policy(f"gpdp:{agent}"), condition="both", episodes=3)
    for cond in ("normal", "shifted"):
        assert [e["return"] for e in d["conditions"][cond]["episodes"]] == \
            [e["return"] for e in ev[cond]["episodes"]], cond
    shifted = d["conditions"]["shifted"]
    assert {"before", "during", "after"} <= set(shifted["summary"])
    assert shifted["summary"]["during"]["steps"] == 3 * 99 and shifted["summary"]["before"]["steps"] == 3 * 301
    walks = sum(e["phases"]["walks_again"] for e in shifted["episodes"])
    assert shifted["walks_again"] == walks
    split = {k: s["steps"] for k, s in shifted["summary"].items() if k.startswith("after, walks again")}
    assert sum(split.values()) == shifted["summary"]["after"]["steps"]
    for s in shifted["summary"].values():
        assert 0.0 <= s["var_ratio"] <= 1.0 + 1e-6 and 0.0 < s["weight"] <= 1.0 and s["dist_to_unguided"] >= 0.0
    cfg = json.loads((agent / "agent.json").read_text())["config"]  # the noise-free last step unguided
    assert len(d["guided_step_variances"]) == cfg["num_diffusion_steps"] - (0 if cfg["guide_last_step"] else 1)


def test_the_command_writes_each_agents_record_and_the_table_and_compares_with_a_protocol_record(agent, tmp_path,
                                                                                                  capsys):
    records = tmp_path / "curve"
    records.mkdir()
    d = guidance_diagnostics.run(agent, episodes=2)
    fake = {"episode_seeds": "protocol", "evaluated_on": {"agent_files": d["agent_files"]},
            "evaluated": {"machine": {"cpu_id": "some CPU"}},
            "conditions": {c: {"episodes": [{"seed": e["seed"], "return": e["return"] + (i == 1)}
                                            for i, e in enumerate(d["conditions"][c]["episodes"])]}
                           for c in ("normal", "shifted")}}
    (records / "final-gpdp.json").write_text(json.dumps(fake))
    out = tmp_path / "diagnostics"
    assert guidance_diagnostics.main([str(agent), "--episodes", "2", "--records", str(records),
                                      "--out-dir", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["gpdp-run-20-updates.json", "table.md"]
    assert json.loads((out / "gpdp-run-20-updates.json").read_text())["record_check"]["shifted"] == {
        "episodes": 2, "same_return": 1, "record_average": d["conditions"]["shifted"]["average"] + 0.5}
    table = (out / "table.md").read_text()
    assert "| gpdp-run, 20 updates | normal, all |" in table and "| shifted, during |" in table
    assert "normal 1/2 the same; shifted 1/2 the same (record evaluated on some CPU)" in table
    with pytest.raises(SystemExit) as exc:  # one --out file for two agents: a usage error, nothing written
        guidance_diagnostics.main([str(agent), str(agent), "--out", str(tmp_path / "x.json")])
    assert exc.value.code == 2 and not (tmp_path / "x.json").exists()
    assert "--out takes one agent" in capsys.readouterr().err


def test_an_intervention_guides_only_the_steps_it_names_and_is_compared_per_episode(agent, tmp_path, capsys):
    """`--guide-at` past the episodes' end is the unguided networks' own evaluation, episode by episode; a
    window in between acts guided there only; `--paired` sets each variant against both."""
    never = guidance_diagnostics.run(agent, episodes=2, guide_at=(1000, None))
    ev = gpdp.evaluate(gpdp.load_policy(f"diffusion:{agent}"), condition="both", episodes=2)
    for cond in ("normal", "shifted"):
        assert [e["return"] for e in never["conditions"][cond]["episodes"]] == \
            [e["return"] for e in ev[cond]["episodes"]], cond
    every = guidance_diagnostics.run(agent, episodes=2)
    after = guidance_diagnostics.run(agent, episodes=2, guide_at=(400, None))
    before = [e["phases"]["before"] for e in after["conditions"]["shifted"]["episodes"]]
    assert before == [e["phases"]["before"] for e in never["conditions"]["shifted"]["episodes"]]  # unguided to 400
    for name, d in (("every", every), ("never", never), ("after", after)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "d.json").write_text(json.dumps(d))
    assert guidance_diagnostics.main(["--paired", *(str(tmp_path / n) for n in ("every", "never", "after")),
                                      "--out", str(tmp_path / "paired.md")]) == 0
    rows = [r for r in (tmp_path / "paired.md").read_text().splitlines() if r.startswith("| gpdp-run")]
    assert [r.split(" | ")[1] for r in rows] == ["guided at every step", "unguided at every step",
                                                 "guided from step 400"]
    assert rows[0].split(" | ")[-1] == "0 |" and rows[1].split(" | ")[-2] == "0"
    for bad in ("400", "5:3", "-1:", "a:b"):
        with pytest.raises(guidance_diagnostics.GPDPError, match="--guide-at takes FIRST:END"):
            guidance_diagnostics.parse_guide_at(bad)
    assert guidance_diagnostics.parse_guide_at("0:400") == (0, 400)
