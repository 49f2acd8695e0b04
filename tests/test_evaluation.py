import json

import numpy as np
import pytest

from gpdp.cli import main
from gpdp.envs import env_spec
from gpdp.evaluation import RandomPolicy, episode_seed, evaluate, run_episodes


@pytest.fixture(scope="module")
def random_policy():
    es = env_spec("Walker2d-v5")
    return RandomPolicy(es.action_low, es.action_high)


def test_protocol_seeds():
    assert [episode_seed(n) for n in range(3)] == [2203, 2210, 2301]
    assert episode_seed(9) == 2203 + 9 * 7**9


def test_shifted_runs_to_time_limit_and_normal_terminates(random_policy):
    shifted = evaluate(random_policy, "Walker2d-v5", "shifted", episodes=3, seed=0, progress=False)
    assert [e["length"] for e in shifted["episodes"]] == [1000, 1000, 1000]
    normal = evaluate(random_policy, "Walker2d-v5", "normal", episodes=3, seed=0, progress=False)
    assert all(e["length"] < 1000 for e in normal["episodes"])
    for rec in (shifted, normal):
        rets = [e["return"] for e in rec["episodes"]]
        assert rec["average"] == pytest.approx(np.mean(rets))
        assert rec["maximum"] == max(rets) and rec["std"] == pytest.approx(np.std(rets))
        for e in rec["episodes"]:
            assert len(e["rewards"]) == e["length"]
            assert sum(e["rewards"]) == pytest.approx(e["return"])


def test_same_seed_same_returns_other_seed_differs(random_policy):
    a = evaluate(random_policy, "Walker2d-v5", "normal", episodes=2, seed=0, progress=False)
    b = evaluate(random_policy, "Walker2d-v5", "normal", episodes=2, seed=0, progress=False)
    c = evaluate(random_policy, "Walker2d-v5", "normal", episodes=2, seed=1, progress=False)
    ra = [e["return"] for e in a["episodes"]]
    assert ra == [e["return"] for e in b["episodes"]]
    assert ra != [e["return"] for e in c["episodes"]]


def test_one_batched_call_per_step():
    calls = []

    class Counting:
        def act(self, obs):
            calls.append(obs.shape)
            return np.zeros((obs.shape[0], 6), np.float32)

    rec = evaluate(Counting(), "Walker2d-v5", "normal", episodes=4, seed=0, progress=False)
    assert len(calls) == max(e["length"] for e in rec["episodes"])
    assert set(calls) == {(4, 17)}


def test_cli_evaluate_writes_record_and_refuses_overwrite(tmp_path, capsys):
    out = tmp_path / "r.json"
    args = ["evaluate", "--policy", "random", "--episodes", "2", "--condition", "both", "--out", str(out), "--quiet"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "| random | shifted |" in text
    rec = json.loads(out.read_text())
    for cond in ("normal", "shifted"):
        c = rec["conditions"][cond]
        assert {"average", "maximum", "std", "episodes"} <= set(c)
        assert {"seed", "return", "length"} <= set(c["episodes"][0])
    assert rec["config"]["episode_seeds"] == [2203, 2210]
    assert "versions" in rec and "git_commit" in rec
    before = out.read_bytes()
    assert main(args) == 2
    assert "already exists" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_cli_rejects_bad_policy_and_shift(capsys):
    assert main(["evaluate", "--policy", "nonsense"]) == 2
    assert "unknown policy kind" in capsys.readouterr().err
    assert main(["evaluate", "--policy", "sac-d:/no/such/dir", "--episodes", "1"]) == 2
    assert "no SAC checkpoint" in capsys.readouterr().err
    assert main(["evaluate", "--episodes", "1", "--condition", "shifted", "--shift-joints", "9"]) == 2
    assert "outside the action dimension" in capsys.readouterr().err
    # a window past the time limit used to score the normal return under the shifted condition's name
    assert main(["evaluate", "--policy", "sac-d:Walker2d-v5", "--episodes", "1", "--condition", "shifted",
                 "--shift-start", "2000"]) == 2
    assert capsys.readouterr().err.strip() == ("gpdp: error: the failure starts at step 2000, but Walker2d-v5's "
                                               "episodes end after 1000 steps: nothing would fail (--shift-start "
                                               "must be below 1000)")


def test_authors_episode_seeds_reset_every_episode_alike():
    assert [episode_seed(n, 0, "authors") for n in range(3)] == [2203, 2203, 2203]
    assert episode_seed(4, 5, "authors") == 2208
    with pytest.raises(Exception, match="unknown episode seeds"):
        episode_seed(0, 0, "d4rl")


def test_deterministic_policy_repeats_one_rollout_under_authors_seeds(capsys, tmp_path):
    """The paper's SAC-D average equals its maximum: with every episode reset by 2203, ten episodes of a
    deterministic policy are one rollout; with the protocol's seeds they differ."""
    out = tmp_path / "rec.json"
    assert main(["evaluate", "--policy", "sac-d:Walker2d-v5", "--condition", "normal", "--episodes", "3",
                 "--episode-seeds", "authors", "--out", str(out), "--quiet"]) == 0
    rec = json.loads(out.read_text())
    rets = [e["return"] for e in rec["conditions"]["normal"]["episodes"]]
    assert len(set(rets)) == 1 and rec["config"]["episode_seed_rule"] == "authors"
    assert rec["config"]["episode_seeds"] == [2203, 2203, 2203]
    assert main(["evaluate", "--policy", "sac-d:Walker2d-v5", "--condition", "normal", "--episodes", "2",
                 "--profile", "authors", "--out", str(tmp_path / "p.json"), "--quiet"]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["config"]["episode_seed_rule"] == "authors"
    assert main(["evaluate", "--policy", "sac-d:Walker2d-v5", "--condition", "normal", "--episodes", "2",
                 "--out", str(tmp_path / "q.json"), "--quiet"]) == 0
    protocol = json.loads((tmp_path / "q.json").read_text())["conditions"]["normal"]["episodes"]
    assert protocol[0]["return"] != protocol[1]["return"]


def test_evaluate_infers_the_environment_from_the_checkpoint(tmp_path, capsys):
    """`gpdp evaluate --policy sac-d:RUN` acts in the task RUN was trained for, without --env."""
    import json

    import jax

    from gpdp.agents.sac import SAC, SACConfig, save_policy
    from gpdp.cli import main
    from gpdp.envs import env_spec

    es = env_spec("Hopper-v5")
    cfg = SACConfig(env_id="Hopper-v5", hidden=(16, 16))
    state = SAC(cfg, es.obs_dim, es.action_dim).init(jax.random.PRNGKey(0))
    run = tmp_path / "hopper-sac"
    save_policy(run, state.actor, cfg, es.obs_dim, es.action_dim, es.action_low, es.action_high, step=0)
    out = tmp_path / "r.json"
    assert main(["evaluate", "--policy", f"sac-d:{run}", "--condition", "shifted", "--episodes", "1", "--quiet",
                 "--out", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert rec["env_id"] == "Hopper-v5"
    assert rec["conditions"]["shifted"]["shift"]["joints"] == [1, 2]  # Hopper's default failing joints
    # a recipe name with no shipped agent is one error line naming what is shipped
    capsys.readouterr()
    assert main(["evaluate", "--policy", "sac-d:Walker2d-v5@nosuchrecipe", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gpdp: error:") and "sac-d:Walker2d-v5" in err


def test_run_episodes_records_the_observation_each_action_was_taken_in():
    from gpdp.envs import make_env

    class Zero:
        def act(self, obs):
            return np.zeros((obs.shape[0], 3), np.float32)

    eps = run_episodes(Zero(), "Hopper-v5", [5, 6], record_observations=True)
    first = make_env("Hopper-v5").reset(seed=5)[0]
    for e in eps:
        assert e.observations.shape == (e.length, 11)
    np.testing.assert_array_equal(eps[0].observations[0], first.astype(np.float32))
    assert not np.array_equal(eps[0].observations[0], eps[1].observations[0])
    assert run_episodes(Zero(), "Hopper-v5", [5])[0].observations is None


def test_a_policy_evaluated_on_another_task_of_the_same_sizes_is_warned_about(tmp_path, capsys):
    """Walker2d-v5 and HalfCheetah-v5 both have 17 observations and 6 actions, so a Walker2d agent runs there
    without any size error: the evaluation says on stderr which task it was trained on, and still runs."""
    argv = ["evaluate", "--policy", "sac-d:Walker2d-v5", "--episodes", "1", "--condition", "normal", "--quiet"]
    assert main([*argv, "--env", "HalfCheetah-v5", "--out", str(tmp_path / "a.json")]) == 0
    assert capsys.readouterr().err.strip().splitlines() == [
        "gpdp: warning: sac-d:Walker2d-v5 was trained on Walker2d-v5; evaluating it on HalfCheetah-v5"]
    assert main([*argv, "--out", str(tmp_path / "b.json")]) == 0
    assert "warning" not in capsys.readouterr().err
