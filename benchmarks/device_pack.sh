#!/usr/bin/env bash
# Packs what a bare GPU machine needs into the ignored .device/ (docs/benchmarks.md, "Running them"):
# warp-lang in two parts (a/, b/: ../shared/device/pack-warp.sh), Warp's CPU compiler in two parts
# (c/ rides with a/, c2/ with b/: scene reading and the data build run Warp kernels on the CPU there),
# and the wheels the image lacks (deps/). Run once per CPU machine, from the project root:
#   bash benchmarks/device_pack.sh      # ~4 minutes; then the calls of benchmarks/device_unpack.sh
set -euo pipefail
pack_warp=${PACK_WARP:-../shared/device/pack-warp.sh}
[ -f "$pack_warp" ] || { echo "device_pack: $pack_warp not found (set PACK_WARP)" >&2; exit 2; }
bash "$pack_warp"
version=$(cat .device/version)
clang=$(python3 -c "import os, warp; assert warp.__version__ == '$version', warp.__version__; \
print(os.path.join(os.path.dirname(warp.__file__), 'bin', 'warp-clang.so'))") \
    || { echo "device_pack: this machine's warp-lang must be $version, as packed" >&2; exit 2; }
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
rm -rf .device/c .device/c2 && mkdir -p .device/c .device/c2
xz -T2 -9 -c "$clang" > "$tmp/warp-clang.so.xz"
# 12 MB beside a/'s 41.9 MB and the tree keeps the first call under the 64 MiB it may carry.
(cd "$tmp" && split -b 12000000 warp-clang.so.xz clang.part.)
[ -e "$tmp/clang.part.ab" ] && [ ! -e "$tmp/clang.part.ac" ] \
    || { echo "device_pack: warp-clang.so.xz is not two parts of 12 MB (device_unpack.sh joins two)" >&2; exit 1; }
mv "$tmp/clang.part.aa" .device/c/ && mv "$tmp/clang.part.ab" .device/c2/
rm -rf .device/deps
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 -d .device/deps \
    newton==1.8.0 trimesh pytorch-msssim tqdm
du -sh .device/a .device/b .device/c .device/c2 .device/deps
