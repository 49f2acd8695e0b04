#!/usr/bin/env bash
# Ship a task's SAC behaviour agent of the cross-task campaign (results/tasks/sweep.toml) as sac-s:TASK /
# sac-d:TASK, after `gpdp sweep results/tasks/sweep.toml` has trained it into results/tasks/<task>/sac:
#
#     bash experiments/ship_task_sac.sh Hopper-v5
#
# copies the actor into src/gpdp/assets/TASK/sac/, plots the learning curve beside the run, and evaluates
# SAC-S and SAC-D under both conditions (10 protocol episodes, seed 0) into results/tasks/<task>/. Rerunnable.
set -euo pipefail
cd "$(dirname "$0")/.."
task=${1:?usage: ship_task_sac.sh TASK (e.g. Hopper-v5)}
lower=$(echo "$task" | tr '[:upper:]' '[:lower:]')
run=results/tasks/$lower/sac
asset=src/gpdp/assets/$task/sac
res=results/tasks/$lower
if ! python -c "import json,sys; c=json.load(open('$run/config.json')); p=json.load(open('$run/policy.json')); \
sys.exit(p.get('trained_steps', p.get('steps', -1)) != c['total_steps'])" 2>/dev/null; then
  echo "ship_task_sac: error: $run has not finished its SAC training (see $run/progress.csv)" >&2
  exit 1
fi
mkdir -p "$asset"
cp "$run/policy.msgpack" "$run/policy.json" "$asset/"
python -c "from gpdp.report import plot_learning_curve as p; p('$run/progress.csv', '$run/learning_curve.png', \
title='SAC on $task')"
gpdp info "sac-d:$task" > "$res/sac-info.txt"
for kind in sac-s sac-d; do
  gpdp evaluate --policy "$kind:$task" --condition both --episodes 10 --seed 0 --out "$res/$kind.json" --force \
    --quiet | tee "$res/$kind.txt"
done
