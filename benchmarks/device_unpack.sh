# Sourced on the GPU machine in the second call of a pair (docs/benchmarks.md, "Running them"), from the
# repository root:
#   call 1, carry [".device/a", ".device/c"]:   mkdir -p /tmp/wp /tmp/wc && cp .device/a/* /tmp/wp/ && cp .device/c/* /tmp/wc/
#   call 2, carry [".device/b", ".device/c2", ".device/deps", ...]:   source benchmarks/device_unpack.sh || exit 3; ...
# It unpacks warp-lang, its CPU compiler and the wheels into $SITE (/tmp/site), links kernels/ and
# assets/ into the package as the install would, puts $SITE and the tree first on PYTHONPATH and checks
# that warp imports. A later call on the same warm machine finds $SITE complete (its marker is written
# last) and only links and exports. Returns 3 (the call should stop) where a part is missing, as when the
# machine was given back between the calls: then call 1 runs again.
SITE=${SITE:-/tmp/site}
_device_unpack() {
    if [ ! -f "$SITE/.unpacked" ]; then
        local part
        for part in /tmp/wp/warp.part.aa .device/b/warp.part.ab /tmp/wc/clang.part.aa .device/c2/clang.part.ab; do
            [ -s "$part" ] || { echo "device_unpack: $part missing: run call 1 again (then this one)" >&2; return 3; }
        done
        compgen -G ".device/deps/*.whl" > /dev/null \
            || { echo "device_unpack: no wheels in .device/deps: carry it (benchmarks/device_pack.sh)" >&2; return 3; }
        # A subshell, so that pipefail (a truncated part fails xz, not only tar) stays out of the caller's shell.
        ( set -o pipefail
          rm -rf "$SITE" && mkdir -p "$SITE" \
          && cat /tmp/wp/warp.part.aa .device/b/warp.part.ab | xz -d | tar -x -C "$SITE" \
          && cat /tmp/wc/clang.part.aa .device/c2/clang.part.ab | xz -d > "$SITE/warp/bin/warp-clang.so" \
          && python3 -m pip install -q --no-index --no-deps --target "$SITE" .device/deps/*.whl \
          && touch "$SITE/.unpacked" ) || { echo "device_unpack: unpacking into $SITE failed" >&2; return 3; }
    fi
    ln -sfn ../kernels warpgs/kernels && ln -sfn ../assets warpgs/assets || return 3
    export PYTHONPATH="$SITE:$PWD${PYTHONPATH:+:$PYTHONPATH}"
    local version
    version=$(python3 -c 'import warp; print(warp.__version__)' 2>/dev/null) \
        || { echo "device_unpack: warp does not import from $SITE" >&2; return 3; }
    echo "device_unpack: warp $version in $SITE after $SECONDS s"
}
_device_unpack
