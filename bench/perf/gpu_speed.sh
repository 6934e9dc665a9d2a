#!/usr/bin/env bash
# One GPU call's worth of the [speed] / [references] measurements, packed into OUT as it goes:
#   bash bench/perf/gpu_speed.sh OUT [PRECISION] [BUDGET_S] [GRID_LIMIT_S]
# (1) the graph-vs-eager check (both protocols' steps, synthetic data); (2) one seed of the full grid by the new
# batched path at PRECISION (default tf32; `python -m sv_bench.perf.grid_gpu --only new`, 4 groups at once, the
# reference fits in 4 processes beside them) -> OUT/perf/grid_full_gpu.json, its timeline and run times (cut off
# after GRID_LIMIT_S, default 440: then the run times read from its store); (3) in what is left of BUDGET_S
# (default 575) the modern protocol's floors, 5 seeds (OUT/modern_floors.json, written after every size).
# Needs torch, pandas, pyarrow, scipy and mlflow importable. Run from the repository root.
set -u
out=$1; prec=${2:-tf32}; budget=${3:-575}; grid_limit=${4:-440}
source "$(dirname "$0")/shim.sh"
log=$out/log.txt
mkdir -p "$out/perf"
{ nvidia-smi; python -c "import torch; print(torch.__version__)"; } >>"$log" 2>&1
echo "check start $SECONDS" >>"$log"
timeout 150 python -m sv_bench.perf.grid_gpu --check --no-speed --device cuda --precision "$prec" >>"$log" 2>&1
echo "grid start $SECONDS" >>"$log"
timeout "$grid_limit" python -m sv_bench.perf.grid_gpu --device cuda --only new --precision "$prec" --workers 4 --quiet \
  --out "$out/perf" --work "$HOME/sv-grid-gpu" >>"$log" 2>&1
rc=$?
echo "grid end $SECONDS rc $rc" >>"$log"
if [ "$rc" -ne 0 ]; then  # cut off: what finished, from the store
  python -m sv_bench.perf.run_times "sqlite:///$HOME/sv-grid-gpu/new/mlflow.db" "$out/perf/cut_run_times.csv" >>"$log" 2>&1
fi
left=$((budget - SECONDS))
echo "floors start $SECONDS (left $left s)" >>"$log"
if [ "$left" -gt 30 ]; then
  timeout "$left" python -m sv_bench.perf.modern_floors --data data/paper --seeds 5 --device cuda \
    --out "$out/modern_floors.json" >>"$log" 2>&1
fi
echo "end $SECONDS" >>"$log"
tail -n 8 "$log"
