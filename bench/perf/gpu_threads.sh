#!/usr/bin/env bash
# One GPU call: one seed of the full grid by the new batched path with its groups in threads of one process
# (`--worker-kind thread`: one CUDA context, a stream per group, kernels side by side) at each PRECISION in turn,
# each cut off after LIMIT_S; results packed into OUT/perf as they come and kept in $HOME/gpuperf.
#   bash bench/perf/gpu_threads.sh OUT LIMIT_S PRECISION [PRECISION ...]
# Needs torch, pandas, pyarrow, scipy and mlflow importable. Run from the repository root.
set -u
out=$1; limit=$2; shift 2
source "$(dirname "$0")/shim.sh"
log=$out/log.txt
mkdir -p "$out/perf" "$HOME/gpuperf"
{ nvidia-smi; python -c "import torch; print(torch.__version__)"; } >>"$log" 2>&1
for prec in "$@"; do
  echo "grid $prec start $SECONDS" >>"$log"
  work=$HOME/sv-grid-threads-$prec
  timeout "$limit" python -m sv_bench.perf.grid_gpu --device cuda --only new --precision "$prec" --workers 4 \
    --worker-kind thread --quiet --out "$out/perf" --json "$out/perf/grid_full_gpu_threads_$prec.json" \
    --work "$work" >>"$log" 2>&1
  rc=$?
  echo "grid $prec end $SECONDS rc $rc" >>"$log"
  if [ "$rc" -ne 0 ]; then  # cut off or failed: what finished, from the store
    python -m sv_bench.perf.run_times "sqlite:///$work/new/mlflow.db" "$out/perf/cut_threads_${prec}_run_times.csv" >>"$log" 2>&1
  fi
  cp "$out"/perf/* "$HOME/gpuperf/"
done
echo "end $SECONDS" >>"$log"
tail -n 12 "$log"
