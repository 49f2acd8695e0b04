import json
import re
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_dataset

from gpdp.agents.gpdp import (
    GPDP,
    GPDPConfig,
    GPDPPolicy,
    Guidance,
    guidance_term,
    train_gpdp,
)
from gpdp.errors import CheckpointError, GPDPError
from gpdp.gp import ExactGP, GPHyperparameters
from gpdp.iql import expectile_loss
from gpdp.training import Batch

TINY = GPDPConfig(hidden=(32, 32, 32), gp_points=50, num_action_samples=4, gp_max_iter=50)


def test_expectile_is_half_mse_at_one_half_and_asymmetric():
    u = jnp.array([-2.0, -0.5, 0.3, 1.5])
    assert float(expectile_loss(u, 0.5)) == pytest.approx(0.5 * float(jnp.mean(u**2)))
    ref = np.mean([0.3 * 4.0, 0.3 * 0.25, 0.7 * 0.09, 0.7 * 2.25])
    assert float(expectile_loss(u, 0.7)) == pytest.approx(ref)


def _batch(n=64, obs_dim=5, act_dim=3, seed=0):
    rng = np.random.default_rng(seed)
    return Batch(jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
                 jnp.asarray(rng.uniform(-1, 1, (n, act_dim)), jnp.float32),
                 jnp.asarray(rng.normal(size=n), jnp.float32),
                 jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
                 jnp.asarray(rng.random(n) < 0.2, jnp.float32))


def test_one_update_moves_every_parameter_and_target_by_eta():
    agent = GPDP(TINY, 5, 3)
    s0 = agent.init(jax.random.PRNGKey(0))
    snap = jax.device_get(s0)
    s1, metrics = jax.jit(agent.update)(s0, _batch(), jax.random.PRNGKey(1))
    for name in ("noise", "q", "v"):
        for path, old in jax.tree_util.tree_flatten_with_path(getattr(snap, name))[0]:
            new = dict(jax.tree_util.tree_flatten_with_path(getattr(s1, name))[0])[path]
            assert not np.allclose(old, new), f"{name}{jax.tree_util.keystr(path)} did not move"
    for old_t, new_q, new_t in zip(jax.tree_util.tree_leaves(snap.target_q), jax.tree_util.tree_leaves(s1.q),
                                   jax.tree_util.tree_leaves(s1.target_q), strict=True):
        np.testing.assert_allclose(new_t, old_t + 0.005 * (np.asarray(new_q) - old_t), rtol=1e-6, atol=1e-8)
    assert set(metrics) >= {"eps_loss", "q_loss", "v_loss"}


def test_bellman_target_masks_terminals():
    from gpdp.iql import ValueNet, bellman_target

    v = ValueNet((8,), "mish")
    p = v.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)))["params"]
    nxt = jnp.ones((2, 2))
    t = bellman_target(v, p, jnp.array([1.0, 1.0]), nxt, jnp.array([0.0, 1.0]), 0.99)
    vn = v.apply({"params": p}, nxt)
    assert float(t[1]) == pytest.approx(1.0)
    assert float(t[0]) == pytest.approx(1.0 + 0.99 * float(vn[0]))


def test_far_field_guidance_is_the_prior_limit_and_shrinks_with_signal_variance():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 4))
    y = rng.uniform(-1, 1, size=(30, 2))
    far = np.full((1, 4), 1e3)
    mu_theta = jnp.array([[0.4, -0.7]])
    terms = []
    for sp2 in (1.0, 4.0, 16.0):
        gp = ExactGP.from_hyperparameters(x, y, GPHyperparameters(0.01, sp2, 1.0))
        mu_w, var = gp.predict(far)
        assert np.allclose(mu_w, 0.0, atol=1e-12) and var[0] == pytest.approx(sp2)
        for beta in (0.2, 0.84):
            term = guidance_term(mu_theta, jnp.asarray(mu_w, jnp.float32), jnp.asarray(var, jnp.float32), beta, sp2)
            np.testing.assert_allclose(np.asarray(term), -beta / sp2 * np.asarray(mu_theta), atol=1e-6)
        terms.append(float(jnp.linalg.norm(term)))
    assert terms[0] > terms[1] > terms[2]
    # the confidence mode makes the fall-back exact
    conf = guidance_term(mu_theta, jnp.zeros((1, 2)), jnp.array([16.0]), 0.5, 16.0, "confidence")
    np.testing.assert_allclose(np.asarray(conf), 0.0, atol=1e-7)


def test_near_data_guidance_moves_mean_toward_gp_mean():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(30, 4))
    y = rng.uniform(-1, 1, size=(30, 2))
    gp = ExactGP.from_hyperparameters(x, y, GPHyperparameters(1e-4, 1.0, 1.0))
    mu_w, var = gp.predict(x[:1])
    assert var[0] < 0.01
    mu_theta = jnp.array([[0.9, 0.9]])
    term = guidance_term(mu_theta, jnp.asarray(mu_w, jnp.float32), jnp.asarray(var, jnp.float32), 0.3, 1.0)
    guided = mu_theta + term
    # with var clamped to beta the weight is 1: the guided mean lands on mu_omega, never beyond it
    np.testing.assert_allclose(np.asarray(guided), mu_w, atol=1e-6)
    term_half = guidance_term(mu_theta, jnp.asarray(mu_w, jnp.float32), jnp.array([0.6]), 0.3, 1.0)
    d_before = np.linalg.norm(np.asarray(mu_theta) - mu_w)
    d_after = np.linalg.norm(np.asarray(mu_theta + term_half) - mu_w)
    assert d_after == pytest.approx(0.5 * d_before, rel=1e-5)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    ds = make_dataset(n_episodes=6, ep_len=40, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    out = tmp_path_factory.mktemp("gpdp") / "run"
    t0 = time.perf_counter()
    res = train_gpdp(TINY, ds, out, steps=400, updates_per_dispatch=100, log_every=200, checkpoint_every=200,
                     progress=False)
    return ds, out, res, time.perf_counter() - t0


def test_tiny_end_to_end_under_a_minute(trained):
    from gpdp.evaluation import evaluate

    ds, out, res, elapsed = trained
    assert res["done"] and res["guidance"]["points"] == 40
    t0 = time.perf_counter()
    pol = GPDPPolicy.load(out)
    rec = evaluate(pol, "Walker2d-v5", "normal", episodes=2, seed=0, progress=False)
    assert rec["episodes"][0]["length"] >= 1
    assert elapsed + time.perf_counter() - t0 < 60
    rows = (out / "progress.csv").read_text().splitlines()
    assert rows[0].startswith("step,") and len(rows) == 3


def test_same_seed_same_actions_save_load_and_bounds(trained):
    _, out, _, _ = trained
    obs = np.random.default_rng(0).normal(size=(10, 17)).astype(np.float32)
    a = GPDPPolicy.load(out, seed=3)
    b = GPDPPolicy.load(out, seed=3)
    xa = a.act(obs)
    np.testing.assert_array_equal(xa, b.act(obs))
    assert np.all(np.abs(xa) <= 1.0)
    assert not np.array_equal(xa, a.act(obs))  # a fresh draw at the next step
    plain = GPDPPolicy.load(out, guidance=False, seed=3)
    assert not np.array_equal(plain.act(obs), xa)
    with pytest.raises(GPDPError, match="expects observations of shape"):
        a.act(np.zeros((1, 3)))


def test_sampler_variance_option_via_cli(trained, tmp_path, capsys):
    from gpdp.cli import main

    _, out, _, _ = trained
    obs = np.random.default_rng(1).normal(size=(10, 17)).astype(np.float32)
    post = GPDPPolicy.load(out, guidance=False, seed=3).act(obs)  # the default: posterior
    beta = GPDPPolicy.load(out, guidance=False, seed=3, sampler_variance="beta").act(obs)
    assert np.all(np.abs(post) <= 1.0) and not np.array_equal(post, beta)
    with pytest.raises(GPDPError, match="unknown sampler variance"):
        GPDPPolicy.load(out, sampler_variance="ddim")
    rec = tmp_path / "r.json"
    assert main(["evaluate", "--policy", f"diffusion:{out}", "--sampler-variance", "beta", "--episodes", "1",
                 "--condition", "normal", "--quiet", "--out", str(rec)]) == 0
    cfg = json.loads(rec.read_text())["config"]
    assert cfg["sampler_variance"] == "beta" and cfg["sampler"]["sampler_variance"] == "beta"
    assert main(["evaluate", "--policy", "random", "--sampler-variance", "posterior", "--episodes", "1"]) == 2
    assert "applies to gpdp:, diffusion: and dql:" in capsys.readouterr().err


def test_gp_posterior_in_policy_matches_float64_gp(trained):
    _, out, _, _ = trained
    pol = GPDPPolicy.load(out)
    g = Guidance.load(out / "guidance.npz")
    states = g.gp.x[:5] * g.state_std + g.state_mean
    mu, var = pol.gp_posterior(states)
    ref_mu, ref_var = g.gp.predict(g.gp.x[:5])
    np.testing.assert_allclose(mu, ref_mu, atol=2e-3)
    np.testing.assert_allclose(var, ref_var, atol=2e-3)


def test_checkpoint_config_mismatch_is_named(trained, tmp_path):
    import json
    import shutil

    _, out, _, _ = trained
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    meta = json.loads((bad / "agent.json").read_text())
    meta["config"]["hidden"] = [64, 64, 64]
    (bad / "agent.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="does not match its configuration"):
        GPDPPolicy.load(bad)
    meta["format"] = 99
    (bad / "agent.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="format 99"):
        GPDPPolicy.load(bad)


def test_resume_gives_identical_parameters(tmp_path):
    from gpdp.checkpoint import describe_checkpoint

    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    kw = dict(steps=300, updates_per_dispatch=50, log_every=100, checkpoint_every=100, progress=False)
    train_gpdp(TINY, ds, tmp_path / "a", **kw)
    part = train_gpdp(TINY, ds, tmp_path / "b", stop_after=250, **kw)
    assert not part["done"]
    train_gpdp(TINY, ds, tmp_path / "b", resume=True, **kw)
    ha = [x for x in describe_checkpoint(tmp_path / "a").splitlines() if x.startswith("params-hash:")]
    hb = [x for x in describe_checkpoint(tmp_path / "b").splitlines() if x.startswith("params-hash:")]
    assert ha == hb and ha
    # the agent says which code started its training and each resume, not only the code that saved it
    history = json.loads((tmp_path / "b" / "agent.json").read_text())["run_history"]
    assert set(history["started"]) >= {"created", "git_commit", "versions"}
    assert len(history["resumed"]) == 1 and history["resumed"][0]["from_step"] == 200  # its last checkpoint
    assert "from_step" not in history["started"]
    assert json.loads((tmp_path / "a" / "agent.json").read_text())["run_history"]["resumed"] == []




def test_info_on_a_stopped_run_says_how_far_it_got_and_whether_its_state_is_whole(tmp_path, capsys):
    """`gpdp info RUN` on a run stopped before its end (no agent yet, only its resumable state): its step of the
    total, whether state.msgpack is the state loop.json names (what a resume checks first), its snapshots."""
    from gpdp.cli import main

    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    run = tmp_path / "run"
    train_gpdp(TINY, ds, run, steps=300, updates_per_dispatch=50, log_every=100, checkpoint_every=100,
               snapshot_every=100, stop_after=250, progress=False)
    assert main(["info", str(run)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"unfinished run: {run}" and out[1] == "kind: gpdp  step: 200 of 300  seed: 0", out
    assert out[2].startswith("state: state.msgpack is the state loop.json names (hash ") and \
        out[2].endswith("a resume continues from step 200"), out
    assert "snapshots: 2 (step-0000100 ... step-0000200)" in out and out[-1].startswith("resume: ")
    loop = json.loads((run / "loop.json").read_text())
    (run / "loop.json").write_text(json.dumps({**loop, "state_hash": "0" * 64}))
    assert main(["info", str(run)]) == 0
    assert "state: state.msgpack does NOT match loop.json" in capsys.readouterr().out

def test_a_short_run_extended_with_more_steps_is_told_its_updates_per_dispatch(tmp_path):
    """A run of fewer updates than the default per dispatch runs them in one dispatch (min(500, steps)), so
    `--steps 40 --resume` after 20 asked for another dispatch size; the refusal says which to pass, and with it
    the run goes on to 40."""
    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    train_gpdp(TINY, ds, tmp_path / "r", steps=20, progress=False)
    with pytest.raises(CheckpointError, match=r"\{'updates_per_dispatch': \(20, 40\)\}\. A run of fewer updates "
                                              r"than the default .* pass --updates-per-dispatch 20 to resume this one"):
        train_gpdp(TINY, ds, tmp_path / "r", steps=40, resume=True, progress=False)
    res = train_gpdp(TINY, ds, tmp_path / "r", steps=40, resume=True, updates_per_dispatch=20, progress=False)
    assert res["done"] and res["step"] == 40 and res["steps_this_call"] == 20

def test_a_run_killed_after_logging_past_its_checkpoint_resumes_with_each_row_once(tmp_path):
    """A process killed without SIGTERM may have logged steps after its last checkpoint: the resume logs them
    again, so the log must drop the stale rows, and the rows it ends with are the uninterrupted run's."""
    import csv

    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    kw = dict(steps=300, updates_per_dispatch=50, log_every=50, checkpoint_every=100, progress=False)
    train_gpdp(TINY, ds, tmp_path / "a", **kw)
    # stop_after without a signal stops like a kill: no checkpoint at 250, the last one is at 200, row 250 logged
    assert not train_gpdp(TINY, ds, tmp_path / "b", stop_after=250, **kw)["done"]
    assert json.loads((tmp_path / "b" / "loop.json").read_text())["step"] == 200

    def rows(run):
        with open(tmp_path / run / "progress.csv", newline="") as f:
            return list(csv.DictReader(f))

    assert [r["step"] for r in rows("b")] == ["50", "100", "150", "200", "250"]
    train_gpdp(TINY, ds, tmp_path / "b", resume=True, **kw)
    a, b = rows("a"), rows("b")
    assert [r["step"] for r in b] == ["50", "100", "150", "200", "250", "300"]
    losses = [k for k in a[0] if k.endswith("loss")]
    assert losses and [[r[k] for k in losses] for r in a] == [[r[k] for k in losses] for r in b]


def test_snapshots_survive_resume_and_load_as_agents(tmp_path):
    """Learning-curve snapshots: one per snapshot_every updates, the same with or without an interruption,
    the last one holding the final agent's parameters, each loadable once its guidance is refitted."""
    from gpdp.agents.gpdp import refit_guidance
    from gpdp.checkpoint import load_params

    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    kw = dict(steps=300, updates_per_dispatch=50, log_every=100, checkpoint_every=100, progress=False,
              snapshot_every=100)
    train_gpdp(TINY, ds, tmp_path / "a", **kw)
    assert not train_gpdp(TINY, ds, tmp_path / "b", stop_after=250, **kw)["done"]
    assert sorted(p.name for p in (tmp_path / "b" / "snapshots").iterdir()) == ["step-0000100", "step-0000200"]
    train_gpdp(TINY, ds, tmp_path / "b", resume=True, **kw)
    names = sorted(p.name for p in (tmp_path / "a" / "snapshots").iterdir())
    assert names == ["step-0000100", "step-0000200", "step-0000300"]
    for name in names:
        _, ma = load_params(tmp_path / "a" / "snapshots" / name, "agent", kind="gpdp")
        _, mb = load_params(tmp_path / "b" / "snapshots" / name, "agent", kind="gpdp")
        assert ma["params_hash"] == mb["params_hash"] and ma["trained_steps"] == int(name[5:])
    _, final = load_params(tmp_path / "a", "agent", kind="gpdp")
    assert final["params_hash"] == ma["params_hash"]
    snap = tmp_path / "a" / "snapshots" / "step-0000100"
    with pytest.raises(CheckpointError, match=re.escape(f"--refit-guidance --dataset DATASET --out {snap}`, or "
                                                        f"evaluate the unguided policy as diffusion:{snap})")):
        GPDPPolicy.load(snap)  # a snapshot has no guidance: the error says how to fit it, or what to load instead
    refit_guidance(snap, dataset=ds, overrides={})  # as experiments/paper_scale.py fits a snapshot's guidance
    GPDPPolicy.load(snap).act(np.zeros((2, 17), np.float32))
    # a run trained only to a snapshot's updates is that snapshot, its guidance fitted at its end included: a
    # selected snapshot that was not kept is remade this way (experiments/paper_scale.py names the command)
    train_gpdp(TINY, ds, tmp_path / "c", **{**kw, "steps": 100})
    _, mc = load_params(tmp_path / "c", "agent", kind="gpdp")
    _, m100 = load_params(snap, "agent", kind="gpdp")
    assert mc["params_hash"] == m100["params_hash"]
    with np.load(snap / "guidance.npz") as a, np.load(tmp_path / "c" / "guidance.npz") as c:
        assert sorted(a.files) == sorted(c.files)
        for k in a.files:
            if k != "fit_seconds":
                np.testing.assert_array_equal(a[k], c[k], err_msg=k)


@pytest.mark.parametrize("noise", ["beta", "posterior"])
def test_policy_last_step_follows_its_own_covariance(trained, noise):
    """A GP that predicts the constant action c with (nearly) zero variance everywhere: with the default sampler
    the final action is the denoiser's output, not c (the last step adds no noise, so eq. 6 gives it no
    guidance); with --guide-last-step it is c, which is what made the shipped GPDP act as its GP."""
    from dataclasses import replace

    from gpdp.agents.gpdp import GPDP, Guidance
    from gpdp.checkpoint import load_params

    _, out, _, _ = trained
    params, meta = load_params(out, "agent", kind="gpdp")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 17))
    c = np.linspace(-0.5, 0.5, 6)
    gp = ExactGP.from_hyperparameters(x, np.tile(c, (20, 1)), GPHyperparameters(1e-6, 1.0, np.asarray(1e4)))
    guidance = Guidance(gp, np.zeros(17), np.ones(17), "altered", 0, 0.0, 0.0)
    obs = rng.normal(size=(8, 17)).astype(np.float32)
    acts = {}
    for last in (False, True):
        cfg = replace(GPDPConfig.from_dict(meta["config"]), guide_last_step=last, sampler_variance=noise)
        pol = GPDPPolicy(GPDP(cfg, 17, 6), params, guidance, -np.ones(6), np.ones(6), seed=0)
        assert float(pol.gp_posterior(obs)[1].max()) < 1e-4
        acts[last] = pol.act(obs)
    np.testing.assert_allclose(acts[True], np.broadcast_to(c, (8, 6)), atol=1e-4)
    assert np.abs(acts[False] - c).max() > 1e-2
    # what the default returns is the unguided last step applied to a guided a^1: the denoiser's mean
    assert not np.allclose(acts[False], acts[True], atol=1e-3)


def test_authors_training_defects_only_behind_their_flags():
    """--terminal-mask false drops the (1 - terminated) mask; --target-network false regresses V on the online
    critic. With the defaults both matter; with the flags the update ignores terminations / the target critic."""
    from dataclasses import replace

    batch = _batch()
    flip = batch._replace(terminations=1.0 - batch.terminations)

    def run(cfg, b, perturb_target=False):
        agent = GPDP(cfg, 5, 3)
        s = agent.init(jax.random.PRNGKey(0))
        if perturb_target:
            s = s.replace(target_q=jax.tree_util.tree_map(lambda x: x + 0.1, s.target_q))
        new, _ = jax.jit(agent.update)(s, b, jax.random.PRNGKey(1))
        return jax.tree_util.tree_leaves(new.q), jax.tree_util.tree_leaves(new.v)

    same = lambda a, b: all(np.allclose(x, y, atol=1e-7) for x, y in zip(a, b, strict=True))
    assert not same(run(TINY, batch)[0], run(TINY, flip)[0])  # the mask matters by default
    no_mask = replace(TINY, terminal_mask=False)
    assert same(run(no_mask, batch)[0], run(no_mask, flip)[0])
    assert not same(run(TINY, batch)[1], run(TINY, batch, perturb_target=True)[1])  # V reads the target critic
    online = replace(TINY, target_network=False)
    assert same(run(online, batch)[1], run(online, batch, perturb_target=True)[1])


def test_guidance_file_keeps_how_it_was_fitted(tmp_path, trained):
    _, out, _, _ = trained
    g = Guidance.load(out / "guidance.npz")
    assert (g.signal_variance_source, g.standardized, g.candidate_variance) == ("4", True, "beta")
    assert g.gp.hyper.signal_variance == 4.0
    g.signal_variance_source, g.standardized, g.candidate_variance = "fit", False, "posterior"
    g.save(tmp_path / "g.npz")
    back = Guidance.load(tmp_path / "g.npz")
    assert (back.signal_variance_source, back.standardized, back.candidate_variance) == ("fit", False, "posterior")
    assert back.summary()["candidate_variance"] == "posterior"


def test_sparse_multi_episode_guidance_refit_saves_loads_and_acts(trained, tmp_path):
    """--gp-episodes K takes the first gp_points states of each of the K best episodes; --gp-inducing M fits
    an SGPR whose file keeps its predictive factors, and the policy acts with it as with the exact GP."""
    import shutil

    from gpdp.agents.gpdp import guidance_episodes, refit_guidance
    from gpdp.gp import SparseGP

    ds, out, _, _ = trained
    run = tmp_path / "run"
    shutil.copytree(out, run)
    res = refit_guidance(run, ds, {"gp_episodes": 3, "gp_points": 30, "gp_inducing": 25})["guidance"]
    assert (res["points"], res["episodes"], res["inducing"]) == (90, 3, 25)
    best = guidance_episodes(ds, 3)
    returns = ds.episode_returns()
    assert [e.index for e in best] == list(np.argsort(-returns, kind="stable")[:3])
    assert best[0].index == ds.best_episode().index
    g = Guidance.load(run / "guidance.npz")
    assert isinstance(g.gp, SparseGP) and g.gp.x.shape == (25, 17) and g.num_data == 90
    assert g.gp.nll == pytest.approx(res["bound_nll"])
    pol = GPDPPolicy.load(run)
    states = best[1].observations[:5].astype(np.float64)
    mu, var = pol.gp_posterior(states)
    ref_mu, ref_var = g.gp.predict((states - g.state_mean) / g.state_std)
    np.testing.assert_allclose(mu, ref_mu, atol=2e-3)
    np.testing.assert_allclose(var, ref_var, atol=2e-3)
    a = pol.act(states.astype(np.float32))
    assert a.shape == (5, 6) and np.all(np.abs(a) <= 1)
    with pytest.raises(GPDPError, match="more than the dataset's 6 episodes"):
        refit_guidance(run, ds, {"gp_episodes": 7})


def test_a_resume_on_another_dataset_after_another_cpu_type_says_where_the_run_can_continue(tmp_path, monkeypatch):
    """A dataset rolled out again on another CPU type has come out different (results/walker2d-v5-paper-scale):
    the refused resume names the machine the run last ran on and this one, and says where it can continue; on
    the same CPU type it says only what differs."""
    import gpdp.checkpoint as ckpt

    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    other = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5", seed=1)
    kw = dict(steps=200, updates_per_dispatch=50, log_every=100, checkpoint_every=100, progress=False)
    assert not train_gpdp(TINY, ds, tmp_path / "r", stop_after=100, **kw)["done"]
    with pytest.raises(CheckpointError, match="dataset_hash") as same:
        train_gpdp(TINY, other, tmp_path / "r", resume=True, **kw)
    assert "another CPU type" not in str(same.value)
    here = ckpt.machine()
    monkeypatch.setattr(ckpt, "machine", lambda: {**here, "instruction_set": "AVX-512, float32",
                                                    "cpu_id": "AuthenticAMD family 25 model 17 stepping 1"})
    history = json.loads((tmp_path / "r" / "history.json").read_text())
    history["started"]["machine"] = {**here, "instruction_set": "AVX2 + FMA, float32 (no AVX-512, no AMX)"}
    (tmp_path / "r" / "history.json").write_text(json.dumps(history))
    with pytest.raises(CheckpointError, match=r"last ran on another CPU type \(.*AVX2 \+ FMA.*this machine: "
                                              r".*family 25 model 17.*AVX-512.*continue the run on the CPU type"):
        train_gpdp(TINY, other, tmp_path / "r", resume=True, **kw)
    assert train_gpdp(TINY, ds, tmp_path / "r", resume=True, **kw)["done"]  # its own dataset still resumes it
