#!/usr/bin/env bash
# One short GPU call for [predict]: prediction throughput at fp32 / tf32 / bf16, with and without a CUDA graph,
# and each precision's eval accuracy (needs only torch, numpy, pandas, pyarrow and scipy: no wheels to stage).
#   bash bench/perf/gpu_predict.sh OUT [TIMEOUT_S]
set -u
out=$1; limit=${2:-300}
source "$(dirname "$0")/shim.sh"
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
timeout "$limit" python -m sv_bench.perf.predict_throughput --device cuda --engine-json reports/perf/engine_h100.json \
  --sizes 100,1000,10000,100000,1000000 --min-rows 10000000 --precisions fp32,tf32,bf16 --graph \
  --json "$out/predict_precisions.json" > "$out/predict_precisions.txt" 2>&1
echo "rc $?" >> "$out/predict_precisions.txt"
tail -n 30 "$out/predict_precisions.txt"
