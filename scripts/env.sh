# Shared set-up for scripts/demo.sh and .ci/run (source it).

# Installs Mesa's Vulkan drivers (lavapipe) when no Vulkan driver is present.
ensure_lavapipe() {
    if ! ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1 || ! ldconfig -p | grep -q libvulkan.so.1; then
        echo "installing Mesa's Vulkan drivers (lavapipe)..."
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
    fi
}

# Installs pycolmap (COLMAP's Python bindings, CPU build) for the test that fuses our
# dense workspace with COLMAP's own fusion; without it that test prints `skipped`.
ensure_pycolmap() {
    if ! python3 -c "import pycolmap" 2>/dev/null; then
        echo "installing pycolmap (for COLMAP's stereo_fusion in tests/colmap.rs)..."
        python3 -m pip install --quiet pycolmap 2>&1 | tail -1 || true
        python3 -c "import pycolmap" 2>/dev/null || echo "skipped: pycolmap could not be installed; the COLMAP fusion test will say so"
    fi
}

# lavapipe warns without a runtime directory.
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
    export XDG_RUNTIME_DIR="/tmp/xdg-runtime-$(id -u)"
    mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
fi
