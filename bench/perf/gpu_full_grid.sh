#!/usr/bin/env bash
# The GPU run behind reports/full/ (an H200, SV_GRID_WORKERS=4) and the GPU rows of reports/performance.md.
#   bash bench/perf/gpu_full_grid.sh benches OUT        training + prediction throughput (JSON + tables in OUT)
#   bash bench/perf/gpu_full_grid.sh grid OUT SEEDS LIMIT  the full grid on the committed dataset, resumable:
#                                                  rerun until it exits 0 (3 = time limit reached, resume)
#   bash bench/perf/gpu_full_grid.sh report OUT SEEDS   reports/full from the runs, packed into OUT/full-SEEDS.tgz
#   bash bench/perf/gpu_full_grid.sh session DIR SEEDS [nobench]  all of it as one background job: benches (not
#                                                  with nobench), then the grid with 1, 2 .. SEEDS seeds, a
#                                                  report after each (DIR/steps logs the steps, DIR/done
#                                                  marks the end)
#   bash bench/perf/gpu_full_grid.sh watch DIR OUT SECONDS  wait for a session (at most SECONDS), then pack its
#                                                  logs, JSONs, latest report, the task timings so far
#                                                  (OUT/run_times.csv, read from the store) and a copy of the
#                                                  store without artifacts (OUT/mlflow.db.gz.00, .01 ..) into OUT
# Off the machine, a grid cut off mid-way still gives a (partial) report: cat OUT/mlflow.db.gz.* | gunzip >
# PATH/mlflow.db, then
#   sv-bench report --grid full --data data/paper --seeds N --tracking-uri sqlite:///PATH/mlflow.db --out DIR
# A session runs in the background, so it outlives a time-limited remote shell and the GPU never waits
# between shells; start it with setsid, then check on it (and collect what it has) with watch.
# SV_GRID_WORKERS=K: K groups trained at once (sv-bench run --workers K; default 1).
# Tracking store: ./mlflow-full.db (artifacts beside it; a session: DIR/mlflow.db), or $SV_GRID_URI.
# Needs torch with CUDA and mlflow. Run from the repository root; the project itself need not be installed.
set -uo pipefail
source "$(dirname "$0")/shim.sh"  # sv, sv_bench, sv_kernels importable without an install
what=$1; out=$2
export PYTHONUNBUFFERED=1
uri=${SV_GRID_URI:-sqlite:///$PWD/mlflow-full.db}
case $what in
  benches)
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
    timeout 150 python -m sv_bench.perf.train_throughput --device cuda --tasks 1,4,16,48 --n-train 100000 --n-eval 10000 \
      --epochs 1 --repeats 3 --seq-tasks 2 --json "$out/train_svnet.json"
    timeout 150 python -m sv_bench.perf.train_throughput --device cuda --kind mt --robots 3 --sl 1 --tasks 1,4,12 --n-train 100000 \
      --n-eval 10000 --epochs 1 --repeats 3 --seq-tasks 2 --json "$out/train_mt.json"
    timeout 150 python -m sv_bench.perf.predict_throughput --device cuda --engine-json reports/perf/engine_h100.json \
      --json "$out/predict.json"
    ;;
  grid)
    seeds=$3; limit=${4:-}  # no LIMIT: run to the end
    workers=${SV_GRID_WORKERS:-1}  # groups trained at once, each in its own process
    t0=$(date +%s)
    grid() {
      echo "$(date +%T) grid: $seeds seed(s), $1 worker(s)" | tee -a "$out/grid-$seeds.txt"
      python -m sv_bench.cli run --grid full --data data/paper --executor batched --max-batch 48 --device cuda \
        --workers "$1" --seeds "$seeds" --max-attempts 3 ${limit:+--time-limit "$limit"} --quiet \
        --tracking-uri "$uri" 2>&1 | tail -n 60 | tee -a "$out/grid-$seeds.txt"
      return "${PIPESTATUS[0]}"
    }
    grid "$workers"; rc=$?
    # failed tasks with several workers: retried (resumed) in one process, the path measured before
    if [ "$rc" -eq 1 ] && [ "$workers" -gt 1 ]; then grid 1; rc=$?; fi
    echo "exit $rc after $(( $(date +%s) - t0 )) s wall" | tee -a "$out/grid-$seeds.txt"
    exit "$rc"
    ;;
  report)
    seeds=$3
    rm -rf "$out/report-$seeds"
    python -m sv_bench.cli report --grid full --data data/paper --seeds "$seeds" --tracking-uri "$uri" \
      --out "$out/report-$seeds/full" && tar czf "$out/full-$seeds.tgz" -C "$out/report-$seeds" full
    ;;
  session)
    seeds=$3; mkdir -p "$out"; rm -f "$out/done"
    export SV_GRID_URI=${SV_GRID_URI:-sqlite:///$out/mlflow.db}
    step() { echo "$(date +%T) start $*" >>"$out/steps"; bash "$0" "$@"; echo "$(date +%T) end $1 rc=$?" >>"$out/steps"; }
    [ "${4:-}" = nobench ] || step benches "$out"
    for s in $(seq 1 "$seeds"); do
      step grid "$out" "$s"
      step report "$out" "$s"
    done
    touch "$out/done"
    ;;
  watch)
    dir=$2; out=$3; secs=$4; t0=$(date +%s)
    # packs every 30 s, not only at the end: a remote shell killed at its time limit still returns the last pack
    pack() {
      python - "${SV_GRID_URI:-sqlite:///$dir/mlflow.db}" "$out/run_times.csv" "$out/mlflow.db.tmp" >"$out/store.txt" <<'PY'
import sqlite3, sys
from sv.tracking import sqlite_file
try:
    con = sqlite3.connect(f"file:{sqlite_file(sys.argv[1])}?mode=ro", uri=True, timeout=30)
    print("runs by status:", dict(con.execute("select status, count(*) from runs group by status").fetchall()))
    # task timings straight from the store, so a grid cut off mid-way still says how fast it went
    rows = con.execute("select t.value, r.status, r.start_time, r.end_time, (r.end_time - r.start_time) / 1000.0"
                       " from runs r join tags t on t.run_uuid = r.run_uuid and t.key = 'task_key'"
                       " order by r.start_time").fetchall()
    with open(sys.argv[2], "w") as f:
        f.write("task_key,status,start_ms,end_ms,seconds\n")
        f.writelines(",".join("" if v is None else str(v) for v in row) + "\n" for row in rows)
    # a consistent copy of the store (runs, params, metrics; no weights) for `sv-bench report` off the machine
    dst = sqlite3.connect(sys.argv[3])
    con.backup(dst)
    dst.close()
except sqlite3.Error as e:
    print("no store yet:", e)
PY
      if [ -e "$out/mlflow.db.tmp" ]; then
        # gzipped, in parts of 15 MiB (a returned file may hold 16): cat mlflow.db.gz.* | gunzip > mlflow.db
        gzip -1 -c "$out/mlflow.db.tmp" >"$out/db.gz.tmp" && rm -f "$out"/mlflow.db.gz.* \
          && split -b 15m -d "$out/db.gz.tmp" "$out/mlflow.db.gz."
        rm -f "$out/mlflow.db.tmp" "$out/db.gz.tmp"
      fi
      latest=$(ls -t "$dir"/full-*.tgz 2>/dev/null | head -n 1)
      [ -n "$latest" ] && cp "$latest" "$out/"
      tar czf "$out/logs.tgz.tmp" -C "$dir" --exclude=mlflow.db --exclude=mlartifacts --exclude='report-*' \
        --exclude='full-*.tgz' . && mv "$out/logs.tgz.tmp" "$out/logs.tgz"
    }
    n=0
    while [ ! -e "$dir/done" ] && [ $(( $(date +%s) - t0 )) -lt "$secs" ]; do
      sleep 5; n=$((n + 1)); [ $((n % 6)) -eq 0 ] && pack
    done
    pack
    cat "$dir/steps" "$out/store.txt" 2>/dev/null
    tail -n 25 "$dir/session.log" 2>/dev/null
    ls -la "$out"
    ;;
  *) echo "gpu_full_grid.sh: unknown mode '$what' (benches|grid|report|session|watch)" >&2; exit 2 ;;
esac
