#!/usr/bin/env bash
# One GPU call for reports/five-arms (the paper's grid with the xArm7 as an unseen target), packed into OUT as it goes:
#   bash bench/perf/gpu_five_arms.sh OUT ROBOTS SEEDS PRECISION LIMIT_S [GRID]
# (1) the five-arm dataset: `sv-bench data --robots kuka,baxter,sawyer,wam,xarm7 --reuse data/paper` (the four
#     arms' labels taken from data/paper, whose pairs are the same: the xArm7 narrows no range; only the xArm7 is
#     swept), the same dataset, key and hash as the grid's data task makes; (2) the grid (every kind: references
#     beside the training) with the batched executor's GPU options, for at most LIMIT_S (exit 3: rerun to resume);
#     (3) its report. OUT gets five-run.txt (log), five-run_times.csv, five-report.tgz, five-store.db.gz (the MLflow
#     store, compacted) and five-data.tar.NN (the dataset in parts of 15 MB).
# ROBOTS: the CAD robots folder or a .tar.xz of it; the xArm7 resolves from example-robot-data (importable).
# A dry run on a CPU: SV_DEVICE=cpu SV_REUSE= with a small GRID (and the robots it names).
set -uo pipefail
out=$1; robots=$2; seeds=$3; prec=$4; limit=$5; grid=${6:-reports/five-arms/grid.toml}
device=${SV_DEVICE:-cuda}; reuse=${SV_REUSE-data/paper}
source "$(dirname "$0")/shim.sh"
export PYTHONUNBUFFERED=1
mkdir -p "$out" "$HOME/five"
log=$out/five-run.txt
if [[ $robots == *.tar.xz ]]; then
  mkdir -p "$HOME/robots" && tar -C "$HOME/robots" -xJf "$robots" && robots=$(dirname "$(ls -d "$HOME"/robots/*/README.md | head -1)")
fi
export SV_BENCH_ROBOTS_DIR=$robots
uri=sqlite:///$HOME/five/mlflow.db
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >>"$log" 2>&1
read -r names n_train n_eval h seed < <(python - "$grid" <<'EOF'
import sys
from sv_bench.grid_files import resolve_grid
d = resolve_grid(sys.argv[1]).data
print(",".join(d.robots), d.n_train, d.n_eval, d.h, d.seed)
EOF
)
echo "$(date +%T) data: $names, $n_train + $n_eval pairs, h $h${reuse:+, reusing $reuse}" >>"$log"
data=$(python -m sv_bench.cli data --robots "$names" --train "$n_train" --eval "$n_eval" --h "$h" --seed "$seed" \
  ${reuse:+--reuse "$reuse"} --device "$device" --quiet 2>>"$log" | tail -n 1)
[ -d "$data" ] || { echo "no dataset ($data)" >>"$log"; exit 1; }
echo "$(date +%T) dataset $data ($SECONDS s)" >>"$log"
tar -C "$(dirname "$data")" -cf - "$(basename "$data")" | split -b 15000000 -d -a 2 - "$out/five-data.tar."
t0=$SECONDS
python -m sv_bench.cli run --grid "$grid" --seeds "$seeds" --precision "$prec" --data "$data" --executor batched \
  --workers "${SV_WORKERS:-4}" --worker-kind thread --max-batch 100000 --cpu-workers 4 --device "$device" \
  --max-attempts 2 --time-limit "$limit" --quiet --tracking-uri "$uri" 2>&1 | tail -n 40 >>"$log"
rc=${PIPESTATUS[0]}
echo "$(date +%T) run exit $rc after $((SECONDS - t0)) s" >>"$log"
python -m sv_bench.perf.run_times "$uri" "$out/five-run_times.csv" >>"$log" 2>&1
python - "$HOME/five/mlflow.db" "$HOME/five/compact.db" <<'EOF'
import os, sqlite3, sys
if os.path.exists(sys.argv[2]):
    os.remove(sys.argv[2])
sqlite3.connect(sys.argv[1]).execute(f"VACUUM INTO '{sys.argv[2]}'")
EOF
gzip -c "$HOME/five/compact.db" > "$out/five-store.db.gz"
[ "$rc" -eq 0 ] || [ "$rc" -eq 3 ] || exit "$rc"
rep=$HOME/svreports/five-arms
rm -rf "$rep"
python -m sv_bench.cli report --grid "$grid" --seeds "$seeds" --precision "$prec" --data "$data" --tracking-uri "$uri" \
  --out "$rep" >>"$log" 2>&1
tar czf "$out/five-report.tgz" -C "$HOME/svreports" five-arms
echo "$(date +%T) done (run exit $rc)" >>"$log"
tail -n 30 "$log"
exit "$rc"
