"""SIGINT and SIGTERM alike: a long step finishes its dispatch or episode, keeps its checkpoint, says how far it got
(`gpdp.Interrupted` in the API, one line and exit 128 + signal on the command line), and a resume ends at the
uninterrupted run's parameters, whichever of the API and the command line started or resumed it."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from conftest import make_dataset

import gpdp
from gpdp.checkpoint import load_params, params_hash
from gpdp.interrupt import GracefulStop, Interrupted

ENV = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}
TINY = {"gpdp": dict(hidden=(16, 16, 16), gp_points=30, num_action_samples=3, gp_max_iter=20),
        "dql": dict(hidden=(16, 16, 16))}
LOOP = dict(updates_per_dispatch=50, checkpoint_every=100, log_every=100)


def _cli_options(algorithm: str) -> list[str]:
    argv = []
    for key, value in {**TINY[algorithm], **LOOP}.items():
        argv += ["--" + key.replace("_", "-"), ",".join(map(str, value)) if isinstance(value, tuple) else str(value)]
    return argv


def _hash(out) -> str:
    params, _ = load_params(out, "agent")
    return params_hash(params)


@pytest.fixture(autouse=True)
def ctrl_c_delivered():
    """A test run in a shell's background (CI under nohup) starts with SIGINT ignored, which GracefulStop respects
    and children inherit; these tests press Ctrl-C, so they hear it (and a child started meanwhile does too)."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("interrupt")
    return make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5").save(d / "d.npz")


def _wait_for_checkpoint(loop, proc, at_least=100, timeout=180):
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if loop.exists() and json.loads(loop.read_text())["step"] >= at_least:
            return
        time.sleep(0.05)
    raise AssertionError(f"no checkpoint at {at_least} updates (exit status {proc.poll()})")


@pytest.mark.parametrize("algorithm, signame", [("gpdp", "SIGINT"), ("dql", "SIGTERM")])
def test_cli_training_stopped_by_a_signal_checkpoints_exits_128_plus_signal_and_the_api_resumes_it(
        dataset, tmp_path, algorithm, signame):
    train = getattr(gpdp, f"train_{algorithm}")
    train(dataset, tmp_path / "whole", steps=1000, progress=False, **TINY[algorithm], **LOOP)
    out = tmp_path / "cut"
    argv = [sys.executable, "-m", "gpdp.cli", "train", algorithm, "--dataset", str(dataset), "--steps", "1000",
            "--out", str(out), "--quiet", *_cli_options(algorithm)]
    proc = subprocess.Popen(argv, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_checkpoint(out / "loop.json", proc)
    proc.send_signal(getattr(signal, signame))
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + getattr(signal, signame), stderr
    assert "Traceback" not in stderr and "deleted" not in stderr, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(f"gpdp: interrupted: training {algorithm} interrupted by {signame} at "), last
    assert last.endswith("run the same command with --resume to continue"), last
    reached = json.loads((out / "loop.json").read_text())["step"]  # the checkpoint is at the step it reached
    assert f" at {reached:,} of 1,000;" in last and 100 <= reached < 1000
    assert not (out / "agent.json").exists()
    res = train(dataset, out, steps=1000, progress=False, resume=True, **TINY[algorithm], **LOOP)
    assert res["done"] and res["steps_this_call"] == 1000 - reached
    assert _hash(out) == _hash(tmp_path / "whole")


def test_api_training_interrupted_raises_with_the_step_and_the_command_line_resumes_it(dataset, tmp_path):
    gpdp.train_gpdp(dataset, tmp_path / "whole", steps=830, progress=False, **TINY["gpdp"], **LOOP)
    out = tmp_path / "cut"
    loop = out / "loop.json"

    def interrupt_after_a_checkpoint():
        while not (loop.exists() and json.loads(loop.read_text())["step"] >= 100):
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=interrupt_after_a_checkpoint, daemon=True).start()
    with pytest.raises(Interrupted, match="training gpdp interrupted by SIGTERM at .* of 830; its checkpoint is "
                                          "kept in .*resume with resume=True") as info:
        gpdp.train_gpdp(dataset, out, steps=830, progress=False, **TINY["gpdp"], **LOOP)
    assert isinstance(info.value, gpdp.GPDPError) and info.value.exit_code == 143
    assert json.loads(loop.read_text())["step"] == info.value.step
    argv = [sys.executable, "-m", "gpdp.cli", "train", "gpdp", "--dataset", str(dataset), "--steps", "830",
            "--out", str(out), "--quiet", "--resume", *_cli_options("gpdp")]
    subprocess.run(argv, env=ENV, check=True, capture_output=True)
    assert _hash(out) == _hash(tmp_path / "whole")
    # 830 is no multiple of the dispatch (50): the last one is shortened, not rounded up to 850
    assert json.loads((out / "agent.json").read_text())["trained_steps"] == 830


def test_the_api_and_the_command_line_share_the_loop_defaults():
    import inspect

    from gpdp.cli import build_parser
    from gpdp.config import LOOP_DEFAULTS, loop_settings

    for algorithm in ("gpdp", "dql"):
        args = build_parser().parse_args(["train", algorithm, "--dataset", "d.npz"])
        given = {k: getattr(args, k) for k in LOOP_DEFAULTS[algorithm]}
        assert loop_settings(algorithm, **given) == LOOP_DEFAULTS[algorithm]
        api = inspect.signature(getattr(gpdp, f"train_{algorithm}")).parameters
        assert all(api[k].default is None for k in (*LOOP_DEFAULTS[algorithm], "snapshot_every"))
    assert LOOP_DEFAULTS["gpdp"]["updates_per_dispatch"] != LOOP_DEFAULTS["dql"]["updates_per_dispatch"]


def _signal_once_a_step_listens(signum):
    def send():
        while GracefulStop._active is None:
            time.sleep(0.01)
        time.sleep(0.5)
        os.kill(os.getpid(), signum)

    threading.Thread(target=send, daemon=True).start()


def test_collect_interrupted_writes_nothing_and_says_so(tiny_sac_dir, tmp_path, capsys):
    from gpdp.cli import main

    out = tmp_path / "d.npz"
    _signal_once_a_step_listens(signal.SIGINT)
    rc = main(["collect", "dataset", "--policy", str(tiny_sac_dir), "--env", "Walker2d-v5", "--size", "2000000",
               "--num-envs", "2", "--out", str(out), "--quiet"])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 130, last
    assert last.startswith("gpdp: interrupted: collecting the dataset interrupted by SIGINT at ") and \
        "of 2,000,000; nothing was written; run the same command again" in last, last
    assert list(tmp_path.iterdir()) == []


def test_the_first_signal_is_recorded_and_a_second_ctrl_c_aborts():
    with GracefulStop("a test") as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        assert stop.requested and stop.first_signal == signal.SIGTERM
        os.kill(os.getpid(), signal.SIGTERM)  # a second SIGTERM (a sweep forwarding it) does not abort
        time.sleep(0.01)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored on exit


def test_a_signal_the_process_ignores_stays_ignored():
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as under nohup; the fixture restores it
    with GracefulStop("a test") as stop:
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert not stop.requested
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def test_nested_stops_share_the_first_signal():
    with GracefulStop("outer") as outer:
        with GracefulStop("inner") as inner:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            assert inner.requested and inner.first_signal == signal.SIGINT
        assert outer.requested


@pytest.mark.parametrize("argv,says", [
    (["evaluate", "--policy", "random", "--episodes", "1"],
     "gpdp: aborted by Ctrl-C: gpdp evaluate wrote nothing; run it again"),
    (["sweep", "no-such.toml"],
     "gpdp: aborted by Ctrl-C: run the same gpdp sweep again to go on from the steps it finished and the "
     "checkpoints it kept"),
    (["train", "gpdp", "--dataset", "no-such.npz"],
     "gpdp: aborted by Ctrl-C: what was computed since the last checkpoint is lost; run the same command with "
     "--resume to continue from that checkpoint"),
])
def test_an_abort_says_what_to_do_for_the_command_it_stopped(argv, says, monkeypatch, capsys):
    """A Ctrl-C outside a checkpointed step: only the commands that take --resume are told to pass it (evaluate
    was told to, and has no such option)."""
    from gpdp import cli

    def ctrl_c(args):
        raise KeyboardInterrupt

    monkeypatch.setitem(cli.HANDLERS, argv[0], ctrl_c)
    assert cli.main(argv) == 130
    assert capsys.readouterr().err.strip().splitlines() == [says]
