#!/usr/bin/env bash
# One GPU call for the engine's measurements, packed into OUT as it goes (each step writes its JSON and log when it ends):
#   bash bench/perf/gpu_engine.sh OUT ROBOTS [BUDGET_S]
# (1) [engine-accuracy]: the engine's SV/s on CUDA, the same Table I pairs per CAD arm at h = 0.02 for count and
#     fraction (link grids h/4, its default), and the fraction at h = 0.03, the coarser grid whose mean error against
#     the h = 0.005 references is under 0.5 % (0.47 %, reports/performance.md), to set against the count at h = 0.02
#     (`python -m sv_bench.perf.engine_throughput`) -> engine_cuda_count.json, engine_cuda_fraction.json,
#     engine_cuda_fraction_h03.json, each row with its time per Warp kernel (kernel_ms). SV_AB_TREE=DIR (another
#     tree's sv/ and kernels/, e.g. `git archive REV sv kernels | tar -x -C .ab-tree`, carried) also times the
#     fraction at h = 0.02 with that library and kernels (this checkout's script) on the same pairs and link grids
#     -> engine_cuda_fraction_ab.json, and both side by side (`python -m sv_bench.perf.engine_compare`: per arm the
#     ratio and whether the mean SV is the same) -> engine_cuda_fraction_ab_compare.json: a kernel change's A/B in one lease.
#     Then the fraction at h = 0.02 in chunks of 256 and 32 MiB of grids and with h/2 link grids (below).
# (2) unless SV_SHAPES=0, the closed-form shapes, the built-in arm's SV/s and the Warp peer (`warp.geometry.swept_volume_field`) on CUDA
#     -> sv_estimators_cuda.json, then the same on this machine's CPU, so that the peer's CPU and GPU figures
#     come from the same run -> sv_estimators_cpu.json;
# (3) in what is left of BUDGET_S (default 570), the CAD curve on CUDA (both link divisions of the fraction) against
#     the committed h = 0.005 references -> sv_estimators_cuda_cad.json.
# SV_LIVE=1 first runs [tests]' check of the engine on CUDA against the CPU and data/paper's stored CUDA labels
# (`python -m sv_bench.perf.cuda_vs_cpu --live`, 100 eval pairs per arm; done on an H200 on 2026-12-22) -> cuda_vs_cpu_live.json.
# The JSONs go into OUT/engine.tgz, remade after each step (at most 8 files come back: it, log.txt and steps.txt).
# ROBOTS: the CAD robots folder, or a .tar.xz of it (unpacked into $HOME/robots). Needs warp-lang (CUDA), trimesh,
# yourdfpy and pycollada importable (staged wheels) besides torch, numpy, pandas, pyarrow and scipy.
# A dry run on a machine without CUDA: SV_DEVICE=cpu SV_PAIRS=2 SV_HS=0.04 SV_SHAPE_HS=0.04 (fewer pairs, one h).
set -u
out=$1; robots=$2; budget=${3:-570}
dev=${SV_DEVICE:-cuda}; n=${SV_PAIRS:-200}; hs=${SV_HS:-0.04,0.03,0.02}; shape_hs=${SV_SHAPE_HS:-0.04,0.02,0.01}
live=--live; [ "$dev" = cpu ] && live=""
source "$(dirname "$0")/shim.sh"
export PYTHONUNBUFFERED=1
mkdir -p "$out"
log=$out/log.txt
res=$(mktemp -d)  # the JSONs, packed into $out/engine.tgz after each step
solids=$(mktemp -d)  # link grids shared by the fraction runs (built once; the A/B tree reads the same ones)
if [[ $robots == *.tar.xz ]]; then
  mkdir -p "$HOME/robots" && tar -C "$HOME/robots" -xJf "$robots" && robots=$(dirname "$(ls -d "$HOME"/robots/*/README.md | head -1)")
fi
robots=$(cd "$robots" && pwd)  # absolute: the A/B runs from its own folder
export SV_BENCH_ROBOTS_DIR=$robots
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; python -c "import warp; print('warp', warp.__version__)"; } >>"$log" 2>&1
step() {  # step NAME LIMIT_S COMMAND...: run with a limit, log its start, end and status; its output in one file
  local name=$1 limit=$2; shift 2
  echo "$name start $SECONDS (limit $limit s)" >>"$log"
  echo "=== $name" >>"$out/steps.txt"
  timeout "$limit" "$@" >>"$out/steps.txt" 2>&1
  echo "$name end $SECONDS rc $?" >>"$log"
  tar -czf "$out/.engine.tgz" -C "$res" . && mv "$out/.engine.tgz" "$out/engine.tgz"  # never half an archive
}
ab_shim() {  # a shim folder of its own: the A/B tree's sv and sv_kernels, this checkout's sv_bench; prints the tree
  local shim=$HOME/.sv-src-ab tree
  tree=$(cd "$SV_AB_TREE" && pwd)
  mkdir -p "$shim"
  ln -sfn "$tree/sv" "$shim/sv" && ln -sfn "$tree/kernels" "$shim/sv_kernels" && ln -sfn "$PWD/bench" "$shim/sv_bench"
  echo "$tree"
}
if [ "${SV_LIVE:-0}" = 1 ]; then
  step cuda_vs_cpu 240 python -m sv_bench.perf.cuda_vs_cpu --robots-dir "$robots" --data data/paper --n 100 $live \
    --json "$res/cuda_vs_cpu_live.json"
fi
# The same pairs for every variant (a GPU's rate depends on the threads a launch has). The fraction's link grids take
# 10-30 s an arm to build on an H200 at h/4; the rate excludes the build, the JSON has it (build_s).
step engine_cuda_count 150 python -m sv_bench.perf.engine_throughput --robots-dir "$robots" --n "$n" \
  --devices "$dev" --estimator count --kernel-times --json "$res/engine_cuda_count.json"
step engine_cuda_fraction 200 python -m sv_bench.perf.engine_throughput --robots-dir "$robots" --n "$n" \
  --devices "$dev" --estimator fraction --cache-dir "$solids" --kernel-times --json "$res/engine_cuda_fraction.json"
step engine_cuda_fraction_h03 150 python -m sv_bench.perf.engine_throughput --robots-dir "$robots" --n "$n" \
  --devices "$dev" --estimator fraction --h 0.03 --cache-dir "$solids" --kernel-times --json "$res/engine_cuda_fraction_h03.json"
if [ -n "${SV_AB_TREE:-}" ]; then
  # From the tree's folder: `python -m` puts the working folder first on sys.path, where this checkout's sv/ would win.
  tree=$(ab_shim); ab=(env -C "$tree" PYTHONPATH="$HOME/.sv-src-ab:$PYTHONPATH" python)
  "${ab[@]}" -c "import sv.sweep, sv_bench; print('A/B:', sv.sweep.__file__, sv_bench.__file__)" >>"$log" 2>&1
  step engine_cuda_fraction_ab 150 "${ab[@]}" -m sv_bench.perf.engine_throughput --robots-dir "$robots" --n "$n" \
    --devices "$dev" --estimator fraction --cache-dir "$solids" --kernel-times --json "$res/engine_cuda_fraction_ab.json"
  step engine_compare_ab 60 python -m sv_bench.perf.engine_compare "$res/engine_cuda_fraction.json" \
    "$res/engine_cuda_fraction_ab.json" --json "$res/engine_cuda_fraction_ab_compare.json"  # per arm: ratio, same SVs
fi
# Where the fraction's time goes on a GPU, in the same pairs: chunks of fewer pairs (its int32 grids, 7 MB a pair at
# h = 0.02, fill HBM where the count's bits fit the L2: 256 MiB ~ 36 pairs a chunk, 32 MiB ~ 4), and link grids at
# h/2 (the count's; 1.7 % less accurate for the fraction) -> engine_cuda_fraction_chunk256m.json, _chunk32m.json, _div2.json.
for gb in 256 32; do
  step engine_cuda_fraction_chunk${gb}m 120 python -m sv_bench.perf.engine_throughput --robots-dir "$robots" --n "$n" \
    --devices "$dev" --estimator fraction --grid-bytes $((gb << 20)) --cache-dir "$solids" --kernel-times \
    --json "$res/engine_cuda_fraction_chunk${gb}m.json"
done
step engine_cuda_fraction_div2 120 python -m sv_bench.perf.engine_throughput --robots-dir "$robots" --n "$n" \
  --devices "$dev" --estimator fraction --link-division 2 --cache-dir "$solids" --kernel-times \
  --json "$res/engine_cuda_fraction_div2.json"
if [ "${SV_SHAPES:-1}" = 0 ]; then echo "end $SECONDS (SV_SHAPES=0: no shapes, peer or curve)" >>"$log"; cat "$log"; exit 0; fi
# The shapes and the peer on CUDA, then on this machine's CPU (the peer's two devices in one run), each on its own:
# the CAD curve comes last, with what is left of BUDGET_S (h = 0.01 is left out: it took over 230 s on an H200, the
# fraction's link grids being h/4 = 2.5 mm there), so that a cut-off curve takes nothing else with it.
step sv_estimators_cuda 150 env -u SV_BENCH_ROBOTS_DIR python -m sv_bench.perf.sv_estimators --device "$dev" --hs "$shape_hs" \
  --pairs 5 --json "$res/sv_estimators_cuda.json"
step sv_estimators_cpu 150 env -u SV_BENCH_ROBOTS_DIR python -m sv_bench.perf.sv_estimators --device cpu \
  --hs 0.04,0.02 --json "$res/sv_estimators_cpu.json"
left=$((budget - SECONDS))
if [ "$left" -gt 30 ]; then
  step sv_estimators_cuda_cad "$left" python -m sv_bench.perf.sv_estimators --device "$dev" --hs "$hs" --pairs 5 \
    --fraction-divisions 4,3 --skip-shapes --cad-reference-h 0.005 --cad-reference-cache reports/perf/sv_estimators_cad_reference.json \
    --json "$res/sv_estimators_cuda_cad.json"
fi
echo "end $SECONDS" >>"$log"
cat "$log"
