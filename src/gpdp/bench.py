"""`gpdp bench`: throughput and latency of the hot paths, medians over repeats after compilation.

Keys: gpdp_update_steps_per_s (batch 256, the paper's networks, Adam, matmuls in the default precision, named
by `matmul_precision`) with gpdp_update_steps_per_s_float32 / _bfloat16 for each precision (the default's is
the same measurement; in a full run also _float32_blas where that route can run), the same for
dql_update_steps_per_s, gpdp_action_ms_1 / _10 (one guided
action for 1 / 10 environments, numpy in and out, GP with 1000 points), gp_fit_s_1000 / gp_fit_s_5000
(hyper-parameter fit + factorisation, 17-d states, 6 outputs), dql_update_steps_per_s,
sgpr_fit_s_50000_m1000 (sparse GP, 50k states, 1000 inducing points, sigma_p^2 held at 4 as the recommended
profile does), gpdp_action_ms_1_m1000 / _10_m1000 (one guided action with that sparse GP).

The limit the updates run against: matmul_gflops_256_float32 (a chain of 256 x 256 x 256 float32 products in
XLA, the shape of a hidden layer at batch 256) and gpdp_update_gflop (XLA's count of one GPDP update's
floating-point work); gpdp_update_gflops_float32 = updates/s x GFLOP per update. XLA's product is not the only
one on a CPU, so matmul_libraries_256_float32 measures the same chain of products (each one's input the
previous one's output, an orthogonal matrix so nothing grows) in every library this process can call: numpy's
BLAS, XLA's default CPU dot, the BLAS through gpdp.kernels' FFI call (matmul precision float32-blas) and, in a
full run, XLA's dot under its oneDNN and XNNPACK options (one child process each, XLA reads its flags at
start). matmul_best_256_float32 names the fastest; gpdp_update_share_of_matmul_rate is the update's rate over
that best one, gpdp_update_share_of_xla_matmul_rate over XLA's tanh chain (the older key).
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _random_data(n: int, obs_dim: int = 17, act_dim: int = 6, seed: int = 0):
    from gpdp.training import DeviceData

    rng = np.random.default_rng(seed)
    return DeviceData(jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
                      jnp.asarray(rng.uniform(-1, 1, (n, act_dim)), jnp.float32),
                      jnp.asarray(rng.normal(size=n), jnp.float32),
                      jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
                      jnp.zeros(n, jnp.float32))


def update_steps_per_s(agent, batch_size: int, updates: int, repeats: int) -> float:
    from gpdp.training import make_chunk_fn

    data = _random_data(100_000)
    chunk = make_chunk_fn(agent.update, batch_size, updates)
    state = agent.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    state, m = chunk(state, data, key, jnp.uint32(0))  # compile
    jax.block_until_ready(state)
    box = {"state": state, "step": updates}

    def run():
        s, _ = chunk(box["state"], data, key, jnp.uint32(box["step"]))
        jax.block_until_ready(s)
        box["state"] = s
        box["step"] += updates

    return updates / _median_time(run, repeats)


def gpdp_action_ms(num_envs: int, gp_points: int = 1000, calls: int = 200, sparse: bool = False) -> float:
    """One guided action; `sparse`: with a SparseGP of `gp_points` inducing points (fitted on 4x as many)."""
    from gpdp.agents.gpdp import GPDP, GPDPConfig, GPDPPolicy, Guidance
    from gpdp.gp import ExactGP, GPHyperparameters, SparseGP, kmeans_inducing

    rng = np.random.default_rng(0)
    agent = GPDP(GPDPConfig(), 17, 6)
    state = agent.init(jax.random.PRNGKey(0))
    hp = GPHyperparameters(0.05, 1.0, 3.0)
    if sparse:
        x = rng.normal(size=(4 * gp_points, 17))
        gp = SparseGP.from_data(x, rng.uniform(-1, 1, (len(x), 6)), kmeans_inducing(x, gp_points, iters=2), hp)
    else:
        x = rng.normal(size=(gp_points, 17))
        gp = ExactGP.from_hyperparameters(x, rng.uniform(-1, 1, (gp_points, 6)), hp)
    g = Guidance(gp, np.zeros(17), np.ones(17), "altered", 0, 0.0, 0.0)
    pol = GPDPPolicy(agent, {"noise": state.noise, "q": state.q, "v": state.v}, g, -np.ones(6), np.ones(6))
    obs = rng.normal(size=(num_envs, 17))
    pol.act(obs)
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        pol.act(obs)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def gp_fit_s(n: int, repeats: int) -> float:
    from gpdp.gp import ExactGP

    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 17))
    w = rng.normal(size=(17, 6)) / 4
    y = np.tanh(x @ w) + 0.05 * rng.normal(size=(n, 6))
    return _median_time(lambda: ExactGP.fit(x, y), repeats)


def sgpr_fit_s(n: int, m: int, repeats: int) -> float:
    """SparseGP.fit on n states along smooth synthetic trajectories (50 of n / 50 steps), 6 outputs."""
    from gpdp.gp import SparseGP

    rng = np.random.default_rng(n)
    steps = n // 50
    t = np.linspace(0, 8 * np.pi, steps)[None, :, None]
    phase = rng.uniform(0, 2 * np.pi, (50, 1, 17))
    x = (np.sin(t * rng.uniform(0.5, 1.5, (1, 1, 17)) + phase) + 0.05 * rng.normal(size=(50, steps, 17)))
    x = x.reshape(-1, 17)
    w = rng.normal(size=(17, 6)) / 4
    y = np.tanh(x @ w) + 0.05 * rng.normal(size=(len(x), 6))
    return _median_time(lambda: SparseGP.fit(x, y, m, signal_variance=4.0), repeats)


KEYS = ("gpdp_update_steps_per_s", "dql_update_steps_per_s", "gpdp_action_ms_1", "gpdp_action_ms_10",
        "gp_fit_s_1000", "gp_fit_s_5000", "sgpr_fit_s_50000_m1000", "gpdp_action_ms_1_m1000",
        "gpdp_action_ms_10_m1000", "matmul_gflops_256_float32", "matmul_libraries_256_float32", "gpdp_update_gflop")

# XLA options that hand its CPU dots to another library (measured in a child process each; `None` where this
# jaxlib does not know the flag: the child then fails and the library is reported as unavailable)
XLA_LIBRARY_FLAGS = {"XLA + oneDNN": "--xla_cpu_use_onednn=true",
                     "XLA + XNNPACK": "--xla_cpu_experimental_xnn_fusion_type=dot"}


def matmul_gflops(n: int = 256, calls: int = 200, repeats: int = 5) -> float:
    """GFLOP/s of an n x n x n float32 product in XLA on this device, `calls` chained products per timing."""
    a = jnp.asarray(np.random.default_rng(0).normal(size=(n, n)) / np.sqrt(n), jnp.float32)

    @jax.jit
    def chain(x):
        return jax.lax.fori_loop(0, calls, lambda _, y: jnp.tanh(y @ a), x)

    jax.block_until_ready(chain(a))
    return 2 * n**3 * calls / _median_time(lambda: jax.block_until_ready(chain(a)), repeats) / 1e9


def _orthogonal(n: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(n, n)))
    return q.astype(np.float32)


def chain_gflops(library: str, n: int = 256, calls: int = 100, repeats: int = 5) -> float:
    """GFLOP/s of `calls` chained n x n x n float32 products, y <- y @ q (q orthogonal), by one library in this
    process: 'numpy' (its BLAS, a Python loop), 'xla' (XLA's dot in one compiled loop) or 'blas-ffi' (the BLAS
    through gpdp.kernels' FFI call, in the same compiled loop)."""
    q = _orthogonal(n)
    x0 = np.random.default_rng(1).normal(size=(n, n)).astype(np.float32)
    if library == "numpy":
        def run():
            y = x0
            for _ in range(calls):
                y = y @ q
            return y
    else:
        from gpdp import kernels

        mm = (lambda y, w: y @ w) if library == "xla" else kernels.blas_matmul
        qj, xj = jnp.asarray(q), jnp.asarray(x0)
        loop = jax.jit(lambda y: jax.lax.fori_loop(0, calls, lambda _, y: mm(y, qj), y))

        def run():
            return jax.block_until_ready(loop(xj))
    run()  # compile, warm up
    return 2 * n**3 * calls / _median_time(run, repeats) / 1e9


def _library_in_child(flags: str, n: int, calls: int, repeats: int) -> float | str:
    """chain_gflops('xla') in a child process whose XLA_FLAGS add `flags`; an error line when it fails."""
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
    code = ("import json, sys; from gpdp.bench import chain_gflops; "
            f"print(json.dumps(chain_gflops('xla', {n}, {calls}, {repeats})))")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        return "unavailable (" + ((proc.stderr.strip().splitlines() or ["failed"])[-1])[:200] + ")"
    return float(json.loads(proc.stdout.strip().splitlines()[-1]))


def matmul_libraries(n: int = 256, calls: int = 100, repeats: int = 5, children: bool = True) -> dict:
    """{library: GFLOP/s or 'unavailable (why)'} for the chain of n^3 float32 products in each library."""
    from threadpoolctl import threadpool_info

    from gpdp import kernels

    blas = [f"{i.get('internal_api')} {i.get('version') or ''}".strip() + f", {i.get('architecture')} kernel"
            for i in threadpool_info() if i.get("user_api") == "blas"]
    out: dict = {f"numpy ({blas[0] if blas else 'its BLAS'})": round(chain_gflops("numpy", n, calls, repeats), 1),
                 "XLA default": round(chain_gflops("xla", n, calls, repeats), 1)}
    route = kernels.blas_route()
    out["XLA + BLAS FFI (float32-blas)"] = (round(chain_gflops("blas-ffi", n, calls, repeats), 1)
                                           if route.startswith("blas") else route)
    if children:
        for name, flags in XLA_LIBRARY_FLAGS.items():
            rate = _library_in_child(flags, n, calls, repeats)
            out[f"{name} ({flags})"] = round(rate, 1) if isinstance(rate, float) else rate
    return out


def update_gflop(agent, batch_size: int = 256) -> float | None:
    """XLA's floating-point operation count of one update (cost analysis of the compiled chunk of one)."""
    from gpdp.training import chunk_fn

    data = _random_data(10_000)
    state = agent.init(jax.random.PRNGKey(0))
    compiled = jax.jit(chunk_fn(agent.update, batch_size, 1)).lower(state, data, jax.random.PRNGKey(1),
                                                                     jnp.uint32(0)).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    flops = (cost or {}).get("flops")
    return None if flops is None else float(flops) / 1e9


def run_bench(quick: bool = False, only: tuple[str, ...] = ()) -> dict:
    from gpdp import kernels
    from gpdp.agents.diffusion_ql import DQL, DQLConfig
    from gpdp.agents.gpdp import GPDP, GPDPConfig
    from gpdp.checkpoint import all_packages
    from gpdp.checkpoint import machine as describe_machine
    from gpdp.errors import GPDPError

    unknown = [o for o in only if not any(o == k or o.startswith(k + "_") for k in KEYS)]
    if unknown:
        raise GPDPError(f"gpdp bench --only: unknown key {unknown[0]!r}; the keys: {', '.join(KEYS)}")
    want = (lambda k: not only or any(o == k or o.startswith(k + "_") for o in only))
    machine = {**describe_machine(), "jax_backend": jax.default_backend(), "jax": jax.__version__,
               "device": f"{len(jax.devices())} x {jax.devices()[0].device_kind}"}
    res: dict = {"quick": quick, "machine": machine, "packages": all_packages()}
    reps = 3 if quick else 7
    for key, agent_cls, config_cls, updates in (("gpdp_update_steps_per_s", GPDP, GPDPConfig, 100 if quick else 500),
                                                ("dql_update_steps_per_s", DQL, DQLConfig, 20 if quick else 100)):
        if not want(key):
            continue
        default = config_cls().resolved().matmul_precision
        # float32-blas (the BLAS through gpdp.kernels' FFI call) beside XLA's float32 where it can run, in a full run
        extra = ("float32-blas",) if not quick and kernels.blas_route().startswith("blas") else ()
        for precision in ("float32", "bfloat16", *extra):
            agent = agent_cls(config_cls(matmul_precision=precision), 17, 6)
            res[f"{key}_{precision.replace('-', '_')}"] = round(update_steps_per_s(agent, 256, updates, reps), 1)
        res[key] = res[f"{key}_{default}"]
        res["matmul_precision"] = default
    if any(k.endswith("_bfloat16") for k in res):
        machine["bf16_matmul"] = kernels.status()  # what the bfloat16 measurements ran on
    if want("gpdp_action_ms_1"):
        res["gpdp_action_ms_1"] = round(gpdp_action_ms(1, calls=100 if quick else 500), 3)
    if want("gpdp_action_ms_10"):
        res["gpdp_action_ms_10"] = round(gpdp_action_ms(10, calls=100 if quick else 500), 3)
    if want("gp_fit_s_1000"):
        res["gp_fit_s_1000"] = round(gp_fit_s(1000, 1 if quick else 3), 2)
    if want("gp_fit_s_5000"):
        res["gp_fit_s_5000"] = None if quick else round(gp_fit_s(5000, 1), 1)
    if want("sgpr_fit_s_50000_m1000"):
        res["sgpr_fit_s_50000_m1000"] = None if quick else round(sgpr_fit_s(50_000, 1000, 1), 1)
    for envs in (1, 10):
        if want(f"gpdp_action_ms_{envs}_m1000"):
            res[f"gpdp_action_ms_{envs}_m1000"] = round(gpdp_action_ms(envs, calls=100 if quick else 500,
                                                                       sparse=True), 3)
    if want("matmul_gflops_256_float32"):
        res["matmul_gflops_256_float32"] = round(matmul_gflops(calls=50 if quick else 200), 1)
    if want("matmul_libraries_256_float32"):
        libs = matmul_libraries(calls=50 if quick else 100, repeats=3 if quick else 5, children=not quick)
        res["matmul_libraries_256_float32"] = libs
        rates = {k: v for k, v in libs.items() if isinstance(v, float)}
        best = max(rates, key=rates.get)
        res["matmul_best_256_float32"] = {"library": best, "gflops": rates[best]}
    if want("gpdp_update_gflop"):
        flop = update_gflop(GPDP(GPDPConfig(matmul_precision="float32"), 17, 6))
        res["gpdp_update_gflop"] = None if flop is None else round(flop, 3)
    if res.get("gpdp_update_gflop") and "gpdp_update_steps_per_s_float32" in res:
        res["gpdp_update_gflops_float32"] = round(res["gpdp_update_gflop"] * res["gpdp_update_steps_per_s_float32"], 1)
        if "matmul_best_256_float32" in res:
            res["gpdp_update_share_of_matmul_rate"] = round(res["gpdp_update_gflops_float32"]
                                                            / res["matmul_best_256_float32"]["gflops"], 3)
        if res.get("matmul_gflops_256_float32"):
            res["gpdp_update_share_of_xla_matmul_rate"] = round(res["gpdp_update_gflops_float32"]
                                                                / res["matmul_gflops_256_float32"], 3)
    if "gpdp_update_steps_per_s" in res and "dql_update_steps_per_s" in res:
        res["dql_to_gpdp_update_ratio"] = round(res["dql_update_steps_per_s"] / res["gpdp_update_steps_per_s"], 3)
    return res


def format_bench(res: dict) -> str:
    lines = ["| metric | value |", "|---|---:|"]
    for k, v in res.items():
        if k in ("machine", "quick", "matmul_precision", "packages"):
            continue
        if k == "matmul_libraries_256_float32":
            lines += [f"| {k}: {lib} | {rate} |" for lib, rate in v.items()]
            continue
        if k == "matmul_best_256_float32":
            v = f"{v['gflops']} ({v['library']})"
        lines.append(f"| {k} | {'skipped (--quick)' if v is None else v} |")
    m = res["machine"]
    lines.append(f"\n{m['cpus']} CPUs, {m.get('cpu_model', m['processor'])}; {m.get('instruction_set')}; "
                 f"JAX {m['jax']} on {m['jax_backend']} ({m.get('device')})"
                 + (f"; default matmul precision {res['matmul_precision']}" if "matmul_precision" in res else "")
                 + (f", bfloat16 matmuls: {m['bf16_matmul']}" if "bf16_matmul" in m else "")
                 + (" (quick)" if res["quick"] else ""))
    return "\n".join(lines)
