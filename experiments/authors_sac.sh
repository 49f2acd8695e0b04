#!/usr/bin/env bash
# The authors' behaviour agent for Walker2d-v5, after training it with
#
#     gpdp collect sac --profile authors --env Walker2d-v5 --steps 1000000 --seed 0 --eval-episodes 10 \
#         --out runs/walker2d-v5-authors/sac
#
# (fixed alpha 0.2, 10k random start steps, every training episode reset with seed 2203; resumable with
# --resume): ship it as sac-s:Walker2d-v5@authors / sac-d:Walker2d-v5@authors, keep its learning curve, and
# evaluate it under both conditions with both episode rules (ten start states; the authors' one start state).
# The campaign on its dataset is then `gpdp sweep results/walker2d-v5-authors/sweep.toml`. Rerunnable.
set -euo pipefail
cd "$(dirname "$0")/.."
run=runs/walker2d-v5-authors/sac
asset=src/gpdp/assets/Walker2d-v5/sac-authors
res=results/walker2d-v5-authors/sac
mkdir -p "$asset" "$res"
cp "$run/policy.msgpack" "$run/policy.json" "$asset/"
cp "$run/progress.csv" "$run/config.json" "$run/history.json" "$res/"
python -c "from gpdp.report import plot_learning_curve as p; p('$res/progress.csv', '$res/learning_curve.png', \
title='SAC trained as the authors did, Walker2d-v5')"
gpdp info sac-d:Walker2d-v5@authors > "$res/info.txt"
for kind in sac-s sac-d; do
  for rule in protocol authors; do
    gpdp evaluate --policy "$kind:Walker2d-v5@authors" --condition both --episodes 10 --seed 0 \
      --episode-seeds "$rule" --out "$res/$kind-$rule.json" --force --quiet | tee "$res/$kind-$rule.txt"
  done
done
