# Sourced by the GPU scripts (run from the repository root): the import packages sv_bench and sv_kernels live in
# the folders bench/ and kernels/ (pyproject's package-dir), so PYTHONPATH=. alone does not make them importable
# without an install. A folder of symlinks with the installed names (idempotent: a link is only made or re-pointed
# where it differs) goes first on PYTHONPATH; a script that reruns itself finds it already made.
shim=$HOME/.sv-src
mkdir -p "$shim"
for pair in sv:sv sv_bench:bench sv_kernels:kernels; do
  name=${pair%%:*}; src=$PWD/${pair#*:}
  [ "$(readlink "$shim/$name")" = "$src" ] || ln -sfn "$src" "$shim/$name"
done
case ":${PYTHONPATH:-}:" in *":$shim:"*) ;; *) export PYTHONPATH=$shim${PYTHONPATH:+:$PYTHONPATH} ;; esac
