#!/usr/bin/env bash
# One seed of the full grid per arm, one arm after another (same card, same lease), each from its own copy of the
# code; results in RESULTS as they come (JSON, timeline, run times, accuracies, log per arm; arms.log):
#   bash bench/perf/gpu_grid_arms.sh RESULTS 'NAME|TREE|GRID_GPU_ARGS' ...
# TREE: "." (this tree) or a folder holding another revision's sv/ bench/ kernels/ (the A/B arm, e.g. made by
# `git archive REV sv bench kernels`). Every arm: `python -m sv_bench.perf.grid_gpu --device cuda --only new
# --quiet` on this tree's data/paper, a fresh store, plus GRID_GPU_ARGS. Long: run it in the background (setsid)
# across calls on one warm machine; RESULTS/done marks the end. Needs torch, pandas, pyarrow, scipy and mlflow
# importable. Run from the repository root.
set -u
res=$1; shift
root=$PWD
mkdir -p "$res"
for arm in "$@"; do
  IFS="|" read -r arm_name tree args <<<"$arm"
  src=$root; [ "$tree" = "." ] || src=$root/$tree
  snap=$HOME/snap-$arm_name; rm -rf "$snap"; mkdir -p "$snap"
  for d in sv bench kernels; do cp -r "$src/$d" "$snap/"; done
  echo "arm $arm_name start $(date +%s) args: $args" >>"$res/arms.log"
  # shellcheck disable=SC2086 # GRID_GPU_ARGS is a list of arguments
  (cd "$snap" && source bench/perf/shim.sh &&
   python -m sv_bench.perf.grid_gpu --device cuda --only new --quiet --data "$root/data/paper" \
     --work "$HOME/gridwork-$arm_name" --out "$res" --json "$res/$arm_name.json" $args >"$res/$arm_name.log" 2>&1)
  echo "arm $arm_name rc $? end $(date +%s)" >>"$res/arms.log"
done
touch "$res/done"
