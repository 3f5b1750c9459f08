#!/usr/bin/env bash
# Every GPU check in one go: the gpu-marked tests, then each benchmark at the sizes the issues
# name, one log per step in OUTDIR (default: bench-out). Run from the project root on a CUDA
# machine with warp-lang (and gsplat for the rasteriser comparison):
#   bash benchmarks/run_all.sh OUTDIR
set -uo pipefail
out="${1:-bench-out}"
mkdir -p "$out"
export PYTHONUNBUFFERED=1
(nvidia-smi --query-gpu=name,driver_version --format=csv
 python -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)"
 python -c "import gsplat; print('gsplat', gsplat.__version__)" 2>/dev/null || echo "gsplat: not installed") > "$out/gpu.txt" 2>&1
run() { local name=$1; shift; echo "== $name: $*"; "$@" 2>&1 | tee "$out/$name.txt"; }
run gputests python -m pytest -m gpu -q
run points python benchmarks/points.py --device cuda --sizes 100000 1000000 --skip-cdist-above 100000 --profile 100000 1000000
run step python benchmarks/step.py --device cuda --sizes 10000 100000 1000000 --profile 100000 1000000 --knn-pairs 100000 1000000 --stage-sweep
run step_paper python benchmarks/step.py --device cuda --model paper --sizes 100000 1000000 --knn-pairs 1000000 --stage-sweep
run raster python benchmarks/raster.py --device cuda --sizes 100000 1000000 --width 640 --height 480 --repeats 5 --profile 100000
run train python benchmarks/train.py --device cuda --profile
run train_tf32 python benchmarks/train.py --device cuda --matmul-precision high
run loader python benchmarks/loader.py --device cuda --workers 12
