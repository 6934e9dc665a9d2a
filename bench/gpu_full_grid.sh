#!/usr/bin/env bash
# The H100 run behind reports/full/ and the GPU rows of reports/performance.md.
#   bash bench/gpu_full_grid.sh benches OUT        training + prediction throughput (JSON + tables in OUT)
#   bash bench/gpu_full_grid.sh grid OUT SEEDS LIMIT  the full grid on the committed dataset, resumable:
#                                                  rerun until it exits 0 (3 = time limit reached, resume)
#   bash bench/gpu_full_grid.sh timing OUT         start/end of every task run (CSV)
#   bash bench/gpu_full_grid.sh report OUT SEEDS   reports/full from the runs, packed into OUT
# Tracking store: ./mlflow-full.db (artifacts beside it). Needs torch with CUDA and mlflow.
set -uo pipefail
what=$1; out=$2
export PYTHONUNBUFFERED=1
uri=${SV_GRID_URI:-sqlite:///$PWD/mlflow-full.db}
case $what in
  benches)
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
    python bench/train_throughput.py --device cuda --tasks 1,4,16,48 --n-train 100000 --n-eval 10000 \
      --epochs 1 --repeats 3 --seq-tasks 2 --json "$out/train_svnet.json"
    python bench/train_throughput.py --device cuda --kind mt --robots 3 --sl 1 --tasks 1,4,12 --n-train 100000 \
      --n-eval 10000 --epochs 1 --repeats 3 --seq-tasks 2 --json "$out/train_mt.json"
    python bench/predict_throughput.py --device cuda --engine-json reports/perf/engine_h100.json \
      --json "$out/predict.json"
    ;;
  grid)
    seeds=$3; limit=$4
    t0=$(date +%s)
    python -m sv.cli run --grid full --data data/paper --executor batched --max-batch 48 --device cuda \
      --seeds "$seeds" --max-attempts 3 --time-limit "$limit" --quiet --tracking-uri "$uri" 2>&1 \
      | tail -n 60 | tee -a "$out/grid-$seeds.txt"
    echo "exit ${PIPESTATUS[0]} after $(( $(date +%s) - t0 )) s wall" | tee -a "$out/grid-$seeds.txt"
    ;;
  timing)  # start/end of every task run (what a partial grid leaves to plan the next one)
    python - "$uri" "$out/run_times.csv" <<'PY'
import csv, sys
from sv.tracking import Tracker
runs = [r for r in Tracker(sys.argv[1]).find_runs({}, status=None) if "task_key" in r.tags]
with open(sys.argv[2], "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["task_key", "status", "start_ms", "end_ms", "seconds"])
    for r in sorted(runs, key=lambda r: r.start_time or 0):
        sec = (r.end_time - r.start_time) / 1000 if r.end_time and r.start_time else ""
        w.writerow([r.tags["task_key"], r.status, r.start_time, r.end_time, sec])
print(f"{len(runs)} task runs -> {sys.argv[2]}")
PY
    ;;
  report)
    seeds=$3
    python -m sv.cli report --grid full --data data/paper --seeds "$seeds" --tracking-uri "$uri" --out reports/full \
      && tar czf "$out/full.tgz" reports/full
    ;;
esac
