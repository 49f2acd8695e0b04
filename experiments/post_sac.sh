#!/usr/bin/env bash
# After `gpdp collect sac` finished in runs/sac-walker2d: ship the agent, evaluate SAC-S/SAC-D, roll out the
# 1e6 dataset. Rerunnable (overwrites with --force).
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
run=runs/sac-walker2d
asset=src/gpdp/assets/Walker2d-v5/sac
mkdir -p "$asset" results/sac results/dataset results/bench
cp "$run/policy.msgpack" "$run/policy.json" "$asset/"
cp "$run/progress.csv" results/sac/progress.csv
python -c "from gpdp.report import plot_learning_curve; plot_learning_curve('results/sac/progress.csv', 'results/sac/learning_curve.png')"
gpdp info "$asset" > results/sac/info.txt
for kind in sac-s sac-d; do
  gpdp evaluate --policy $kind:Walker2d-v5 --condition both --episodes 10 --seed 0 --out results/sac/$kind.json --force --quiet | tee results/sac/$kind.txt
done
mkdir -p data
/usr/bin/time -v gpdp collect dataset --policy Walker2d-v5 --size 1000000 --seed 0 --num-envs 32 \
  --out data/walker2d-medium-expert.npz --force --quiet 2> results/dataset/collect_time.txt | tee results/dataset/collect.txt
gpdp dataset info data/walker2d-medium-expert.npz | tee results/dataset/info.txt
# throughput (run separately, nothing else on the machine):
#   python benchmarks/sac_speed.py --ours; <sb3 venv>/bin/python benchmarks/sac_speed.py --sb3
#   gpdp bench --json > results/bench/bench.json
