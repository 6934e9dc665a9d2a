#!/usr/bin/env bash
# The GPU runs behind reports/full and reports/full-modern (>= 5 seeds, one store, resumable):
#   bash bench/perf/gpu_protocols.sh GRID OUT SEEDS PRECISION LIMIT [TRUE_SV]
# trains the grid's training tasks (data, baselines, MT-Nets, transfers; SV_KINDS=data,baseline,mt,transfer,reference
# adds the reference fits, run in SV_CPU_WORKERS processes beside the groups, default 0: one at a time ahead of the
# next group; without them, run them beside the report with `sv-bench run --kinds data,reference`) on the committed dataset with the batched
# executor (SV_WORKERS groups at once, default 4, in threads of one process (SV_WORKER_KIND=process: processes),
# of at most SV_MAX_BATCH tasks, default 100000: no cap), for at most LIMIT seconds (exit 3: rerun the same command to resume; what finished
# is reported anyway), then writes the report (OUT/GRID-report.tgz, with raw_runs.csv), the runs' start/end times (OUT/GRID-run_times.csv) and,
# with TRUE_SV (a .npz from `sv-bench analyze --engine-only`), the network analysis of the full-data baselines.
# Store: $HOME/svstore/mlflow.db (kept while the machine is). Every SV_SNAPSHOT_S seconds (default 60; 0: off) while
# the grid runs, OUT/GRID-store.db.gz (a consistent copy of a SQLite store) and OUT/GRID-run_times.csv are refreshed, so a
# call cut off by its time limit still brings back what finished (`sv-bench report --tracking-uri sqlite:///GRID-store.db`).
# Run from the repository root.
set -uo pipefail
source "$(dirname "$0")/shim.sh"  # sv, sv_bench, sv_kernels importable without an install
export PYTHONUNBUFFERED=1
grid=$1; out=$2; seeds=$3; prec=$4; limit=$5; true_sv=${6:-}
stem=$(basename "$grid" .toml)  # GRID may be a grid file
uri=${SV_GRID_URI:-sqlite:///$HOME/svstore/mlflow.db}
data=${SV_DATA-data/paper}; device=${SV_DEVICE:-cuda}  # SV_DATA= SV_DEVICE=cpu: a dry run of a small grid on a CPU
mkdir -p "$HOME/svstore" "$out"
log=$out/$stem-run.txt
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >>"$log" 2>&1
t0=$(date +%s.%N)
echo "$(date +%T) sv-bench run --grid $grid --seeds $seeds --precision $prec (limit $limit s)" >>"$log"
snap=${SV_SNAPSHOT_S:-60}; db=${uri#sqlite:///}  # db = uri where the store is not a SQLite file
refresh() {  # OUT's run times and, for a SQLite store, its snapshot
  python -m sv_bench.perf.run_times "$uri" "$out/$stem-run_times.csv"
  [ "$db" = "$uri" ] || python -m sv_bench.perf.store_snapshot "$db" "$out/$stem-store.db.gz"
}
if [ "$snap" -gt 0 ] && [ "$db" != "$uri" ]; then
  ( trap 'exit 0' TERM  # after the snapshot in hand, if any
    while sleep "$snap"; do
      [ ! -f "$db" ] || refresh >/dev/null 2>>"$log"
    done ) 2>/dev/null &
  snapper=$!
fi
python -m sv_bench.cli run --grid "$grid" --seeds "$seeds" --precision "$prec" ${data:+--data "$data"} --executor batched \
  --workers "${SV_WORKERS:-4}" --worker-kind "${SV_WORKER_KIND:-thread}" --max-batch "${SV_MAX_BATCH:-100000}" --device "$device" --kinds "${SV_KINDS:-data,baseline,mt,transfer}" --cpu-workers "${SV_CPU_WORKERS:-0}" --max-attempts 2 --time-limit "$limit" \
  --quiet --tracking-uri "$uri" 2>&1 | tail -n 40 >>"$log"
rc=${PIPESTATUS[0]}
[ -z "${snapper:-}" ] || { kill "$snapper"; pkill -x -P "$snapper" sleep 2>/dev/null; wait "$snapper"; } 2>/dev/null
t1=$(date +%s.%N)
echo "$(date +%T) run exit $rc after $(python -c "print(round($t1 - $t0, 1))") s" >>"$log"
refresh >>"$log" 2>&1
# A run cut off by LIMIT (exit 3) is still reported: its README counts the tasks with no run as missing.
[ "$rc" -eq 0 ] || [ "$rc" -eq 3 ] || exit "$rc"
rep=$HOME/svreports/$stem
rm -rf "$rep"
python -m sv_bench.cli report --grid "$grid" --seeds "$seeds" --precision "$prec" ${data:+--data "$data"} \
  --tracking-uri "$uri" --out "$rep" >>"$log" 2>&1
if [ -n "$true_sv" ]; then
  python -m sv_bench.cli analyze --grid "$grid" --seeds "$seeds" --precision "$prec" ${data:+--data "$data"} \
    --tracking-uri "$uri" --true-sv "$true_sv" --out "$rep/analysis" >>"$log" 2>&1
fi
tar czf "$out/$stem-report.tgz" -C "$HOME/svreports" "$stem"
echo "$(date +%T) done (run exit $rc)" >>"$log"
exit "$rc"
