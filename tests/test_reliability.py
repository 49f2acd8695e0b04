import errno
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_dataset
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gpdp.checkpoint import atomic_write_bytes, atomic_write_json
from gpdp.data import FIELDS, OfflineDataset
from gpdp.errors import DatasetError, GPDPError

# --- hostile datasets --------------------------------------------------------------------------------

_DTYPES = [np.float32, np.float64, np.int64, np.int8, np.bool_, np.complex64, "U3", object]


@st.composite
def hostile_arrays(draw):
    n = draw(st.integers(0, 12))
    obs_dim = draw(st.integers(1, 3))
    act_dim = draw(st.integers(1, 2))
    shapes = {"observations": (n, obs_dim), "actions": (n, act_dim), "rewards": (n,),
              "next_observations": (n, obs_dim), "terminations": (n,), "truncations": (n,)}
    arrays = {}
    for name, shape in shapes.items():
        if draw(st.booleans()) and draw(st.integers(0, 9)) == 0:
            continue  # a missing field now and then
        shape = list(shape)
        if draw(st.integers(0, 5)) == 0:
            shape[0] = max(0, shape[0] + draw(st.integers(-2, 2)))  # ragged lengths
        if draw(st.integers(0, 7)) == 0:
            shape = shape[:1]  # wrong rank
        kind = draw(st.sampled_from(["normal", "nan", "inf", "huge", "dtype", "dup"]))
        base = np.random.default_rng(draw(st.integers(0, 2**16))).normal(size=shape)
        if name in ("terminations", "truncations"):
            base = np.random.default_rng(len(arrays)).random(size=shape) < 0.2
        if kind == "nan" and base.size:
            base = base.astype(np.float64)
            base.flat[0] = np.nan
        elif kind == "inf" and base.size:
            base = base.astype(np.float64)
            base.flat[-1] = -np.inf
        elif kind == "huge":
            base = base * 1e300
        elif kind == "dup" and base.size:
            base = np.broadcast_to(base[:1], base.shape).copy()
        elif kind == "dtype":
            dt = draw(st.sampled_from(_DTYPES))
            try:
                base = base.astype(dt)
            except (TypeError, ValueError):
                pass
        arrays[name] = base
    meta = {}
    if draw(st.booleans()):
        meta = {"action_low": [-1.0] * act_dim, "action_high": [1.0] * act_dim}
    if draw(st.integers(0, 9)) == 0:
        meta["schema_version"] = draw(st.sampled_from([2, "x", None, -1]))
    return arrays, meta


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(hostile_arrays())
def test_hostile_datasets_load_or_fail_with_our_error(tmp_path, case):
    arrays, meta = case
    path = tmp_path / "h.npz"
    payload = {k: v for k, v in arrays.items() if v.dtype != object}
    payload["__metadata__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(path, **payload)
    try:
        ds = OfflineDataset.load(path)
    except DatasetError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    # loaded: the result must be consistent
    n = len(ds)
    assert n > 0 and all(len(getattr(ds, f)) == n for f in FIELDS)
    assert np.isfinite(ds.observations).all() and np.isfinite(ds.rewards).all()
    assert ds.episode_ends[-1] == n and np.all(np.diff(ds.episode_ends) > 0)
    assert np.isfinite(ds.episode_returns()).all() or np.abs(ds.rewards).max() > 1e300


def test_no_terminal_and_zero_length_episodes():
    ds = make_dataset(n_episodes=2, ep_len=3)
    arr = ds.arrays()
    arr["terminations"][:] = False
    arr["truncations"][:] = False
    one = OfflineDataset.from_arrays(arr, ds.metadata)
    assert one.num_episodes == 1 and one.best_episode().stop == 6
    arr["terminations"][:] = True  # every transition ends an episode: six one-step episodes, none empty
    many = OfflineDataset.from_arrays(arr, ds.metadata)
    assert many.num_episodes == 6 and np.all(many.episode_lengths() == 1)


# --- atomic outputs -------------------------------------------------------------------------------------


def test_full_disk_keeps_previous_output(tmp_path, monkeypatch):
    target = tmp_path / "r.json"
    atomic_write_json(target, {"v": 1})
    import gpdp.checkpoint as ck

    real_fsync = ck.os.fsync

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ck.os, "fsync", no_space)
    with pytest.raises(GPDPError, match="No space left on device; the previous file is untouched"):
        atomic_write_json(target, {"v": 2})
    monkeypatch.setattr(ck.os, "fsync", real_fsync)
    assert json.loads(target.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary file left behind


def test_unwritable_destination_is_a_clear_error(tmp_path, capsys):
    from gpdp.cli import main

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(GPDPError, match="cannot"):
        atomic_write_bytes(blocker / "sub" / "out.bin", b"1")
    code = main(["evaluate", "--episodes", "1", "--condition", "normal", "--out", str(blocker / "r.json"), "--quiet"])
    assert code == 2 and "gpdp: error: cannot create output folder" in capsys.readouterr().err



def test_a_file_named_as_the_output_folder_is_a_clear_error(tmp_path, capsys):
    """Each command that writes a folder (a training run, a behaviour agent, reproduce's tables, a sweep's tree)
    refuses a file of that name with one line, before anything runs, and leaves the file as it was."""
    from gpdp.cli import main

    make_dataset(n_episodes=4, ep_len=20).save(tmp_path / "ds.npz")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'out = "{blocker}"\ntasks = ["Walker2d-v5"]\n\n[[runs]]\nalgorithms = ["gpdp"]\nseeds = [0]\n'
                     'steps = 10\n')
    for argv in (["train", "gpdp", "--dataset", str(tmp_path / "ds.npz"), "--steps", "10", "--out", str(blocker)],
                 ["train", "dql", "--dataset", str(tmp_path / "ds.npz"), "--steps", "10", "--out", str(blocker)],
                 ["collect", "sac", "--env", "Walker2d-v5", "--steps", "10", "--out", str(blocker)],
                 ["reproduce", "--out", str(blocker)],
                 ["reproduce", "--out", str(blocker / "sub")],
                 ["sweep", str(sweep)]):
        code = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith("gpdp: error: "), (argv, err)
        assert "is a file" in err[0] or "cannot create output folder" in err[0], (argv, err)
        assert "Traceback" not in err[0] and blocker.read_text() == "x", argv
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds.npz", "file", "sweep.toml"]

def test_interrupted_write_leaves_nothing(tmp_path):
    from gpdp.checkpoint import atomic_write

    def boom(f):
        f.write(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(tmp_path / "x.bin", boom)
    assert list(tmp_path.iterdir()) == []


# --- training stops on NaN, keeping the last good checkpoint -----------------------------------------------


def test_nan_loss_stops_training_with_name_and_step(tmp_path):
    from dataclasses import dataclass

    from gpdp.training import run_training

    @dataclass(frozen=True)
    class Cfg:
        lr: float = 0.1

    ds = make_dataset(n_episodes=2, ep_len=10)

    def update(state, batch, key):
        new = {"w": state["w"] + 1.0, "n": state["n"] + 1}
        bad = jnp.where(new["n"] >= 25, jnp.nan, 0.0)
        return new, {"fake_loss": bad + batch.rewards.mean() * 0.0}

    kw = dict(name="toy", config=Cfg(), out=tmp_path / "run", dataset=ds, update=update, total_steps=50,
              batch_size=4, updates_per_dispatch=10, checkpoint_every=10, log_every=10, seed=0, resume=False,
              force=False, progress=False)
    init = {"w": jnp.zeros(()), "n": jnp.zeros((), jnp.int32)}
    with pytest.raises(GPDPError, match="loss fake_loss became non-finite at update 25"):
        run_training(init_state=init, **kw)
    loop = json.loads((tmp_path / "run" / "loop.json").read_text())
    assert loop["step"] == 20  # the last good checkpoint is kept


# --- GP numerics ------------------------------------------------------------------------------------------


def test_guided_policy_survives_degenerate_gp_inputs():
    from gpdp.agents.gpdp import GPDP, GPDPConfig, GPDPPolicy, fit_guidance

    rng = np.random.default_rng(0)
    n = 60
    obs = np.tile(rng.normal(size=(1, 17)), (n, 1)).astype(np.float32)  # one state repeated: duplicates
    obs[:, 5] = 3.0  # and a dimension with zero variance
    obs[n // 2:] += 1e-7 * rng.normal(size=(n - n // 2, 17)).astype(np.float32)  # nearly identical states
    term = np.zeros(n, bool)
    term[-1] = True
    ds = OfflineDataset.from_arrays(
        {"observations": obs, "actions": rng.uniform(-1, 1, (n, 6)).astype(np.float32),
         "rewards": np.ones(n, np.float32), "next_observations": obs, "terminations": term,
         "truncations": np.zeros(n, bool)}, {"action_low": [-1] * 6, "action_high": [1] * 6})
    for targets in ("altered", "dataset"):
        cfg = GPDPConfig(hidden=(16, 16, 16), gp_points=n, num_action_samples=3, gp_max_iter=30, gp_targets=targets)
        agent = GPDP(cfg, 17, 6)
        s = agent.init(jax.random.PRNGKey(0))
        params = {"noise": s.noise, "q": s.q, "v": s.v}
        g = fit_guidance(agent, params, ds, jax.random.PRNGKey(1))
        assert g.gp.hyper.noise_variance >= 1e-6 * 0.999  # bounded below
        assert np.isfinite(g.gp.alpha).all() and np.isfinite(g.gp.chol_inv).all()
        assert g.state_std[5] == 1.0  # the constant dimension is left unscaled, not divided by ~0
        pol = GPDPPolicy(agent, params, g, -np.ones(6), np.ones(6))
        probe = np.concatenate([obs[:3], obs[:3] + 1e4, np.zeros((2, 17), np.float32)])
        a = pol.act(probe)
        assert np.isfinite(a).all() and np.all(np.abs(a) <= 1.0)


@pytest.mark.slow
def test_kill_9_then_resume_is_bit_identical(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    data = ds.save(tmp_path / "d.npz")
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}

    def cmd(out, *extra):
        return [sys.executable, "-m", "gpdp.cli", "train", "gpdp", "--dataset", str(data), "--steps", "3000",
                "--updates-per-dispatch", "50", "--checkpoint-every", "100", "--log-every", "100",
                "--hidden", "16,16,16", "--gp-points", "30", "--num-action-samples", "3", "--gp-max-iter", "20",
                "--out", str(out), "--quiet", *extra]

    # the reference compiles everything itself; the killed and resumed run may load the tests' compilation cache
    # (tests/conftest.py): a cached executable must train the same parameters as a fresh compile
    fresh = {k: v for k, v in env.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    subprocess.run(cmd(tmp_path / "a"), check=True, env=fresh, capture_output=True)
    proc = subprocess.Popen(cmd(tmp_path / "b"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    loop = tmp_path / "b" / "loop.json"
    deadline = time.time() + 120
    while time.time() < deadline:
        if loop.exists() and json.loads(loop.read_text())["step"] >= 300:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = json.loads(loop.read_text())["step"]
    assert 300 <= killed_at < 3000
    subprocess.run(cmd(tmp_path / "b", "--resume"), check=True, env=env, capture_output=True)

    def hash_line(d):
        out = subprocess.run([sys.executable, "-m", "gpdp.cli", "info", str(d)], check=True, env=env,
                             capture_output=True, text=True).stdout
        return [ln for ln in out.splitlines() if ln.startswith("params-hash:")]

    assert hash_line(tmp_path / "a") == hash_line(tmp_path / "b") != []
    # and the cache is in use (JAX read its folder from the environment), or the suite would be compiling again
    assert any(p.name.endswith("-cache") for p in Path(env["JAX_COMPILATION_CACHE_DIR"]).iterdir())


def test_unbounded_dataset_outside_unit_box_is_rejected_before_any_output(tmp_path, capsys):
    """Actions all 7.0 with no bounds in the metadata: training stops with one error line and writes nothing
    (before, it trained on actions clipped to [-1, 1] without a word)."""
    from gpdp.cli import main

    ds = make_dataset(n_episodes=3, ep_len=10, obs_dim=17, act_dim=6)
    ds.actions[:] = 7.0
    del ds.metadata["action_low"], ds.metadata["action_high"]
    path = tmp_path / "seven.npz"
    ds.save(path)
    out = tmp_path / "run"
    for agent in ("gpdp", "dql"):
        assert main(["train", agent, "--dataset", str(path), "--steps", "10", "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gpdp: error:") and "no action bounds" in err[0], err
        assert not out.exists()
    # bounds the dataset does claim are checked against its actions when it is loaded
    ds.metadata.update(action_low=[-1.0] * 6, action_high=[1.0] * 6)
    ds.save(tmp_path / "claims.npz")
    with pytest.raises(DatasetError, match="outside the action space"):
        OfflineDataset.load(tmp_path / "claims.npz")


def test_each_supported_task_has_a_default_failure_and_others_say_what_to_pass(capsys):
    from gpdp.cli import main
    from gpdp.envs import DEFAULT_FAILED_JOINTS, default_failed_joints, default_shift, env_spec

    for name, (joints, _) in DEFAULT_FAILED_JOINTS.items():
        es = env_spec(f"{name}-v5")
        assert max(joints) < es.action_dim, name
        shift = default_shift(f"{name}-v5")  # the protocol's window on the task's own actuators
        assert (shift.joints, shift.first_step, shift.num_steps, shift.ignore_termination) == (joints, 301, 99, True)
    assert default_failed_joints("Hopper-v5") == (1, 2)
    assert main(["evaluate", "--env", "Hopper-v5", "--condition", "both", "--episodes", "1", "--quiet"]) == 0
    assert main(["evaluate", "--env", "InvertedPendulum-v5", "--condition", "shifted", "--episodes", "1",
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no default actuator failure" in err and "--shift-joints" in err


def test_a_second_trainer_of_a_run_folder_is_refused_while_the_first_runs(tmp_path, capsys):
    """Two `--resume`s of one run folder at once would interleave their checkpoints: the second stops with one
    error line and writes nothing, and the lock goes with the first process (however it ends)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from gpdp.agents.sac import SACConfig, train_sac
    from gpdp.checkpoint import training_lock
    from gpdp.cli import main

    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    data = ds.save(tmp_path / "d.npz")
    out = tmp_path / "run"
    argv = ["train", "gpdp", "--dataset", str(data), "--steps", "100000", "--updates-per-dispatch", "50",
            "--checkpoint-every", "100", "--log-every", "100", "--hidden", "16,16,16", "--gp-points", "30",
            "--num-action-samples", "3", "--gp-max-iter", "20", "--out", str(out), "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "gpdp.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"})
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (out / "loop.json").exists():
            time.sleep(0.05)
        assert (out / "loop.json").exists()
        before = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name == "config.json"}
        assert main([*argv, "--resume"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"gpdp: error: {out} is being trained by another process right now; wait for it to finish, "
                       "or stop it (SIGTERM keeps its checkpoint) and resume"]
        assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name == "config.json"} == before
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    with training_lock(out):  # released with the process
        pass
    # the same for SAC, against a lock held in this process
    cfg = SACConfig(total_steps=300, warmup_steps=100, hidden=(16, 16), batch_size=16, eval_every=300,
                    eval_episodes=1, checkpoint_every=300)
    sac = tmp_path / "sac"
    sac.mkdir()
    with training_lock(sac), pytest.raises(GPDPError, match="is being trained by another process right now"):
        train_sac(cfg, sac, progress=False, resume=True)
    assert list(sac.iterdir()) == []
