"""bfloat16 matmuls (gpdp.kernels): the AMX kernel against XLA on the same bfloat16-rounded operands, its
gradient, vmap, determinism, the emulated fallback, the build and the precision option of the agents."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpdp import kernels
from gpdp.errors import GPDPError

HAS_AMX = kernels.cpu_has_amx() and kernels.acceleration() == "amx"


def _bf(x):
    return jnp.asarray(x, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32)


def _ref(a, b):
    """The exact product of the rounded operands (float64 accumulation)."""
    return np.asarray(_bf(a), np.float64) @ np.asarray(_bf(b), np.float64)


SHAPES = [(256, 256, 256), (256, 39, 256), (256, 256, 1), (37, 50, 70), (1, 3, 1), (300, 17, 6), (64, 512, 96)]


@pytest.mark.parametrize("m,k,n", SHAPES)
def test_product_matches_rounded_operands(m, k, n):
    rng = np.random.default_rng(m * 1000 + k + n)
    a = rng.normal(size=(m, k)).astype(np.float32)
    b = rng.normal(size=(k, n)).astype(np.float32)
    out = np.asarray(jax.jit(kernels.bf16_matmul)(a, b), np.float64)
    ref = _ref(a, b)
    # only the float32 summation order differs from the exact product of the rounded operands
    assert np.abs(out - ref).max() <= 2e-6 * np.sqrt(k) * np.abs(ref).max() + 1e-6
    # and rounding the operands is what separates it from the float32 product (it is not a float32 matmul)
    if k >= 16:
        assert np.abs(out - a.astype(np.float64) @ b).max() > 1e-4


@pytest.mark.parametrize("m,k,n", [(256, 256, 256), (37, 50, 70), (256, 23, 1)])
def test_gradient_is_the_bf16_backward_products(m, k, n):
    rng = np.random.default_rng(k)
    x = jnp.asarray(rng.normal(size=(m, k)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, n)) / np.sqrt(k), jnp.float32)
    g = jnp.asarray(rng.normal(size=(m, n)), jnp.float32)
    _, vjp = jax.vjp(kernels.bf16_matmul, x, w)
    dx, dw = vjp(g)
    for got, ref in ((dx, _ref(g, w.T)), (dw, _ref(x.T, g))):
        got = np.asarray(got, np.float64)
        assert got.shape == ref.shape
        assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max() + 1e-6


def test_vmap_over_an_ensemble_and_broadcast_inputs():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(128, 40)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(2, 40, 24)), jnp.float32)
    out = jax.jit(jax.vmap(kernels.bf16_matmul, (None, 0)))(x, w)
    ref = np.stack([_ref(x, w[i]) for i in range(2)])
    assert np.abs(np.asarray(out) - ref).max() < 1e-4
    xs = jnp.stack([x, -x])
    out = jax.jit(jax.vmap(kernels.bf16_matmul, (0, None)))(xs, w[0])
    assert np.abs(np.asarray(out) - np.stack([_ref(x, w[0]), _ref(-x, w[0])])).max() < 1e-4
    loss = lambda w: jnp.sum(jnp.tanh(jax.vmap(kernels.bf16_matmul, (None, 0))(x, w)))
    gw = jax.jit(jax.grad(loss))(w)
    gref = jax.grad(lambda w: jnp.sum(jnp.tanh(jnp.einsum("bk,ekn->ebn", x, w))))(w)
    assert float(jnp.abs(gw - gref).max() / jnp.abs(gref).max()) < 0.05


def test_leading_axes_and_deterministic():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(4, 64, 33)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(33, 300)), jnp.float32)
    f = jax.jit(kernels.bf16_matmul)
    out = f(x, w)
    assert out.shape == (4, 64, 300)
    assert np.array_equal(np.asarray(out), np.asarray(f(x, w)))
    assert np.abs(np.asarray(out).reshape(-1, 300) - _ref(x.reshape(-1, 33), w)).max() < 1e-4


def test_dense_dot_general_rejects_other_contractions():
    with pytest.raises(ValueError, match="Dense's contraction"):
        kernels.bf16_dot_general(jnp.ones((2, 3)), jnp.ones((2, 3)), (((0,), (0,)), ((), ())))
    with pytest.raises(GPDPError, match="unknown matmul precision"):
        kernels.dot_general_for("float16")
    assert kernels.dot_general_for("float32") is None


@pytest.mark.skipif(not HAS_AMX, reason="needs a CPU with AMX-BF16")
def test_emulated_fallback_gives_the_same_products(tmp_path):
    """GPDP_DISABLE_AMX: XLA on the rounded operands; the same numbers as the kernel up to summation order."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(96, 70)).astype(np.float32)
    b = rng.normal(size=(70, 40)).astype(np.float32)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    code = ("import sys, json, numpy as np, jax; from gpdp import kernels; d = sys.argv[1];"
            "out = kernels.bf16_matmul(np.load(d + '/a.npy'), np.load(d + '/b.npy'));"
            "np.save(d + '/out.npy', np.asarray(out)); print(json.dumps(kernels.acceleration()))")
    env = dict(os.environ, GPDP_DISABLE_AMX="1")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]).startswith("emulated (GPDP_DISABLE_AMX")
    emulated = np.load(tmp_path / "out.npy")
    amx = np.asarray(kernels.bf16_matmul(a, b))
    assert np.abs(emulated - amx).max() < 1e-4


def test_build_is_cached_and_needs_a_compiler(tmp_path, monkeypatch):
    if kernels._compiler() is None:
        pytest.skip("no C++ compiler")
    monkeypatch.setenv("GPDP_KERNEL_CACHE", str(tmp_path / "cache"))
    lib = kernels.build()
    assert lib.exists() and lib.parent == tmp_path / "cache"
    assert kernels.build() == lib  # cached: same file, not rebuilt
    assert not list(lib.parent.glob("*.part"))
    monkeypatch.setattr(kernels, "_compiler", lambda: None)
    monkeypatch.setenv("GPDP_KERNEL_CACHE", str(tmp_path / "other"))
    with pytest.raises(GPDPError, match="C\\+\\+ compiler"):
        kernels.build()


def test_agents_train_in_bfloat16_close_to_float32():
    """A few updates of GPDP in each precision from the same start: finite and close losses; float32 is still
    flax's own Dense (the precision option leaves it untouched)."""
    from gpdp.agents.gpdp import GPDP, GPDPConfig
    from gpdp.bench import _random_data
    from gpdp.training import make_chunk_fn

    data = _random_data(2000)
    losses = {}
    for precision in ("float32", "bfloat16"):
        agent = GPDP(GPDPConfig(hidden=(64, 64), matmul_precision=precision), 17, 6)
        state = agent.init(jax.random.PRNGKey(0))
        chunk = make_chunk_fn(agent.update, 64, 20)
        state, m = chunk(state, data, jax.random.PRNGKey(1), jnp.uint32(0))
        losses[precision] = {k: float(np.mean(v)) for k, v in m.items()}
        assert all(np.isfinite(v) for v in losses[precision].values())
    for key in ("eps_loss", "v_loss", "q_loss"):
        assert losses["bfloat16"][key] == pytest.approx(losses["float32"][key], rel=0.05)


def test_old_configs_load_as_float32():
    from gpdp.agents.gpdp import GPDPConfig

    assert GPDPConfig.from_dict({"beta_min": 0.1}).matmul_precision == "float32"
    assert GPDPConfig.from_dict({"matmul_precision": "bfloat16"}).matmul_precision == "bfloat16"
    with pytest.raises(GPDPError, match="unknown matmul precision"):
        GPDPConfig(matmul_precision="int8")


def test_bfloat16_gpdp_trains_resumes_identically_acts_and_records_its_route(tmp_path):
    """The whole path in bfloat16: same seed, same parameters (a resumed run too), the saved agent acts in
    bfloat16 and its history names the matmul route; a bad --matmul-precision is one clean error line."""
    from conftest import make_dataset

    from gpdp.agents.gpdp import GPDPConfig, GPDPPolicy, train_gpdp
    from gpdp.checkpoint import describe_checkpoint
    from gpdp.cli import main

    cfg = GPDPConfig(hidden=(32, 32, 32), gp_points=50, num_action_samples=4, gp_max_iter=50,
                     matmul_precision="bfloat16")
    ds = make_dataset(n_episodes=4, ep_len=30, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    kw = dict(steps=300, updates_per_dispatch=50, log_every=100, checkpoint_every=100, progress=False)
    train_gpdp(cfg, ds, tmp_path / "a", **kw)
    assert not train_gpdp(cfg, ds, tmp_path / "b", stop_after=150, **kw)["done"]
    train_gpdp(cfg, ds, tmp_path / "b", resume=True, **kw)
    train_gpdp(GPDPConfig(**{**cfg.__dict__, "matmul_precision": "float32"}), ds, tmp_path / "f", **kw)
    hashes = {k: [x for x in describe_checkpoint(tmp_path / k).splitlines() if x.startswith("params-hash:")]
              for k in "abf"}
    assert hashes["a"] == hashes["b"] and hashes["a"]
    assert hashes["a"] != hashes["f"]  # the precision is not a no-op
    meta = json.loads((tmp_path / "a" / "agent.json").read_text())
    assert meta["config"]["matmul_precision"] == "bfloat16"
    assert meta["run_history"]["started"]["bf16_matmul"] == kernels.acceleration()
    pol = GPDPPolicy.load(tmp_path / "a", seed=1)
    obs = np.random.default_rng(0).normal(size=(3, 17)).astype(np.float32)
    act = pol.act(obs)
    assert act.shape == (3, 6) and np.all(np.abs(act) <= 1)
    np.testing.assert_array_equal(act, GPDPPolicy.load(tmp_path / "a", seed=1).act(obs))
    ds.save(tmp_path / "ds.npz")
    assert main(["train", "gpdp", "--dataset", str(tmp_path / "ds.npz"), "--out", str(tmp_path / "x"),
                 "--matmul-precision", "float16", "--steps", "10"]) == 2
    assert not (tmp_path / "x").exists()


def test_bench_reports_both_precisions():
    from gpdp.bench import run_bench

    res = run_bench(quick=True, only=("gpdp_update_steps_per_s",))
    assert res["gpdp_update_steps_per_s_float32"] > 0 and res["gpdp_update_steps_per_s_bfloat16"] > 0
    assert res["gpdp_update_steps_per_s"] == res[f"gpdp_update_steps_per_s_{res['matmul_precision']}"]
    assert res["machine"]["bf16_matmul"] == kernels.status()


@pytest.mark.skipif(not HAS_AMX, reason="needs a CPU with AMX-BF16")
def test_splitting_products_over_threads_changes_no_bit():
    """The kernel shares each large product between two threads; with GPDP_AMX_THREADS=1 it uses one. Twenty
    bfloat16 GPDP updates at the paper's sizes give bit-identical parameters either way, and in the environment
    of a one-core `gpdp sweep --jobs` step (also single-threaded XLA matmuls)."""
    from gpdp.sweep import job_env

    code = ("import hashlib, numpy as np, jax, jax.numpy as jnp\n"
            "from gpdp.agents.gpdp import GPDP, GPDPConfig\n"
            "from gpdp.bench import _random_data\n"
            "from gpdp.training import make_chunk_fn\n"
            "agent = GPDP(GPDPConfig(matmul_precision='bfloat16'), 17, 6)\n"
            "state, _ = make_chunk_fn(agent.update, 256, 20)(agent.init(jax.random.PRNGKey(0)), "
            "_random_data(3000), jax.random.PRNGKey(1), jnp.uint32(0))\n"
            "print(hashlib.sha256(b''.join(np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(state)))"
            ".hexdigest())\n")
    hashes = []
    for threads in (None, "1", "job"):
        env = dict(os.environ)
        env.pop("GPDP_AMX_THREADS", None)
        if threads == "job":
            env = job_env((0,))
            assert env["GPDP_AMX_THREADS"] == "1" and "--xla_cpu_multi_thread_eigen=false" in env["XLA_FLAGS"]
        elif threads:
            env["GPDP_AMX_THREADS"] = threads
        proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        hashes.append(proc.stdout.strip().splitlines()[-1])
    assert hashes[0] == hashes[1] == hashes[2] and len(hashes[0]) == 64


def test_auto_precision_is_bfloat16_only_where_accelerated():
    from gpdp.agents.gpdp import GPDP, GPDPConfig

    assert GPDPConfig().matmul_precision == "auto"
    expected = "bfloat16" if kernels.acceleration() in ("amx", "gpu") else "float32"
    assert GPDP(GPDPConfig(hidden=(8,)), 17, 6).config.matmul_precision == expected
    assert kernels.resolve_precision("float32") == "float32"
    code = ("from gpdp.agents.gpdp import GPDP, GPDPConfig; "
            "print(GPDP(GPDPConfig(hidden=(8,)), 17, 6).config.matmul_precision)")
    env = dict(os.environ, GPDP_DISABLE_AMX="1", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "float32"  # emulated bfloat16 would be slower: not chosen


@pytest.mark.skipif(not sys.platform.startswith("linux") or os.uname().machine != "x86_64",
                    reason="OpenBLAS's Haswell kernels are x86-64's")
def test_every_record_names_the_blas_kernels_that_rebuild_the_gp_guidance():
    """OpenBLAS picks its kernels by CPU type unless OPENBLAS_CORETYPE forces a set, and the GP guidance rebuilt
    at load takes its last bits from them: the machine record names the set in effect, forced or not."""
    code = "from gpdp.checkpoint import machine; print(machine()['blas'])"
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENBLAS_")}
    forced = subprocess.run([sys.executable, "-c", code], env=env | {"OPENBLAS_CORETYPE": "Haswell"},
                            capture_output=True, text=True, check=True).stdout.strip()
    own = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert forced.startswith("openblas ") and forced.count("Haswell") == len(forced.split("; ")), forced
    assert own.startswith("openblas ") and len(own.split("; ")) == len(forced.split("; ")), own


def test_bench_names_the_machine_and_the_matmul_limit_and_refuses_unknown_keys(capsys):
    from gpdp.bench import format_bench, run_bench
    from gpdp.checkpoint import cpu_model, instruction_set_path
    from gpdp.cli import main
    from gpdp.errors import GPDPError

    with pytest.raises(GPDPError, match="unknown key 'nonsense_key'; the keys: gpdp_update_steps_per_s"):
        run_bench(quick=True, only=("nonsense_key",))
    assert main(["bench", "--only", "nonsense_key"]) == 2
    assert capsys.readouterr().err.startswith("gpdp: error: gpdp bench --only: unknown key 'nonsense_key'")
    res = run_bench(quick=True, only=("matmul_gflops_256_float32", "gpdp_update_gflop"))
    assert res["matmul_gflops_256_float32"] > 0
    assert 0.9 < res["gpdp_update_gflop"] < 1.3  # XLA's count for the paper's networks at batch 256: ~1.08
    m = res["machine"]
    assert m["cpu_model"] == cpu_model() and m["instruction_set"] == instruction_set_path() != ""
    assert res["packages"]["jax"] and res["packages"]["numpy"]
    assert m["cpu_model"] in format_bench(res) and m["instruction_set"] in format_bench(res)


# ---- float32-blas: float32 products by the process's BLAS through the FFI call ----------------------------------

HAS_BLAS = kernels.blas_route().startswith("blas")
needs_blas = pytest.mark.skipif(not HAS_BLAS, reason="no CBLAS sgemm found in this process")


@needs_blas
@pytest.mark.parametrize("m,k,n", SHAPES)
def test_blas_product_and_its_gradient_are_xlas_within_float32_rounding(m, k, n):
    """Forward and both backward products against float64 references, within float32 summation error."""
    rng = np.random.default_rng(m * 7 + k * 3 + n)
    x = jnp.asarray(rng.normal(size=(m, k)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, n)), jnp.float32)
    x64, w64 = np.asarray(x, np.float64), np.asarray(w, np.float64)
    tol = 8 * k * np.finfo(np.float32).eps * (np.abs(x64) @ np.abs(w64)).max()
    out = jax.jit(kernels.blas_matmul)(x, w)
    assert out.shape == (m, n) and out.dtype == jnp.float32
    assert np.abs(np.asarray(out, np.float64) - x64 @ w64).max() <= tol
    g = jnp.asarray(rng.normal(size=(m, n)), jnp.float32)
    dx, dw = jax.jit(jax.vjp(kernels.blas_matmul, x, w)[1])(g)
    g64 = np.asarray(g, np.float64)
    assert np.abs(np.asarray(dx, np.float64) - g64 @ w64.T).max() <= 8 * n * np.finfo(np.float32).eps * (
        np.abs(g64) @ np.abs(w64.T)).max()
    assert np.abs(np.asarray(dw, np.float64) - x64.T @ g64).max() <= 8 * m * np.finfo(np.float32).eps * (
        np.abs(x64.T) @ np.abs(g64)).max()


@needs_blas
def test_blas_product_takes_leading_axes_vmap_and_repeats_bit_for_bit():
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(4, 64, 33)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(2, 33, 30)), jnp.float32)
    f = jax.jit(kernels.blas_matmul)
    out = f(x, w[0])
    assert out.shape == (4, 64, 30)
    assert np.array_equal(np.asarray(out), np.asarray(f(x, w[0])))
    np.testing.assert_allclose(np.asarray(out), np.asarray(x @ w[0]), rtol=1e-5, atol=1e-4)
    ens = jax.jit(jax.vmap(kernels.blas_matmul, (None, 0)))(x[0], w)
    np.testing.assert_allclose(np.asarray(ens), np.asarray(jnp.einsum("mk,ekn->emn", x[0], w)), rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="Dense's contraction"):
        kernels.blas_dot_general(jnp.ones((2, 3)), jnp.ones((2, 3)), (((0,), (0,)), ((), ())))
    assert kernels.dot_general_for("float32-blas") is kernels.blas_dot_general
    assert kernels.blas_status().startswith("blas (") and "sgemm" in kernels.blas_status()


def test_auto_never_resolves_to_float32_blas():
    assert kernels.resolve_precision("auto") in ("float32", "bfloat16")
    assert kernels.resolve_precision("float32-blas") == "float32-blas"


def test_float32_blas_without_a_blas_is_a_clear_error(monkeypatch):
    """Where no CBLAS sgemm can be found, an agent asking for float32-blas stops with a GPDPError naming float32."""
    from gpdp.agents.gpdp import GPDP, GPDPConfig

    monkeypatch.setattr(kernels, "_state", {})
    monkeypatch.setattr(kernels, "find_sgemm", lambda: None)
    with pytest.raises(GPDPError, match="float32-blas cannot run here: no CBLAS sgemm found.*use float32"):
        GPDP(GPDPConfig(hidden=(8, 8), matmul_precision="float32-blas"), 3, 2)


@needs_blas
def test_gpdp_and_dql_train_on_the_blas_route_deterministically_and_close_to_xla():
    """Updates from the same start on both float32 routes: the BLAS route repeats bit for bit, and its losses
    stay within float32 drift of XLA's after 20 updates."""
    from gpdp.agents.diffusion_ql import DQL, DQLConfig
    from gpdp.agents.gpdp import GPDP, GPDPConfig
    from gpdp.bench import _random_data
    from gpdp.checkpoint import params_hash
    from gpdp.training import make_chunk_fn

    data = _random_data(2000)
    for agent_cls, config_cls, keys in ((GPDP, GPDPConfig, ("eps_loss", "v_loss", "q_loss")),
                                        (DQL, DQLConfig, ("bc_loss", "critic_loss"))):
        losses, hashes = {}, []
        for precision in ("float32", "float32-blas", "float32-blas"):
            agent = agent_cls(config_cls(hidden=(64, 64), matmul_precision=precision), 17, 6)
            state = agent.init(jax.random.PRNGKey(0))
            chunk = make_chunk_fn(agent.update, 64, 20)
            state, m = chunk(state, data, jax.random.PRNGKey(1), jnp.uint32(0))
            losses[precision] = {k: float(np.mean(v)) for k, v in m.items()}
            if precision == "float32-blas":
                hashes.append(params_hash(state.params if hasattr(state, "params") else state))
        assert hashes[0] == hashes[1]
        for key in keys:
            assert losses["float32-blas"][key] == pytest.approx(losses["float32"][key], rel=1e-3), key


def test_bench_names_the_fastest_matmul_library_and_divides_by_it():
    """matmul_libraries_256_float32 holds numpy's BLAS, XLA and the FFI route, each a positive rate or why it is
    unavailable; the best is the largest rate, and the update's share divides by it."""
    from gpdp.bench import format_bench, run_bench

    res = run_bench(quick=True, only=("matmul_libraries_256_float32", "gpdp_update_steps_per_s", "gpdp_update_gflop"))
    libs = res["matmul_libraries_256_float32"]
    assert any(k.startswith("numpy (") for k in libs) and "XLA default" in libs
    assert "XLA + BLAS FFI (float32-blas)" in libs
    rates = {k: v for k, v in libs.items() if isinstance(v, float)}
    assert all(v > 0 for v in rates.values()) and len(rates) >= 2
    assert all(isinstance(v, float) or v.startswith("unavailable (") for v in libs.values())
    best = res["matmul_best_256_float32"]
    assert best["gflops"] == max(rates.values()) and rates[best["library"]] == best["gflops"]
    assert res["gpdp_update_share_of_matmul_rate"] == pytest.approx(
        res["gpdp_update_gflops_float32"] / best["gflops"], abs=1e-3)
    assert best["library"] in format_bench(res)
