#!/usr/bin/env bash
# One GPU call's worth of the [speed] measurements, packed into OUT as it goes:
#   bash bench/perf/gpu_speed.sh OUT [PRECISION] [GRID_LIMIT_S]
# (1) the graphs-vs-eager check at fp32 (its verdict; synthetic data, about 35 s on an H100); (2) one seed of the
# full grid by the new batched path at PRECISION (default tf32; `python -m sv_bench.perf.grid_gpu --only new`,
# 4 groups at once, the reference fits in 4 processes beside them; 246 s at tf32 on an H100, 2026-12-21)
# -> OUT/perf/grid_full_gpu.json with its timeline, run times and each task's final accuracy; cut off after
# GRID_LIMIT_S (default 500): then the run times are read from its store. The results are also kept in
# $HOME/gpuperf, so a next call on the same warm machine can add today's path (`--only baseline`, merged into
# that JSON) or the other precision (`--json` of its own).
# Needs torch, pandas, pyarrow, scipy and mlflow importable. Run from the repository root.
set -u
out=$1; prec=${2:-tf32}; grid_limit=${3:-500}
source "$(dirname "$0")/shim.sh"
log=$out/log.txt
mkdir -p "$out/perf"
{ nvidia-smi; python -c "import torch; print(torch.__version__)"; } >>"$log" 2>&1
echo "check start $SECONDS" >>"$log"
timeout 90 python -m sv_bench.perf.grid_gpu --check --no-speed --device cuda --precision fp32 >>"$log" 2>&1
echo "grid start $SECONDS" >>"$log"
timeout "$grid_limit" python -m sv_bench.perf.grid_gpu --device cuda --only new --precision "$prec" --workers 4 --quiet \
  --out "$out/perf" --work "$HOME/sv-grid-gpu" >>"$log" 2>&1
rc=$?
echo "grid end $SECONDS rc $rc" >>"$log"
if [ "$rc" -ne 0 ]; then  # cut off: what finished, from the store
  python -m sv_bench.perf.run_times "sqlite:///$HOME/sv-grid-gpu/new/mlflow.db" "$out/perf/cut_run_times.csv" >>"$log" 2>&1
fi
mkdir -p "$HOME/gpuperf" && cp "$out"/perf/* "$HOME/gpuperf/"
echo "end $SECONDS" >>"$log"
tail -n 8 "$log"
