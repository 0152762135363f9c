#!/usr/bin/env bash
# The extensions beyond the paper that docs/results.md reports, each the paper preset with one
# option changed (two for `both`), evaluated by the train command itself on the held-out
# episodes (evaluate's --seed 1234), and again on validation episodes (--seed 777) into
# RUN/eval_validation, where options are compared; then one table row per run, for each.
#
#   bash docs/extensions.sh [OUT]        # OUT defaults to runs/extensions; about 3 h on 2 CPU cores
set -euo pipefail
out=${1:-runs/extensions}
mkdir -p "$out"

run() {
  name=$1; shift
  python -m arbjax.train --preset paper --run "$out/$name" --overwrite "$@"
  python -m arbjax.evaluate --run "$out/$name" --seed 777 --out "$out/$name/eval_validation"
}
run paper                                # the paper's reading, no option: the headline run
run scores --actor-input scores          # the actor's layers also read the goal scores
run decision --actor-input decision      # ... and the FVMM's decision-point verdict
run state --actor-input state            # ... all of s_t: every goal's sub-policy and score
run obstacle_cost --intent-cost obstacle # intent's cost-to-go goes around the obstacle
run prominence --decision-test prominence  # decision points by the mixture's shape, not peak height
run peak_0.56 --peak-threshold 0.56      # the peak rule hands over later: a dominant score must pass ~0.7
run wrong_object --wrong-object-reward -10   # R_env -10 for a grasp of another object
run both --peak-threshold 0.56 --wrong-object-reward -10
for user in noisy_0.5 noisy_1.0 straight biased; do  # one model per user: trained on that user alone
  run "user_$user" --train-users "$user"
done

names=(paper scores decision state obstacle_cost prominence peak_0.56 wrong_object both)
python -m arbjax.diagnostics --compare "${names[@]/#/$out/}" --eval-dir eval_validation
python -m arbjax.diagnostics --compare "${names[@]/#/$out/}"
python -m arbjax.diagnostics --run "$out/decision" --episodes 20 --users noisy_0.5,noisy_1.0,straight,biased
users=(paper user_noisy_0.5 user_noisy_1.0 user_straight user_biased)
python -m arbjax.diagnostics --compare "${users[@]/#/$out/}" --eval-dir eval_validation
python -m arbjax.diagnostics --compare "${users[@]/#/$out/}"
