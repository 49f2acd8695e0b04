"""An episode's numbers do not depend on the episodes beside it (gpdp.rows)."""

import json

import numpy as np
import pytest

from gpdp.cli import main
from gpdp.policies import load_policy
from gpdp.records import read_record
from gpdp.rows import POLICY_ROWS, in_rows

ENV = "Walker2d-v5"


def test_in_rows_pads_cuts_and_numbers_rows():
    seen = []

    def call(x, index):
        assert x.shape == (4, 2) and index.dtype == np.uint32
        seen.append(index.tolist())
        return x * 10 + index[:, None]

    x = np.arange(18, dtype=np.float32).reshape(9, 2)
    out = in_rows(call, x, rows=4)
    assert seen == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]
    assert np.array_equal(out, x * 10 + np.arange(9)[:, None])
    with pytest.raises(ValueError, match="at least one row"):
        in_rows(call, x[:0], rows=4)


def test_one_shape_makes_a_row_independent_of_its_neighbours():
    """The premise of gpdp.rows on this machine: at one batch shape the same row gives the same bits at any
    position and beside any other rows, for the matmuls of the shipped SAC actor."""
    import jax
    import jax.numpy as jnp

    policy = load_policy(f"sac-d:{ENV}", ENV)
    det = jax.jit(lambda p, x: jnp.tanh(policy.net.apply({"params": p}, x)[0]))
    rng = np.random.default_rng(0)
    pool = rng.normal(size=(64, policy.obs_dim)).astype(np.float32)
    first: dict[int, np.ndarray] = {}
    for _ in range(12):
        pick = rng.permutation(64)[:POLICY_ROWS]
        out = np.asarray(det(policy.params, pool[pick]))
        for row, p in enumerate(pick):
            np.testing.assert_array_equal(first.setdefault(int(p), out[row]), out[row])
    assert len(first) > POLICY_ROWS


@pytest.mark.parametrize("spec", ["sac-d", "sac-s", "gpdp", "diffusion", "dql"])
def test_a_row_acts_alike_in_any_batch(spec):
    """Every shipped policy, deterministic or not: row i of a batch acts exactly as in a batch of other size
    (1, 3 and 20 rows: one call, one padded call, two calls), step after step."""
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(20, 17)).astype(np.float32)
    policy = load_policy(f"{spec}:{ENV}", ENV)
    runs = {}
    for n in (1, 3, 20):
        policy.seed(5)
        runs[n] = [policy.act(obs[:n] + 0.01 * t) for t in range(3)]
    for t in range(3):
        np.testing.assert_array_equal(runs[1][t][0], runs[3][t][0])
        np.testing.assert_array_equal(runs[3][t], runs[20][t][:3])
    if spec != "sac-d":  # the noise is per row: two rows on one observation act differently
        policy.seed(5)
        a = policy.act(np.repeat(obs[:1], 2, axis=0))
        assert not np.array_equal(a[0], a[1])


def test_one_episode_repeats_episode_0_of_three(tmp_path, capsys):
    """`gpdp evaluate --episodes 1` returns exactly episode 0 of the same command with `--episodes 3` (issue:
    SAC-D from reset seed 2301 returned 4073.96 in a batch of 3 and 4153.03 alone)."""
    returns = {}
    for n in (1, 3):
        out = tmp_path / f"e{n}.json"
        assert main(["evaluate", "--policy", f"sac-d:{ENV}", "--condition", "normal", "--episodes", str(n),
                     "--seed", "0", "--out", str(out), "--quiet"]) == 0
        rec = json.loads(out.read_text())
        returns[n] = [e["return"] for e in rec["conditions"]["normal"]["episodes"]]
    capsys.readouterr()
    assert returns[1][0] == returns[3][0]
    assert len(set(returns[3])) == 3


def test_a_dataset_does_not_depend_on_num_envs():
    """With the shipped SAC agent (where batch sizes 1, 5 and 16 used to give three hashes) and across a
    second call of POLICY_ROWS rows (20 environments)."""
    from gpdp.collect import collect_dataset, load_behaviour_policy

    policy = load_behaviour_policy(ENV)
    hashes = {n: collect_dataset(policy, size=2400, seed=3, env_id=ENV, num_envs=n, progress=False).content_hash()
              for n in (1, 5, 20)}
    assert len(set(hashes.values())) == 1, hashes


def test_the_random_policy_draws_per_row():
    from gpdp.evaluation import RandomPolicy

    policy = RandomPolicy(-np.ones(2), np.ones(2), seed=4)
    alone = [policy.act(np.zeros((1, 3))) for _ in range(3)]
    policy.seed(4)
    beside = [policy.act(np.zeros((5, 3))) for _ in range(3)]
    for a, b in zip(alone, beside, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(beside[0][0], beside[0][1])


def test_the_video_is_the_recorded_episode_0(tmp_path):
    """`gpdp render` plays episode 0 of `gpdp evaluate` (same seed, condition and failure): its return over the
    rendered steps is that record's, for a stochastic policy evaluated three episodes at a time."""
    import subprocess
    import sys

    pytest.importorskip("PIL")
    pytest.importorskip("imageio")
    rec_file = tmp_path / "e.json"
    assert main(["evaluate", "--policy", f"sac-s:{ENV}", "--condition", "shifted", "--episodes", "3", "--seed", "2",
                 "--out", str(rec_file), "--quiet"]) == 0
    rewards = read_record(rec_file)["conditions"]["shifted"]["episodes"][0]["rewards"]
    res = subprocess.run([sys.executable, "-m", "gpdp.cli", "render", "--policy", f"sac-s:{ENV}", "--seed", "2",
                          "--condition", "shifted", "--max-steps", "400", "--every", "50", "--width", "64",
                          "--height", "48", "--quiet", "--out", str(tmp_path / "v.gif")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    video = json.loads(res.stdout.strip().splitlines()[-1])
    steps = min(400, len(rewards))
    assert video["steps"] == steps
    # The record keeps its per-step rewards in float32 (gpdp.records); each differs from the float64 reward the
    # render sums by at most half a float32 ulp, so the two sums agree within that bound over the rendered steps.
    bound = float(np.sum(np.abs(rewards[:steps]))) * 2.0 ** -24 + 1e-9
    assert video["return"] == pytest.approx(float(np.sum(rewards[:steps], dtype=np.float64)), abs=bound)
