#!/usr/bin/env bash
# One prepared GPU check (for a short loan of a GPU machine): install with the cuda extra, run a short test
# subset, the bench, and a GPDP training of as many updates as fit in 8 minutes, printing updates/s.
#   bash benchmarks/device_check.sh            (writes $OUT/ or ./device-check/)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-device-check}
mkdir -p "$OUT"
python3 -m venv .device-venv
. .device-venv/bin/activate
pip install -q -e ".[cuda,dev]"
python -c "import jax; print('devices:', jax.devices())" | tee "$OUT/devices.txt"
python -m pytest -q tests/test_gp.py tests/test_diffusion.py tests/test_gpdp.py -x 2>&1 | tail -3 | tee "$OUT/tests.txt"
gpdp bench --json --only gpdp_update_steps_per_s,dql_update_steps_per_s,gpdp_action_ms_1,gpdp_action_ms_10 \
  | tee "$OUT/bench.json"
# GPDP training on a synthetic dataset (nothing to download): 8 minutes, then the updates per second it reached
python - <<'PY' 2>&1 | tee "$OUT/train.txt"
import time, numpy as np
from gpdp.agents.gpdp import GPDP, GPDPConfig
from gpdp.bench import _random_data
from gpdp.training import make_chunk_fn
import jax, jax.numpy as jnp
agent = GPDP(GPDPConfig(), 17, 6)
data = _random_data(1_000_000)
chunk = make_chunk_fn(agent.update, 256, 1000)
state = agent.init(jax.random.PRNGKey(0))
state, _ = chunk(state, data, jax.random.PRNGKey(1), jnp.uint32(0)); jax.block_until_ready(state)
t0, step = time.perf_counter(), 1000
while time.perf_counter() - t0 < 480:
    state, _ = chunk(state, data, jax.random.PRNGKey(1), jnp.uint32(step)); jax.block_until_ready(state)
    step += 1000
dt = time.perf_counter() - t0
print(f"GPDP training on {jax.devices()[0].device_kind}: {step - 1000} updates in {dt:.0f} s = {(step - 1000) / dt:.1f} updates/s")
PY
