import importlib.util

import numpy as np
import pytest
from conftest import make_dataset

from gpdp.cli import main
from gpdp.collect import (
    EXPERT,
    MEDIUM,
    SWITCH_RANGE,
    collect_dataset,
    expert_key,
    load_behaviour_policy,
    medium_rng,
)
from gpdp.data import OfflineDataset


@pytest.fixture(scope="module")
def small(tiny_sac_dir):
    policy = load_behaviour_policy(str(tiny_sac_dir))
    return policy, collect_dataset(policy, size=3000, seed=7, num_envs=4, progress=False)


def test_same_seed_same_hash_other_seed_differs(small, tiny_sac_dir):
    policy, ds = small
    again = collect_dataset(policy, size=3000, seed=7, num_envs=4, progress=False)
    assert again.content_hash() == ds.content_hash()
    other = collect_dataset(policy, size=3000, seed=8, num_envs=4, progress=False)
    assert other.content_hash() != ds.content_hash()


def test_halves_sizes_and_labels(small):
    _, ds = small
    assert len(ds) == 3000
    assert (ds.sources == EXPERT).sum() == 1500 and (ds.sources == MEDIUM).sum() == 1500
    assert np.all(np.diff(ds.sources) >= 0)  # expert block then medium block
    # every episode lies within one half
    for ep in ds.episodes():
        assert len(set(ds.sources[ep.start:ep.stop].tolist())) == 1
    # within episodes, next_observations[t] == observations[t + 1]
    for ep in ds.episodes():
        np.testing.assert_array_equal(ep.next_observations[:-1], ep.observations[1:])


def test_medium_switches_to_uniform_random_and_expert_is_the_policy(small):
    policy, ds = small
    seed = 7
    med_eps = [ep for ep in ds.episodes() if ds.sources[ep.start] == MEDIUM]
    switches = ds.metadata["medium_switch_steps"]
    assert len(switches) == len(med_eps)
    for e, (ep, switch) in enumerate(zip(med_eps, switches, strict=True)):
        assert SWITCH_RANGE[0] <= switch < SWITCH_RANGE[1]
        rng = medium_rng(seed, e)
        assert int(rng.integers(*SWITCH_RANGE)) == switch
        det = policy.deterministic(ep.observations)
        k = min(switch, len(ep))
        np.testing.assert_allclose(ep.actions[:k], det[:k], rtol=0, atol=1e-6)
        if len(ep) > switch:  # the uniform draws the recipe makes, in order
            expected = np.stack([rng.uniform(policy.low, policy.high, size=6).astype(np.float32)
                                 for _ in range(len(ep) - switch)])
            np.testing.assert_array_equal(ep.actions[switch:], expected)
            assert not np.allclose(ep.actions[switch:], det[switch:], atol=1e-3)
    m = ds.summary()["medium_switch"]
    assert m["episodes"] == len(med_eps) and m["first"] == min(switches) and m["last"] == max(switches)
    assert m["ended_before_switch"] == sum(len(ep) <= sw for ep, sw in zip(med_eps, switches, strict=True))
    exp_eps = [ep for ep in ds.episodes() if ds.sources[ep.start] == EXPERT]
    key = expert_key(seed)
    for e, ep in enumerate(exp_eps[:3]):
        recomputed = policy.stochastic(ep.observations, key, np.full(len(ep), e), np.arange(len(ep)))
        np.testing.assert_allclose(ep.actions, recomputed, rtol=0, atol=1e-6)
        assert not np.allclose(ep.actions, policy.deterministic(ep.observations), atol=1e-3)


def test_cli_collect_and_info(tiny_sac_dir, tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert main(["collect", "dataset", "--policy", str(tiny_sac_dir), "--size", "800", "--num-envs", "2",
                 "--out", str(out), "--quiet"]) == 0
    ds = OfflineDataset.load(out)
    capsys.readouterr()
    assert main(["dataset", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"hash: {ds.content_hash()}" in text and "source medium: 400 transitions" in text
    assert "medium episodes ended before their switch" in text
    assert main(["collect", "dataset", "--policy", str(tiny_sac_dir), "--size", "800", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err


def test_dataset_does_not_depend_on_the_number_of_parallel_envs(small):
    policy, ds = small
    other = collect_dataset(policy, size=3000, seed=7, num_envs=3, progress=False)
    assert other.content_hash() == ds.content_hash()


def test_authors_reset_seeds_start_every_episode_in_one_state(tiny_sac_dir, tmp_path, capsys):
    """dataset_creation_walker2d.py resets every episode with seed 2203: all first observations are one."""
    out = tmp_path / "a.npz"
    assert main(["collect", "dataset", "--policy", str(tiny_sac_dir), "--size", "1200", "--num-envs", "2",
                 "--reset-seeds", "authors", "--out", str(out), "--quiet"]) == 0
    ds = OfflineDataset.load(out)
    firsts = np.stack([ep.observations[0] for ep in ds.episodes()])
    assert len(firsts) >= 4 and np.all(firsts == firsts[0])
    import gymnasium as gym

    env = gym.make("Walker2d-v5")
    np.testing.assert_array_equal(firsts[0], env.reset(seed=2203)[0].astype(np.float32))
    env.close()
    assert ds.metadata["reset_seeds"] == "authors"
    capsys.readouterr()
    assert main(["dataset", "info", str(out)]) == 0
    assert "reset seeds: authors" in capsys.readouterr().out
    # the profile sets the rule too, and the medium half's deterministic prefix is one rollout repeated
    prof = tmp_path / "p.npz"
    assert main(["collect", "dataset", "--policy", str(tiny_sac_dir), "--size", "1200", "--num-envs", "2",
                 "--profile", "authors", "--out", str(prof), "--quiet"]) == 0
    assert OfflineDataset.load(prof).content_hash() == ds.content_hash()
    med = [ep for ep in ds.episodes() if ds.sources[ep.start] == MEDIUM]
    k = min(min(ds.metadata["medium_switch_steps"][:2]), len(med[0]), len(med[1]))
    np.testing.assert_array_equal(med[0].observations[:k], med[1].observations[:k])
    # protocol (the default): first observations differ
    proto = collect_dataset(load_behaviour_policy(str(tiny_sac_dir)), size=1200, seed=0, num_envs=2, progress=False)
    pf = np.stack([ep.observations[0] for ep in proto.episodes()])
    assert len(np.unique(pf, axis=0)) == len(pf)


def test_bad_reset_seeds_is_one_error_line_and_writes_nothing(tiny_sac_dir, tmp_path, capsys):
    out = tmp_path / "x.npz"
    with pytest.raises(SystemExit) as exc:
        main(["collect", "dataset", "--policy", str(tiny_sac_dir), "--size", "100", "--reset-seeds", "other",
              "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gpdp: error:") and "--reset-seeds" in err[0]
    assert not out.exists()


def test_a_kind_path_policy_names_the_behaviour_agent_to_pass_instead(tmp_path, capsys):
    """`gpdp evaluate`'s KIND:PATH (sac-d:Walker2d-v5) as the behaviour policy: one line that says what to pass,
    not "no SAC checkpoint folder at 'sac-d:Walker2d-v5'" beside a list of names in that very syntax."""
    out = tmp_path / "x.npz"
    for spec, hint in (("sac-d:Walker2d-v5", "pass 'Walker2d-v5'"),
                       ("sac-s:Walker2d-v5@authors", "pass 'Walker2d-v5@authors'"),
                       ("gpdp:Walker2d-v5", "a dataset is rolled out by a SAC agent")):
        assert main(["collect", "dataset", "--policy", spec, "--size", "100", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"gpdp: error: the behaviour policy is an env id or a SAC "
                                                   f"checkpoint folder, not {spec!r}"), err
        assert hint in err[0] and "shipped: " in err[0] and "Walker2d-v5@authors" in err[0]
    assert not out.exists()


def test_an_output_the_write_would_refuse_is_refused_before_collecting(tiny_sac_dir, tmp_path, monkeypatch,
                                                                        capsys):
    """A name not ending in .npz, a malformed Minari id or an existing Minari dataset failed only at the write,
    after the whole rollout (an hour for the paper's 1e6 transitions)."""
    import gpdp.collect

    def collected(*args, **kwargs):
        raise AssertionError("collected before the output was checked")

    monkeypatch.setattr(gpdp.collect, "collect_dataset", collected)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    cases = [([str(tmp_path / "x.h5")], f"{str(tmp_path / 'x.h5')!r}: a dataset file is a .npz archive")]
    if importlib.util.find_spec("minari") is not None:  # the optional 'minari' extra
        cases.append((["no-version", "--format", "minari"], "'no-version' is not a Minari dataset id"))
        make_dataset(n_episodes=2, ep_len=4, obs_dim=17, act_dim=6).to_minari("gpdp/test/there-v0")
        cases.append((["gpdp/test/there-v0", "--format", "minari"], "Minari dataset gpdp/test/there-v0 already "
                      "exists"))
    for out, says in cases:
        assert main(["collect", "dataset", "--policy", str(tiny_sac_dir), "--size", "100", "--out", *out]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"gpdp: error: {says}"), err
    assert not (tmp_path / "x.h5").exists()
