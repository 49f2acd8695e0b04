import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpdp.agents.sac import SAC, Batch, SACConfig, SACPolicy, sample_action, train_sac
from gpdp.checkpoint import describe_checkpoint, params_hash
from gpdp.errors import CheckpointError, GPDPError


def _batch(n=32, obs_dim=17, act_dim=6, seed=0):
    rng = np.random.default_rng(seed)
    return Batch(rng.normal(size=(n, obs_dim)).astype(np.float32), rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                 rng.normal(size=n).astype(np.float32), rng.normal(size=(n, obs_dim)).astype(np.float32),
                 (rng.random(n) < 0.1).astype(np.float32))


def test_update_moves_every_parameter_and_target_by_polyak():
    agent = SAC(SACConfig(hidden=(32, 32)), 17, 6)
    s0 = agent.init(jax.random.PRNGKey(0))
    snap = jax.tree_util.tree_map(np.asarray, s0)
    s1, metrics = agent.update(s0, _batch(), jax.random.PRNGKey(1))
    for name in ("actor", "critic"):
        for a, b in zip(jax.tree_util.tree_leaves(getattr(snap, name)), jax.tree_util.tree_leaves(getattr(s1, name)),
                        strict=True):
            assert not np.allclose(a, b), name
    assert float(s1.log_alpha) != float(snap.log_alpha)
    for old_t, new_c, new_t in zip(jax.tree_util.tree_leaves(snap.target_critic), jax.tree_util.tree_leaves(s1.critic),
                                   jax.tree_util.tree_leaves(s1.target_critic), strict=True):
        np.testing.assert_allclose(new_t, 0.005 * np.asarray(new_c) + 0.995 * old_t, rtol=1e-5, atol=1e-7)
    assert all(np.isfinite(float(v)) for v in metrics.values())


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    mean = np.array([[0.3, -1.0]])
    log_std = np.array([[-0.5, 0.2]])
    a, logp = sample_action(jnp.asarray(mean), jnp.asarray(log_std), jax.random.PRNGKey(0))
    u = np.arctanh(np.asarray(a, np.float64))
    std = np.exp(np.asarray(log_std, np.float64))
    ref = np.sum(-0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2))
    assert float(logp[0]) == pytest.approx(ref, rel=1e-4)


def test_policy_modes_and_bounds(tiny_sac_dir):
    d = SACPolicy.load(tiny_sac_dir, deterministic=True)
    s = SACPolicy.load(tiny_sac_dir, deterministic=False, seed=0)
    obs = np.random.default_rng(0).normal(size=(5, 17)).astype(np.float32)
    np.testing.assert_array_equal(d.act(obs), d.act(obs))
    a1 = s.act(obs)
    s.seed(0)
    np.testing.assert_array_equal(a1, s.act(obs))  # same seed, same actions
    assert not np.allclose(a1, s.act(obs))  # a fresh sample each step
    assert np.all(np.abs(a1) <= 1.0)
    with pytest.raises(GPDPError, match="expects observations of shape"):
        d.act(np.zeros((2, 5)))


def test_checkpoint_kind_mismatch_and_corruption(tiny_sac_dir, tmp_path):
    from gpdp.checkpoint import load_params

    with pytest.raises(CheckpointError, match="holds a 'sac' agent, not 'gpdp'"):
        load_params(tiny_sac_dir, "policy", kind="gpdp")
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny_sac_dir, bad)
    blob = (bad / "policy.msgpack").read_bytes()
    (bad / "policy.msgpack").write_bytes(blob[: len(blob) // 3])
    with pytest.raises(CheckpointError, match="truncated or corrupt|does not match"):
        SACPolicy.load(bad, deterministic=True)


def test_resume_is_bit_identical(tmp_path):
    cfg = SACConfig(total_steps=900, warmup_steps=200, hidden=(32, 32), batch_size=32, eval_every=400,
                    eval_episodes=1, checkpoint_every=300)
    train_sac(cfg, tmp_path / "a", progress=False)
    part = train_sac(cfg, tmp_path / "b", progress=False, stop_after=700)
    assert not part["done"]
    with pytest.raises(GPDPError, match="already holds a run"):
        train_sac(cfg, tmp_path / "b", progress=False)
    # a row logged after the checkpoint by a process that was then killed: the resume logs that step again
    progress = tmp_path / "b" / "progress.csv"
    last = progress.read_text().splitlines()[-1].split(",")
    with open(progress, "a") as f:
        f.write(",".join(["800", *last[1:]]) + "\r\n")
    rest = train_sac(cfg, tmp_path / "b", progress=False, resume=True)
    steps = [ln.split(",")[0] for ln in progress.read_text().splitlines()[1:]]
    assert steps == [ln.split(",")[0] for ln in (tmp_path / "a" / "progress.csv").read_text().splitlines()[1:]]
    assert rest["done"] and rest["step"] == 900 and rest["steps_this_call"] < 900 - 300
    ha = [ln for ln in describe_checkpoint(tmp_path / "a").splitlines() if ln.startswith("params-hash:")]
    hb = [ln for ln in describe_checkpoint(tmp_path / "b").splitlines() if ln.startswith("params-hash:")]
    assert ha == hb and len(ha) == 1
    from gpdp.agents.sac import ReplayBuffer

    ra, rb = ReplayBuffer(10_000, 17, 6), ReplayBuffer(10_000, 17, 6)
    ra.load(tmp_path / "a" / "replay.npz")
    rb.load(tmp_path / "b" / "replay.npz")
    assert ra.size == rb.size == 900
    np.testing.assert_array_equal(ra.observations[:900], rb.observations[:900])
    history = json.loads((tmp_path / "b" / "policy.json").read_text())["run_history"]
    assert "git_commit" in history["started"] and len(history["resumed"]) == 1
    assert history["resumed"][0]["from_step"] == 900 - rest["steps_this_call"]



@pytest.mark.parametrize("setting,says", [
    ({"learning_rate": 0.0}, "learning_rate must be a positive number"),
    ({"learning_rate": "3e-4"}, "SACConfig.learning_rate must be a number, got '3e-4'"),
    ({"discount": -0.1}, "discount must be in [0, 1]"),
    ({"polyak": 0.0}, "polyak must be in (0, 1]"),
    ({"init_temperature": -1.0}, "init_temperature must be a positive number"),
    ({"batch_size": 0}, "batch_size, buffer_size, total_steps"),
    ({"hidden": ()}, "every hidden width must be >= 1"),
    ({"alpha": -0.2}, "--alpha must be 'auto' or a positive number"),
    ({"total_steps": 1e6}, "SACConfig.total_steps must be an integer, got 1000000.0"),
])
def test_a_bad_sac_setting_is_an_error_when_the_config_is_made(setting, says):
    """The config is checked when made, as the diffusion agents' are (before, only when a SAC agent was built)."""
    with pytest.raises(GPDPError) as exc:
        SACConfig(**setting)
    assert says in str(exc.value), str(exc.value)
    assert SACConfig(hidden=[32, 32]).hidden == (32, 32)

def test_resume_refuses_other_config(tmp_path):
    cfg = SACConfig(total_steps=300, warmup_steps=100, hidden=(16, 16), batch_size=16, eval_every=300,
                    eval_episodes=1, checkpoint_every=100)
    train_sac(cfg, tmp_path / "a", progress=False)
    other = SACConfig(**{**cfg.__dict__, "learning_rate": 1e-3, "total_steps": 400})
    with pytest.raises(CheckpointError, match="configuration differs"):
        train_sac(other, tmp_path / "a", progress=False, resume=True)


def test_params_hash_is_order_independent_and_sensitive():
    t = {"a": np.ones(3), "b": {"c": np.zeros(2)}}
    assert params_hash(t) == params_hash({"b": {"c": np.zeros(2)}, "a": np.ones(3)})
    assert params_hash(t) != params_hash({"a": np.ones(3) * 2, "b": {"c": np.zeros(2)}})


def test_host_actor_matches_the_jitted_actor():
    """Training acts with the numpy actor (it overlaps the update); it must be the same function."""
    from gpdp.agents.sac import host_actor

    agent = SAC(SACConfig(hidden=(64, 32)), 17, 6)
    params = agent.init(jax.random.PRNGKey(3)).actor
    obs = np.random.default_rng(0).normal(size=(5, 17)).astype(np.float32) * 3
    host = jax.tree_util.tree_map(np.asarray, params)
    np.testing.assert_allclose(host_actor(host, obs), np.asarray(agent.act_deterministic(params, obs)),
                               rtol=1e-5, atol=1e-6)
    mean, log_std = agent.actor_net.apply({"params": params}, obs)
    noise = np.random.default_rng(1).normal(size=(5, 6)).astype(np.float32)
    expected = np.tanh(np.asarray(mean) + np.exp(np.asarray(log_std)) * noise)
    np.testing.assert_allclose(host_actor(host, obs, noise), expected, rtol=1e-5, atol=1e-6)


def test_fixed_alpha_is_used_and_never_tuned():
    """The authors' SAC (SAC/sac.py) fixes alpha = 0.2: the temperature must not move and must enter the loss."""
    agent = SAC(SACConfig(hidden=(32, 32), alpha=0.2), 17, 6)
    s0 = agent.init(jax.random.PRNGKey(0))
    s1, metrics = agent.update(s0, _batch(), jax.random.PRNGKey(1))
    assert float(metrics["alpha"]) == pytest.approx(0.2)
    assert float(s1.log_alpha) == float(s0.log_alpha)
    auto = SAC(SACConfig(hidden=(32, 32)), 17, 6)
    _, m_auto = auto.update(s0, _batch(), jax.random.PRNGKey(1))
    assert float(m_auto["alpha"]) == pytest.approx(1.0)  # init_temperature
    # the actor loss depends on alpha: the same state and batch with alpha 0.2 vs 1.0 give other losses
    assert float(metrics["actor_loss"]) != pytest.approx(float(m_auto["actor_loss"]))


def test_authors_reset_seeds_start_every_training_episode_in_one_state(tmp_path):
    from gpdp.agents.sac import ReplayBuffer

    firsts = {}
    for rule in ("authors", "protocol"):
        cfg = SACConfig(total_steps=400, warmup_steps=400, hidden=(16, 16), batch_size=16, eval_every=400,
                        eval_episodes=1, checkpoint_every=400, reset_seeds=rule)
        train_sac(cfg, tmp_path / rule, progress=False)
        buf = ReplayBuffer(1000, 17, 6)
        buf.load(tmp_path / rule / "replay.npz")
        # random warm-up actions: Walker2d falls within ~20-60 steps, so 400 steps hold several episodes
        starts = np.flatnonzero(np.r_[True, buf.terminations[: buf.size - 1] > 0])
        assert len(starts) >= 3
        firsts[rule] = buf.observations[starts]
    a = firsts["authors"]
    assert np.all(a == a[0])  # seed 0 + 2203 every time
    assert len(np.unique(firsts["protocol"], axis=0)) == len(firsts["protocol"])
    import gymnasium as gym

    env = gym.make("Walker2d-v5")
    np.testing.assert_array_equal(a[0], env.reset(seed=2203)[0].astype(np.float32))
    env.close()
    rows = (tmp_path / "authors" / "progress.csv").read_text().splitlines()
    assert rows[0].endswith("eval_start_state_return") and len(rows) == 2
    hist = json.loads((tmp_path / "authors" / "history.json").read_text())
    assert hist["started"]["settings"]["reset_seeds"] == "authors"


def test_bad_sac_settings_are_one_error_line_and_write_nothing(tmp_path, capsys):
    from gpdp.cli import main

    for bad in (["--alpha", "-1"], ["--alpha", "nan"], ["--reset-seeds", "other"], ["--warmup-steps", "-3"]):
        with pytest.raises(SystemExit) as exc:
            main(["collect", "sac", "--out", str(tmp_path / "run"), "--steps", "100", *bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gpdp: error:"), err
        assert not (tmp_path / "run").exists()
    with pytest.raises(GPDPError, match="unknown reset seeds"):
        train_sac(SACConfig(reset_seeds="other"), tmp_path / "run2", progress=False)
    assert not (tmp_path / "run2").exists()
    for env_id, says in (("CartPole-v1", "CartPole-v1 is not a continuous-control task"),
                          ("NoSuchEnv-v0", "cannot make environment 'NoSuchEnv-v0'")):
        # the environment was made after the run folder, which stayed behind empty
        assert main(["collect", "sac", "--env", env_id, "--out", str(tmp_path / "run3"), "--steps", "10"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"gpdp: error: {says}"), err
        assert not (tmp_path / "run3").exists()


# small runs whose action log spans several chunks of 64 steps: an uninterrupted one and one stopped between
# chunk boundaries (its checkpoint at the first episode end after 300 steps)
CHUNKED = SACConfig(total_steps=520, warmup_steps=100, hidden=(16, 16), batch_size=16, buffer_size=1000,
                    eval_every=520, eval_episodes=1, checkpoint_every=300)


@pytest.fixture(scope="module")
def chunked_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("chunked")
    train_sac(CHUNKED, root / "a", progress=False, log_chunk_steps=64)
    train_sac(CHUNKED, root / "b", progress=False, stop_after=400, log_chunk_steps=64)
    return root / "a", root / "b"


def _params_hash(run):
    lines = [ln for ln in describe_checkpoint(run).splitlines() if ln.startswith("params-hash:")]
    assert len(lines) == 1
    return lines[0]


def _chunks(run):
    return {p.name: p.read_bytes() for p in sorted((run / "actions").glob("chunk-*.npz"))}


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_resume_from_the_chunked_action_log_alone(chunked_runs, tmp_path):
    """Without replay.npz a resume replays the chunks into the same buffer: the committable checkpoint. Across
    chunk boundaries, the full chunks on disk stay as they are and the new ones are those of an uninterrupted run."""
    a, b = chunked_runs
    meta = json.loads((b / "loop.json").read_text())
    step, entry = meta["step"], meta["action_log"]
    assert 300 <= step < 400 and step % 64 and len(entry["chunks"]) == step // 64
    assert entry["partial"] == {"file": "actions/partial.npz", "steps": step % 64,
                                "sha256": entry["partial"]["sha256"]}
    assert not (b / "actions.npz").exists()
    c = _copy(b, tmp_path / "c")
    (c / "replay.npz").unlink()
    kept = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (c / "actions").glob("chunk-*.npz")}
    rest = train_sac(CHUNKED, c, progress=False, resume=True)  # the default chunk size: the run keeps its 64
    assert rest["done"] and rest["steps_this_call"] == 520 - step
    assert _params_hash(c) == _params_hash(a)
    assert {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (c / "actions").glob("chunk-*.npz")
            if p.name in kept} == kept  # never rewritten
    assert _chunks(c) == _chunks(a) and len(_chunks(a)) == 520 // 64  # byte for byte
    assert (c / "actions" / "partial.npz").read_bytes() == (a / "actions" / "partial.npz").read_bytes()
    final = json.loads((c / "loop.json").read_text())["action_log"]
    assert final == json.loads((a / "loop.json").read_text())["action_log"]
    # a replay.npz from another checkpoint is replaced by the replay of this checkpoint's action log
    stale = _copy(b, tmp_path / "stale")
    (stale / "replay.npz").write_bytes((a / "replay.npz").read_bytes())
    assert train_sac(CHUNKED, stale, progress=False, resume=True, log_chunk_steps=64)["done"]
    assert _params_hash(stale) == _params_hash(a)


def test_a_changed_or_missing_chunk_refuses_the_resume(chunked_runs, tmp_path):
    from gpdp.agents.action_log import npz_bytes, sha256

    _, b = chunked_runs
    c = _copy(b, tmp_path / "c")
    (c / "replay.npz").unlink()
    before = (c / "state.msgpack").read_bytes()
    chunk = c / "actions" / "chunk-000002.npz"
    with np.load(chunk) as z:
        bad = z["actions"].copy()
    bad[-1] = -bad[-1]
    good = chunk.read_bytes()
    chunk.write_bytes(npz_bytes(bad))
    with pytest.raises(CheckpointError, match=r"chunk-000002\.npz differs from the one checkpointed"):
        train_sac(CHUNKED, c, progress=False, resume=True, log_chunk_steps=64)
    # the same file with its digest in loop.json: it no longer replays into the checkpointed buffer
    meta = json.loads((c / "loop.json").read_text())
    meta["action_log"]["chunks"][2]["sha256"] = sha256(chunk.read_bytes())
    (c / "loop.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="replay of the action log .* differs from the one checkpointed"):
        train_sac(CHUNKED, c, progress=False, resume=True, log_chunk_steps=64)
    chunk.write_bytes(good)
    (c / "actions" / "chunk-000001.npz").unlink()
    with pytest.raises(CheckpointError, match=r"action log file .*chunk-000001\.npz is missing"):
        train_sac(CHUNKED, c, progress=False, resume=True, log_chunk_steps=64)
    del meta["action_log"]
    (c / "loop.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="neither replay.npz nor an action log"):
        train_sac(CHUNKED, c, progress=False, resume=True, log_chunk_steps=64)
    assert (c / "state.msgpack").read_bytes() == before  # refused before anything is trained


def test_a_single_file_action_log_resumes_exactly_and_becomes_chunks(chunked_runs, tmp_path):
    """A run folder of a gpdp before the chunks: the whole log in actions.npz, loop.json without action_log."""
    from gpdp.agents.action_log import read_chunked

    a, b = chunked_runs
    old = _copy(b, tmp_path / "old")
    meta = json.loads((old / "loop.json").read_text())
    actions = read_chunked(old, meta.pop("action_log"), meta["step"], 6)
    np.savez_compressed(old / "actions.npz", actions=actions)
    (old / "loop.json").write_text(json.dumps(meta))
    import shutil

    shutil.rmtree(old / "actions")
    (old / "replay.npz").unlink()  # the buffer is rebuilt from actions.npz
    assert train_sac(CHUNKED, old, progress=False, resume=True, log_chunk_steps=64)["done"]
    assert _params_hash(old) == _params_hash(a)
    assert not (old / "actions.npz").exists()
    assert _chunks(old) == _chunks(a)
    assert json.loads((old / "loop.json").read_text())["action_log"] == json.loads(
        (a / "loop.json").read_text())["action_log"]


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_a_signal_finishes_the_episode_checkpoints_raises_and_resumes_exactly(tmp_path, signame):
    import os
    import signal
    import threading
    import time

    from gpdp.interrupt import Interrupted

    cfg = SACConfig(total_steps=2500, warmup_steps=200, hidden=(32, 32), batch_size=32, eval_every=300,
                    eval_episodes=1, checkpoint_every=100_000)  # no periodic checkpoint before the end
    train_sac(cfg, tmp_path / "a", progress=False)
    progress = tmp_path / "b" / "progress.csv"

    def stop_after_first_evaluation():
        while not (progress.exists() and len(progress.read_text().splitlines()) >= 2):
            time.sleep(0.02)
        os.kill(os.getpid(), getattr(signal, signame))

    threading.Thread(target=stop_after_first_evaluation, daemon=True).start()
    # Ctrl-C reaches this process even when the tests run in a shell's background (SIGINT ignored there)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(Interrupted, match=f"SAC training interrupted by {signame} at .* of 2,500; its "
                                              "checkpoint is kept in .*resume with resume=True") as info:
            train_sac(cfg, tmp_path / "b", progress=False)
    finally:
        signal.signal(signal.SIGINT, old)
    assert info.value.exit_code == 128 + getattr(signal, signame) and 300 <= info.value.step < 2500
    assert json.loads((tmp_path / "b" / "loop.json").read_text())["step"] == info.value.step  # nothing lost
    rest = train_sac(cfg, tmp_path / "b", progress=False, resume=True)
    assert rest["done"] and rest["steps_this_call"] == 2500 - info.value.step
    ha = [ln for ln in describe_checkpoint(tmp_path / "a").splitlines() if ln.startswith("params-hash:")]
    hb = [ln for ln in describe_checkpoint(tmp_path / "b").splitlines() if ln.startswith("params-hash:")]
    assert ha == hb and len(ha) == 1
