#!/usr/bin/env bash
# The whole cross-task campaign (results/tasks/sweep.toml), from the SAC behaviour agents to the shipped agents;
# every step is skipped or resumed when it has run before, so the script can be stopped (SIGTERM to it or to
# the sweep: every running step keeps its checkpoint) and run again:
#
#     bash experiments/tasks_campaign.sh            # from the repository root; hours on 2 cores
#
#   1. `gpdp sweep results/tasks/sweep.toml --jobs 2`: the two SAC agents (one per core; or resumed, if they
#      were started as the `gpdp collect sac` commands `--dry-run` prints), the datasets, GPDP and D-QL seeds
#      0-2 per task, each task's table;
#   2. ships each task's SAC agent as sac-s:/sac-d:TASK (experiments/ship_task_sac.sh, with its evaluation);
#   3. `python experiments/tasks_table.py`: the table across tasks;
#   4. ships training seed 0 of GPDP and D-QL per task (scripts/ship_agent.py; an agent shipped before stays);
#   5. `gpdp reproduce --env TASK` on the shipped agents (the check the issue asks for; runs/reproduce/).
set -euo pipefail
cd "$(dirname "$0")/.."
tasks=(Hopper-v5 HalfCheetah-v5)
# the commit the runs are trained at, for their provenance (kept from the first call when the sweep resumes)
[ -f results/tasks/campaign-commit.txt ] || git rev-parse --short HEAD > results/tasks/campaign-commit.txt
commit=$(cat results/tasks/campaign-commit.txt)
gpdp sweep results/tasks/sweep.toml --jobs 2
for t in "${tasks[@]}"; do
  bash experiments/ship_task_sac.sh "$t"
done
python experiments/tasks_table.py
for t in "${tasks[@]}"; do
  lower=$(echo "$t" | tr '[:upper:]' '[:lower:]')
  for kind in gpdp dql; do
    if [ ! -f "src/gpdp/assets/$t/$kind/shipped.json" ]; then
      python scripts/ship_agent.py "results/tasks/$lower/runs/$kind-seed0" --kind "$kind" \
        --trained-by "gpdp sweep results/tasks/sweep.toml --jobs 2 (at $commit)" \
        --results "results/tasks/$lower/results.json"
    fi
  done
  gpdp reproduce --env "$t" --quiet  # into runs/reproduce/<task>-shipped
done
du -sh src/gpdp/assets
