#!/usr/bin/env bash
# The extensions beyond the paper that docs/results.md reports, each the paper preset with one
# option changed, evaluated under the sound protocol by the train command itself; then one
# table row per run.
#
#   bash docs/extensions.sh [OUT]        # OUT defaults to runs/extensions; about 30 min on 2 CPU cores
set -euo pipefail
out=${1:-runs/extensions}
mkdir -p "$out"

run() { name=$1; shift; python -m arbjax.train --preset paper --run "$out/$name" --overwrite "$@"; }
run scores --actor-input scores          # the actor's layers also read the goal scores
run decision --actor-input decision      # ... and the FVMM's decision-point verdict
run obstacle_cost --intent-cost obstacle # intent's cost-to-go goes around the obstacle
run prominence --decision-test prominence  # decision points by the mixture's shape, not peak height

python -m arbjax.diagnostics --compare "$out"/{scores,decision,obstacle_cost,prominence}
python -m arbjax.diagnostics --run "$out/decision" --episodes 20 --users noisy_0.5,noisy_1.0,straight,biased
