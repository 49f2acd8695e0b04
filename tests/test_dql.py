import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_dataset

from gpdp.agents.diffusion_ql import DQL, DQLConfig, DQLPolicy, train_dql
from gpdp.errors import GPDPError
from gpdp.training import Batch

TINY = DQLConfig(hidden=(32, 32, 32), num_candidates=8, ema_start=2, ema_every=1)


def _batch(n=32, obs_dim=5, act_dim=3, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    return Batch(f(n, obs_dim), jnp.asarray(rng.uniform(-1, 1, (n, act_dim)), jnp.float32), f(n), f(n, obs_dim),
                 jnp.asarray(rng.random(n) < 0.2, jnp.float32))


def test_q_term_gradient_reaches_noise_net_through_the_chain():
    agent = DQL(TINY, 5, 3)
    s = agent.init(jax.random.PRNGKey(0))
    batch = _batch()

    def q_only(p):
        a = agent.sample_actions(p, batch.observations, jax.random.PRNGKey(1))
        return -agent.q_net.apply({"params": s.q}, batch.observations, a)[0].mean()

    grads = jax.grad(q_only)(s.actor)
    norms = [float(jnp.linalg.norm(g)) for g in jax.tree_util.tree_leaves(grads)]
    assert all(n > 0 for n in norms)  # every layer of eps_theta gets a gradient from Q alone


def test_ema_lags_by_the_configured_rate_and_target_by_polyak():
    cfg = DQLConfig(hidden=(16, 16, 16), ema_start=1, ema_every=1, ema_decay=0.9)
    agent = DQL(cfg, 5, 3)
    s0 = agent.init(jax.random.PRNGKey(0))
    upd = jax.jit(agent.update)
    s1, _ = upd(s0, _batch(), jax.random.PRNGKey(1))  # step 1: not before ema_start, EMA step applies
    before = jax.device_get(s0)
    for ema_old, online_new, ema_new in zip(jax.tree_util.tree_leaves(before.ema_actor),
                                            jax.tree_util.tree_leaves(s1.actor),
                                            jax.tree_util.tree_leaves(s1.ema_actor), strict=True):
        np.testing.assert_allclose(ema_new, ema_old + 0.1 * (np.asarray(online_new) - ema_old), rtol=1e-5, atol=1e-7)
    for t_old, q_new, t_new in zip(jax.tree_util.tree_leaves(before.target_q), jax.tree_util.tree_leaves(s1.q),
                                   jax.tree_util.tree_leaves(s1.target_q), strict=True):
        np.testing.assert_allclose(t_new, t_old + 0.005 * (np.asarray(q_new) - t_old), rtol=1e-5, atol=1e-7)
    # with ema_every=3 the EMA only moves on multiples of 3
    agent3 = DQL(DQLConfig(hidden=(16, 16, 16), ema_start=0, ema_every=3), 5, 3)
    s = agent3.init(jax.random.PRNGKey(0))
    u3 = jax.jit(agent3.update)
    e0 = jax.device_get(s.ema_actor)
    s, _ = u3(s, _batch(), jax.random.PRNGKey(1))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(e0),
                                                    jax.tree_util.tree_leaves(s.ema_actor), strict=True))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    out = tmp_path_factory.mktemp("dql") / "run"
    res = train_dql(TINY, ds, out, steps=60, updates_per_dispatch=20, log_every=20, checkpoint_every=20,
                    progress=False)
    return out, res


def test_same_seed_same_actions_and_save_load(trained):
    out, res = trained
    assert res["done"]
    obs = np.random.default_rng(0).normal(size=(4, 17)).astype(np.float32)
    a = DQLPolicy.load(out, seed=1)
    b = DQLPolicy.load(out, seed=1)
    xa = a.act(obs)
    np.testing.assert_array_equal(xa, b.act(obs))
    assert np.all(np.abs(xa) <= 1.0)
    c = DQLPolicy.load(out, seed=1, selection="argmax")
    xc = c.act(obs)
    assert xc.shape == (4, 6)
    with pytest.raises(GPDPError, match="unknown selection"):
        DQLPolicy.load(out, selection="best")


def test_cli_train_and_evaluate_dql(tmp_path, capsys):
    from gpdp.cli import main

    ds = make_dataset(n_episodes=3, ep_len=20, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    p = ds.save(tmp_path / "d.npz")
    out = tmp_path / "dql"
    assert main(["train", "dql", "--dataset", str(p), "--steps", "20", "--updates-per-dispatch", "10",
                 "--log-every", "10", "--checkpoint-every", "10", "--out", str(out), "--hidden", "16,16,16",
                 "--num-candidates", "4", "--quiet"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(printed[-1])  # one line: every package's version is in history.json, not on the screen
    assert len(printed) == 1 and summary["step"] == 20 and summary["done"] and "history" not in summary, printed
    assert json.loads((out / "history.json").read_text())["started"]["versions"]["jax"]
    assert main(["evaluate", "--policy", f"dql:{out}", "--episodes", "1", "--condition", "normal", "--quiet"]) == 0
    assert "dql:" in capsys.readouterr().out


def test_the_first_updates_of_a_longer_run_are_the_shorter_run(tmp_path):
    """A D-QL snapshot at N updates is the run trained to N, and the last snapshot the final agent: the premise of
    experiments/paper_scale.py's D-QL free check (a 2e6 run's 100k snapshot against the recipe campaign's 100k
    agent) and of its evaluating snapshots as the agents they stand for."""
    from gpdp.checkpoint import load_params

    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    kw = dict(updates_per_dispatch=20, log_every=20, checkpoint_every=20, progress=False)
    train_dql(TINY, ds, tmp_path / "long", steps=60, snapshot_every=20, **kw)
    train_dql(TINY, ds, tmp_path / "short", steps=20, **kw)
    snaps = sorted(p.name for p in (tmp_path / "long" / "snapshots").iterdir())
    assert snaps == ["step-0000020", "step-0000040", "step-0000060"]
    meta = {n: load_params(tmp_path / "long" / "snapshots" / n, "agent", kind="dql")[1] for n in snaps}
    _, short = load_params(tmp_path / "short", "agent", kind="dql")
    _, final = load_params(tmp_path / "long", "agent", kind="dql")
    assert meta["step-0000020"]["params_hash"] == short["params_hash"]
    assert meta["step-0000060"]["params_hash"] == final["params_hash"]
    assert meta["step-0000040"]["params_hash"] != final["params_hash"]  # the hash sees the training
    obs = np.random.default_rng(0).normal(size=(3, 17)).astype(np.float32)
    np.testing.assert_array_equal(DQLPolicy.load(tmp_path / "long" / "snapshots" / "step-0000020", seed=1).act(obs),
                                  DQLPolicy.load(tmp_path / "short", seed=1).act(obs))
