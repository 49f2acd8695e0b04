#!/usr/bin/env bash
# The precision-equivalence check of the update-speed issue: GPDP seeds 0 and 1, 100k updates on the hours
# dataset (recommended profile), acting parameters kept every 25k updates for the learning curves, with
# float32 or bfloat16 matmuls:
#
#   bash results/bench/precision/train.sh float32|bfloat16 [seeds, default "0 1"] [gpdp|dql]
#
# dql: Diffusion-QL with the campaign's settings (100 updates per dispatch); its float32 reference is the
# 100k-update snapshot of results/walker2d-v5-hours/runs/dql-seedN (the campaign trained 150k with a constant
# learning rate, so its first 100k updates are what a 100k run does).
# PRECISION_SRC=DIR trains with the package in DIR/src (a git worktree of a fixed commit), so editing this
# checkout meanwhile cannot change the runs. A stopped run resumes. The float32 runs were trained from a
# worktree of 4c9d3ad, which had no --matmul-precision option yet (float32 was the only precision), so the
# option is passed for bfloat16 only; history.json of each run names its commit.
set -euo pipefail
cd "$(dirname "$0")/../../.."
if [ -n "${PRECISION_SRC:-}" ]; then export PYTHONPATH="$PRECISION_SRC/src"; fi
precision=${1:?float32 or bfloat16}
DS=results/walker2d-v5-hours/dataset.npz
extra=(); [ "$precision" = bfloat16 ] && extra=(--matmul-precision bfloat16)
agent=${3:-gpdp}
dispatch=500; [ "$agent" = dql ] && dispatch=100
for seed in ${2:-0 1}; do
  out=results/bench/precision/runs/$agent-$precision-seed$seed
  [ -f "$out/agent.json" ] && { echo "done: $out"; continue; }
  resume=(); [ -f "$out/loop.json" ] && resume=(--resume)
  echo "$(date -u +%FT%TZ) training $out ${resume[*]}"
  gpdp train "$agent" --dataset $DS --out "$out" --seed "$seed" --steps 100000 --updates-per-dispatch $dispatch \
    --checkpoint-every 25000 --log-every 5000 --snapshot-every 25000 --quiet "${resume[@]}" "${extra[@]}"
done
echo "$(date -u +%FT%TZ) finished"
