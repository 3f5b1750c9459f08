# Sourced on the GPU machine in the second call of a pair (docs/benchmarks.md, "Running them"):
#   call 1, carry [".device/a", ".device/c"]:   mkdir -p /tmp/wp /tmp/wc && cp .device/a/* /tmp/wp/ && cp .device/c/* /tmp/wc/
#   call 2, carry [".device/b", ".device/c2", ".device/deps", ...]:   source benchmarks/device_unpack.sh && ...
# It unpacks warp-lang, its CPU compiler and the wheels into $SITE (/tmp/site), links kernels/ and
# assets/ into the package as the install would, and exports PYTHONPATH. A later call on the same warm
# machine finds $SITE unpacked and only links and exports. Returns non-zero (the call should stop) if a
# part is missing: the machine was given back between the calls, so call 1 runs again.
SITE=${SITE:-/tmp/site}
_device_unpack() {
    if [ ! -f "$SITE/warp/__init__.py" ] || [ ! -f "$SITE/warp/bin/warp-clang.so" ]; then
        local part
        for part in /tmp/wp/warp.part.aa .device/b/warp.part.ab /tmp/wc/clang.part.aa .device/c2/clang.part.ab; do
            [ -s "$part" ] || { echo "device_unpack: $part missing: run call 1 again (then this one)" >&2; return 3; }
        done
        mkdir -p "$SITE" && cat /tmp/wp/warp.part.aa .device/b/warp.part.ab | xz -d | tar -x -C "$SITE" \
            && cat /tmp/wc/clang.part.aa .device/c2/clang.part.ab | xz -d > "$SITE/warp/bin/warp-clang.so.tmp" \
            && mv "$SITE/warp/bin/warp-clang.so.tmp" "$SITE/warp/bin/warp-clang.so" || return 3
        if compgen -G ".device/deps/*.whl" > /dev/null; then
            python3 -m pip install -q --no-index --no-deps --target "$SITE" .device/deps/*.whl || return 3
        fi
    fi
    ln -sfn ../kernels warpgs/kernels && ln -sfn ../assets warpgs/assets || return 3
    export PYTHONPATH="$SITE:$PWD"
    echo "device_unpack: warp $(python3 -c 'import warp; print(warp.__version__)' 2>/dev/null) in $SITE after $SECONDS s"
}
_device_unpack
