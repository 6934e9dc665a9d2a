#!/usr/bin/env bash
# One GPU call for the compiled step parts (sv.train_batched `compiled`), packed into OUT/perf as it goes:
#   bash bench/perf/gpu_compiled.sh OUT [GRID_LIMIT_S] [PRECISION]
# (1) `python -m sv_bench.perf.step_scaling` at T = 48, 96 with one arm per `compiled` value (optimiser; forward;
# forward,optimiser) beside the uncompiled step: speedup and final-accuracy difference per arm (about 3 minutes
# with the compiles); (2) if an arm is at least 1.05x faster, one seed of the full grid by the new batched path
# (groups in threads) with the fastest arm, cut off after GRID_LIMIT_S (default 300). Its same-card baseline, the
# same command without `--compiled`, is bench/perf/gpu_threads.sh in the next call on the same warm machine.
# Needs torch, pandas, pyarrow, scipy and mlflow importable. Run from the repository root.
set -u
out=$1; grid_limit=${2:-300}; prec=${3:-tf32}
source "$(dirname "$0")/shim.sh"
log=$out/log.txt
mkdir -p "$out/perf" "$HOME/gpuperf"
{ nvidia-smi; python -c "import torch; print(torch.__version__)"; } >>"$log" 2>&1
echo "step_scaling start $SECONDS" >>"$log"
timeout 300 python -m sv_bench.perf.step_scaling --device cuda --tasks 48,96 --precision "$prec" \
  --ab-compile 'optimiser;forward;forward,optimiser' --json "$out/perf/step_compiled_$prec.json" >>"$log" 2>&1
echo "step_scaling end $SECONDS rc $?" >>"$log"
best=$(python - "$out/perf/step_compiled_$prec.json" <<'PY' 2>>"$log"
import json, sys
arms = json.load(open(sys.argv[1])).get("compiled", {})
ok = {a: r["speedup_vs_eager"] for a, r in arms.items() if "speedup_vs_eager" in r}
a = max(ok, key=ok.get, default=None)
print(a if a is not None and ok[a] >= 1.05 else "")
PY
)
echo "fastest arm: ${best:-none at >= 1.05x}" >>"$log"
if [ -n "$best" ]; then
  work=$HOME/sv-grid-compiled-$prec
  timeout "$grid_limit" python -m sv_bench.perf.grid_gpu --device cuda --only new --precision "$prec" --workers 4 \
    --worker-kind thread --compiled "$best" --quiet --out "$out/perf" \
    --json "$out/perf/grid_full_gpu_compiled_$prec.json" --work "$work" >>"$log" 2>&1
  rc=$?
  echo "grid end $SECONDS rc $rc" >>"$log"
  if [ "$rc" -ne 0 ]; then  # cut off or failed: what finished, from the store
    python -m sv_bench.perf.run_times "sqlite:///$work/new/mlflow.db" "$out/perf/cut_compiled_${prec}_run_times.csv" >>"$log" 2>&1
  fi
fi
cp "$out"/perf/* "$HOME/gpuperf/" 2>/dev/null
echo "end $SECONDS" >>"$log"
tail -n 14 "$log"
