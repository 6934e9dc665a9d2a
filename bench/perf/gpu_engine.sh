#!/usr/bin/env bash
# One GPU call for the engine's measurements, packed into OUT as it goes (each step writes its JSON and log when it ends):
#   bash bench/perf/gpu_engine.sh OUT ROBOTS [BUDGET_S]
# (1) [tests]: the engine on CUDA against the CPU and against data/paper's stored CUDA labels, 100 eval pairs per arm
#     (`python -m sv_bench.perf.cuda_vs_cpu --live`) -> OUT/cuda_vs_cpu_live.json;
# (2) [engine-accuracy]: the engine's SV/s on CUDA, Table I pairs per CAD arm at h = 0.02 (200 count, 100 fraction)
#     (`python -m sv_bench.perf.engine_throughput`) -> OUT/engine_cuda_count.json, OUT/engine_cuda_fraction.json;
# (3) the closed-form shapes, the built-in arm's SV/s and the Warp peer (`warp.geometry.swept_volume_field`) on CUDA
#     -> OUT/sv_estimators_cuda.json, then the same on this machine's CPU, so that the peer's CPU and GPU figures
#     come from the same run -> OUT/sv_estimators_cpu.json;
# (4) in what is left of BUDGET_S (default 570), the CAD curve on CUDA against the committed h = 0.005 references
#     -> OUT/sv_estimators_cuda_cad.json.
# ROBOTS: the CAD robots folder, or a .tar.xz of it (unpacked into $HOME/robots). Needs warp-lang (CUDA), trimesh,
# yourdfpy and pycollada importable (staged wheels) besides torch, numpy, pandas, pyarrow and scipy.
# A dry run on a machine without CUDA: SV_DEVICE=cpu SV_PAIRS=4 SV_HS=0.04 (no live CUDA side; fewer pairs, one h).
set -u
out=$1; robots=$2; budget=${3:-570}
dev=${SV_DEVICE:-cuda}; n=${SV_PAIRS:-100}; hs=${SV_HS:-0.04,0.02,0.01}
live=--live; [ "$dev" = cpu ] && live=""
source "$(dirname "$0")/shim.sh"
export PYTHONUNBUFFERED=1
mkdir -p "$out"
log=$out/log.txt
if [[ $robots == *.tar.xz ]]; then
  mkdir -p "$HOME/robots" && tar -C "$HOME/robots" -xJf "$robots" && robots=$(dirname "$(ls -d "$HOME"/robots/*/README.md | head -1)")
fi
export SV_BENCH_ROBOTS_DIR=$robots
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; python -c "import warp; print('warp', warp.__version__)"; } >>"$log" 2>&1
step() {  # step NAME LIMIT_S COMMAND...: run with a limit, log its start, end and status; its output in one file
  local name=$1 limit=$2; shift 2  # (at most 8 files come back: log.txt, steps.txt and the six JSONs)
  echo "$name start $SECONDS (limit $limit s)" >>"$log"
  echo "=== $name" >>"$out/steps.txt"
  timeout "$limit" "$@" >>"$out/steps.txt" 2>&1
  echo "$name end $SECONDS rc $?" >>"$log"
}
step cuda_vs_cpu 240 python -m sv_bench.perf.cuda_vs_cpu --robots-dir "$robots" --data data/paper --n "$n" $live \
  --json "$out/cuda_vs_cpu_live.json"
for est in count fraction; do  # fraction: 100 pairs (its link grids take 10-30 s an arm to build on an H200)
  pairs=$n; [ "$est" = count ] && pairs=$((2 * n))
  step "engine_cuda_$est" 120 python -m sv_bench.perf.engine_throughput --robots-dir "$robots" --n "$pairs" \
    --devices "$dev" --estimator "$est" --json "$out/engine_cuda_$est.json"
done
# The shapes and the peer on CUDA, then on this machine's CPU (the peer's two devices in one run), each on its own:
# the CAD curve comes last, with what is left of BUDGET_S (at h = 0.01 it took over 230 s on an H200: the fraction's
# link grids are h/4 = 2.5 mm), so that a cut-off curve takes nothing else with it.
step sv_estimators_cuda 150 env -u SV_BENCH_ROBOTS_DIR python -m sv_bench.perf.sv_estimators --device "$dev" --hs "$hs" \
  --pairs 5 --json "$out/sv_estimators_cuda.json"
step sv_estimators_cpu 150 env -u SV_BENCH_ROBOTS_DIR python -m sv_bench.perf.sv_estimators --device cpu \
  --hs 0.04,0.02 --json "$out/sv_estimators_cpu.json"
left=$((budget - SECONDS))
if [ "$left" -gt 30 ]; then
  step sv_estimators_cuda_cad "$left" python -m sv_bench.perf.sv_estimators --device "$dev" --hs "$hs" --pairs 5 \
    --skip-shapes --cad-reference-h 0.005 --cad-reference-cache reports/perf/sv_estimators_cad_reference.json \
    --json "$out/sv_estimators_cuda_cad.json"
fi
echo "end $SECONDS" >>"$log"
cat "$log"
