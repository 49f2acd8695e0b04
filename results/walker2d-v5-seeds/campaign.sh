#!/usr/bin/env bash
# The multi-seed hours-scale campaign of the guidance-fidelity issue: GPDP seeds 1-2 (300k updates),
# Diffusion-QL seeds 1-2 (150k) and one authors-profile GPDP seed, beside the seed-0 agents of results/walker2d-v5-hours/runs, with the acting
# parameters kept every 50k updates for the learning curves. Each run resumes from its last checkpoint, so
# rerunning this script continues where it was stopped (`bash results/walker2d-v5-seeds/campaign.sh`).
# Settings are those of `gpdp reproduce --preset hours` (same dataset path, dispatch, checkpoint and log sizes).
# GPDP_SRC=DIR trains with the package in DIR/src (a git worktree of a fixed commit), so that editing this
# checkout while the campaign runs cannot change the code of the runs that start later.
# The same campaign as a sweep file (here or on a Ray cluster): sweep.toml beside this script, docs/sweeps.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
if [ -n "${GPDP_SRC:-}" ]; then export PYTHONPATH="$GPDP_SRC/src"; fi
DS=results/walker2d-v5-hours/dataset.npz
RUNS=results/walker2d-v5-hours/runs
train() {  # agent seed steps dispatch name [extra options]
  local agent=$1 seed=$2 steps=$3 upd=$4 name=$5; shift 5
  local out=$RUNS/$name-seed$seed
  if [ -f "$out/agent.json" ]; then echo "done: $out"; return; fi
  local resume=(); [ -f "$out/loop.json" ] && resume=(--resume)
  echo "$(date -u +%FT%TZ) training $out ${resume[*]}"
  gpdp train "$agent" --dataset $DS --out "$out" --seed "$seed" --steps "$steps" --updates-per-dispatch "$upd" \
    --checkpoint-every 50000 --log-every 5000 --snapshot-every 50000 --quiet "${resume[@]}" "$@"
}
train gpdp 1 300000 500 gpdp
train gpdp 2 300000 500 gpdp
train dql 1 150000 100 dql
train dql 2 150000 100 dql
# the authors' profile trains with beta_min = 1 (its other settings act after training: refit the guidance
# with `gpdp train gpdp --refit-guidance --profile authors --out $RUNS/gpdp-authors-seed0 --dataset $DS`)
train gpdp 0 300000 500 gpdp-authors --beta-min 1
echo "$(date -u +%FT%TZ) campaign finished"
