#!/usr/bin/env bash
# One seed of the full grid per arm, one arm after another (same card, same lease), each from its own copy of the
# code; results in RESULTS as they come (JSON, timeline, run times, accuracies, log per arm; arms.log):
#   bash bench/perf/gpu_grid_arms.sh RESULTS 'NAME|TREE|ARGS' ...
# TREE: "." (this tree) or a folder holding another revision's sv/ bench/ kernels/ (the A/B arm, e.g. made by
# `git archive REV sv bench kernels`). ARGS: arguments of `python -m sv_bench.perf.grid_gpu --device cuda --only new
# --quiet` (this tree's data/paper, a fresh store); or, starting with "run ", of `sv-bench run --grid full --data
# data/paper --device cuda --quiet` itself (a fresh store), so that the arm's wall is that command's, from start to
# exit. arms.log has every arm's start and end (seconds since the epoch, to the millisecond). Long: run it in the
# background (setsid) across calls on one warm machine; RESULTS/done marks the end. Needs torch, pandas, pyarrow,
# scipy and mlflow importable. Run from the repository root. SV_ARMS_DEVICE and SV_ARMS_GRID (default cuda, full;
# a grid other than full generates its data) try it elsewhere, e.g. SV_ARMS_DEVICE=cpu SV_ARMS_GRID=tiny.
set -u
res=$1; shift
root=$PWD
device=${SV_ARMS_DEVICE:-cuda}; grid=${SV_ARMS_GRID:-full}
data=(); [ "$grid" = full ] && data=(--data "$root/data/paper")
mkdir -p "$res"
for arm in "$@"; do
  IFS="|" read -r arm_name tree args <<<"$arm"  # not `name`: shim.sh, sourced below, uses that variable
  src=$root; [ "$tree" = "." ] || src=$root/$tree
  snap=$HOME/snap-$arm_name; work=$HOME/gridwork-$arm_name
  rm -rf "$snap" "$work"; mkdir -p "$snap" "$work"
  for d in sv bench kernels; do cp -r "$src/$d" "$snap/"; done
  echo "arm $arm_name start $(date +%s.%3N) args: $args" >>"$res/arms.log"
  # shellcheck disable=SC2086 # ARGS is a list of arguments
  (cd "$snap" && source bench/perf/shim.sh &&
   if [ "${args%% *}" = run ]; then
     python -m sv_bench run --grid "$grid" "${data[@]}" --device "$device" --quiet \
       --tracking-uri "sqlite:///$work/mlflow.db" --data-dir "$work/data" ${args#run} >"$res/$arm_name.log" 2>&1
   else
     python -m sv_bench.perf.grid_gpu --grid "$grid" --device "$device" --only new --quiet "${data[@]}" \
       --work "$work" --out "$res" --json "$res/$arm_name.json" $args >"$res/$arm_name.log" 2>&1
   fi)
  echo "arm $arm_name rc $? end $(date +%s.%3N)" >>"$res/arms.log"
done
touch "$res/done"
