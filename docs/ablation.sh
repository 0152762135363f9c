#!/usr/bin/env bash
# The ablation of docs/results.md: the paper preset with one task change turned back at a time
# (combined reward only), and the whole earlier task, then one table row per run.
#
#   bash docs/ablation.sh [OUT]        # OUT defaults to runs/ablation; about 1.5 h on 2 CPU cores
#
# Each run is `python -m arbjax.train --preset paper --variants combined` plus the flags below,
# evaluated under the sound protocol (12 seeds x 100 episodes) by the train command itself.
set -euo pipefail
out=${1:-runs/ablation}
mkdir -p "$out"

# Sub-policies the task change needs that do not ship: the same 24K paper-scene trajectories
# imitated with the velocity input, and a position-only sub-policy for the tall obstacle.
[ -f "$out/ds24k/rrt_dataset.npz" ] || python -m arbjax.rrt_dataset --num-trajectories 24000 --seed 1 --out "$out/ds24k"
[ -d "$out/sp_velocity" ] || python -m arbjax.subpolicy --dataset "$out/ds24k/rrt_dataset.npz" --out "$out/sp_velocity" \
  --inputs position_velocity
[ -f "$out/ds24k_tall/rrt_dataset.npz" ] || python -m arbjax.rrt_dataset --num-trajectories 24000 --seed 1 --scene tall \
  --out "$out/ds24k_tall"
[ -d "$out/sp_tall" ] || python -m arbjax.subpolicy --dataset "$out/ds24k_tall/rrt_dataset.npz" --out "$out/sp_tall"

run() { name=$1; shift; python -m arbjax.train --preset paper --variants combined --run "$out/$name" --overwrite "$@"; }
run paper_task
run evidence_path --intent-evidence path
run beta250 --intent-beta 250
run end_true_goal --episode-end true_goal
run users_legacy --user-set legacy
run subpolicy_velocity --subpolicy "$out/sp_velocity"
run scene_tall --scene tall --subpolicy "$out/sp_tall"
run old_task --scene tall --episode-end true_goal --intent-beta 250 --intent-evidence path --user-set legacy

python -m arbjax.diagnostics --compare "$out"/{paper_task,evidence_path,beta250,end_true_goal,users_legacy,subpolicy_velocity,scene_tall,old_task}
