#!/usr/bin/env bash
# One idempotent set-up step for a fresh Debian (bookworm) machine, shared by
# the README's two commands and by .ci/run. It installs, by package name and
# pinned version:
#   1. the Vulkan loader and Mesa's lavapipe (CPU Vulkan driver) from Debian's
#      bookworm-backports suite (Mesa 25 runs compute ~1.5x faster than Mesa 22),
#      and strace (the tests trace that files are synced to disk);
#   2. the MuJoCo 3.17.0 shared library and headers, taken from the
#      `mujoco==3.17.0` wheel on PyPI, into .deps/mujoco (git-ignored), where
#      .cargo/config.toml points mujoco-rs at it and build.rs adds an rpath;
#   3. the MuJoCo task XML files from the `gymnasium==1.2.2` wheel, checked
#      against scripts/gymnasium-assets.sha256, into .deps/gymnasium-assets;
#   4. for evaluation videos: Mesa's EGL and OpenGL (headless rendering) and ffmpeg;
#   5. with --tests: a Python environment in .deps/testenv holding the readers
#      the tests check outputs with (scripts/test-requirements.txt).
#
# Variables:
#   VDFP_MUJOCO_DIR   use an existing MuJoCo 3.17.0 (a folder with lib/libmujoco.so or .dylib
#                     and include/mujoco/) instead of downloading the wheel.
#   VDFP_SKIP_APT=1   do not touch system packages (e.g. macOS, or no root).
set -euo pipefail

WITH_TESTS=0
for arg in "$@"; do
    case "$arg" in
        --tests) WITH_TESTS=1 ;;
        *) printf '[setup] error: unknown option %s (known: --tests)\n' "$arg" >&2; exit 2 ;;
    esac
done

MUJOCO_VERSION=3.17.0
GYMNASIUM_VERSION=1.2.2
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEPS="$ROOT/.deps"
log() { printf '[setup] %s\n' "$*"; }
die() { printf '[setup] error: %s\n' "$*" >&2; exit 1; }

as_root() {
    if [ "$(id -u)" = 0 ]; then "$@"
    elif command -v sudo >/dev/null; then sudo "$@"
    else die "need root (or sudo) to install system packages; rerun as root or set VDFP_SKIP_APT=1"
    fi
}

install_system_packages() {
    [ "${VDFP_SKIP_APT:-0}" = 1 ] && { log "VDFP_SKIP_APT=1: leaving system packages alone"; return; }
    command -v apt-get >/dev/null || { log "no apt-get: install a Vulkan loader and driver yourself"; return; }
    local mesa_major
    mesa_major=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^([0-9]+:)?([0-9]+).*/\2/' || true)
    if [ -n "$mesa_major" ] && [ "$mesa_major" -ge 25 ] && dpkg -s libvulkan1 >/dev/null 2>&1 && python3 -m pip --version >/dev/null 2>&1 && command -v strace >/dev/null \
        && command -v ffmpeg >/dev/null && dpkg -s libegl-mesa0 libgl1-mesa-dri python3-venv >/dev/null 2>&1; then
        log "Mesa $mesa_major lavapipe and the Vulkan loader are installed"
        return
    fi
    local codename
    codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
    local apt_target=()
    if [ "$codename" = bookworm ]; then
        if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
            log "enabling Debian's bookworm-backports suite"
            echo 'deb http://deb.debian.org/debian bookworm-backports main' | as_root tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
        fi
        apt_target=(-t bookworm-backports)
    fi
    log "installing the Vulkan loader and Mesa lavapipe"
    as_root apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${apt_target[@]}" \
        mesa-vulkan-drivers libvulkan1 >/dev/null
    # strace: the tests check that checkpoints and run files are synced to disk.
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq strace >/dev/null
    # Evaluation videos: MuJoCo renders through EGL (Mesa's software driver without a GPU); ffmpeg encodes.
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${apt_target[@]}" \
        libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg python3-venv >/dev/null
    if ! python3 -m pip --version >/dev/null 2>&1; then
        as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-pip ca-certificates >/dev/null
    fi
}

pip_download() {  # pip_download PACKAGE==VERSION: one wheel, no dependencies, into .deps/wheels
    mkdir -p "$DEPS/wheels"
    local py
    py=$(command -v python3) || die "python3 is needed to fetch wheels from PyPI"
    "$py" -m pip download --quiet --no-deps --only-binary=:all: -d "$DEPS/wheels" "$1" \
        || die "could not download $1 from PyPI"
}

install_mujoco() {
    local dest="$DEPS/mujoco"
    if [ -n "${VDFP_MUJOCO_DIR:-}" ]; then
        [ -e "$VDFP_MUJOCO_DIR/lib/libmujoco.so" ] || [ -e "$VDFP_MUJOCO_DIR/lib/libmujoco.dylib" ] \
            || die "VDFP_MUJOCO_DIR=$VDFP_MUJOCO_DIR has no lib/libmujoco.so (or lib/libmujoco.dylib on macOS)"
        rm -rf "$dest"; mkdir -p "$DEPS"; ln -s "$(cd "$VDFP_MUJOCO_DIR" && pwd)" "$dest"
        log "using MuJoCo from $VDFP_MUJOCO_DIR"
        return
    fi
    if [ -f "$dest/lib/libmujoco.so.$MUJOCO_VERSION" ] && [ -f "$dest/include/mujoco/mujoco.h" ] && [ ! -L "$dest" ]; then
        log "MuJoCo $MUJOCO_VERSION is in $dest"
        return
    fi
    log "fetching mujoco==$MUJOCO_VERSION from PyPI"
    pip_download "mujoco==$MUJOCO_VERSION"
    local wheel
    wheel=$(ls "$DEPS"/wheels/mujoco-"$MUJOCO_VERSION"-*.whl | head -n1)
    rm -rf "$dest"; mkdir -p "$dest/lib" "$dest/include"
    python3 - "$wheel" "$dest" "$MUJOCO_VERSION" <<'PY'
import os, sys, zipfile
wheel, dest, version = sys.argv[1:]
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if name == f"mujoco/libmujoco.so.{version}":
            target = os.path.join(dest, "lib", os.path.basename(name))
        elif name.startswith("mujoco/include/") and not name.endswith("/"):
            target = os.path.join(dest, "include", name[len("mujoco/include/"):])
        else:
            continue
        os.makedirs(os.path.dirname(target), exist_ok=True)
        with z.open(name) as src, open(target, "wb") as out:
            out.write(src.read())
PY
    [ -f "$dest/lib/libmujoco.so.$MUJOCO_VERSION" ] || die "the wheel had no libmujoco.so.$MUJOCO_VERSION"
    ln -sf "libmujoco.so.$MUJOCO_VERSION" "$dest/lib/libmujoco.so"
    log "MuJoCo $MUJOCO_VERSION installed in $dest"
}

install_gymnasium_assets() {
    local dest="$DEPS/gymnasium-assets" sums="$ROOT/scripts/gymnasium-assets.sha256"
    if [ -d "$dest" ] && (cd "$dest" && sha256sum --quiet --check "$sums") >/dev/null 2>&1; then
        log "Gymnasium $GYMNASIUM_VERSION task XML files are in $dest"
        return
    fi
    log "fetching gymnasium==$GYMNASIUM_VERSION from PyPI for its MuJoCo assets"
    pip_download "gymnasium==$GYMNASIUM_VERSION"
    rm -rf "$dest"; mkdir -p "$dest"
    python3 - "$DEPS/wheels/gymnasium-$GYMNASIUM_VERSION-py3-none-any.whl" "$dest" <<'PY'
import os, sys, zipfile
wheel, dest = sys.argv[1:]
prefix = "gymnasium/envs/mujoco/assets/"
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if name.startswith(prefix) and name.endswith(".xml"):
            with open(os.path.join(dest, name[len(prefix):]), "wb") as out:
                out.write(z.read(name))
PY
    (cd "$dest" && sha256sum --quiet --check "$sums") || die "Gymnasium assets do not match scripts/gymnasium-assets.sha256"
    log "Gymnasium assets installed and verified in $dest"
}

install_test_python() {
    local env="$DEPS/testenv" reqs="$ROOT/scripts/test-requirements.txt"
    if [ -x "$env/bin/python" ] && cmp -s "$reqs" "$env/requirements.txt"; then
        log "the test environment in $env is up to date"
        return
    fi
    log "making the test environment in $env (scripts/test-requirements.txt)"
    rm -rf "$env"
    python3 -m venv "$env" || die "python3 -m venv failed (Debian: apt-get install python3-venv)"
    "$env/bin/pip" install --quiet -r "$reqs" || die "could not install scripts/test-requirements.txt"
    cp "$reqs" "$env/requirements.txt"
}

# What only the tests use: spirv-val (the SPIR-V of every shader variant),
# Khronos' validation layer (a lavapipe run under synchronization
# validation), and patchelf and xz for the GPU machine's pack.
install_test_system_packages() {
    [ "${VDFP_SKIP_APT:-0}" = 1 ] && return
    command -v apt-get >/dev/null || { log "no apt-get: install spirv-tools and the Vulkan validation layer yourself"; return; }
    if command -v spirv-val >/dev/null && command -v patchelf >/dev/null && command -v xz >/dev/null \
        && dpkg -s vulkan-validationlayers >/dev/null 2>&1; then
        return
    fi
    log "installing spirv-tools, the Vulkan validation layer, patchelf and xz"
    as_root apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq spirv-tools vulkan-validationlayers patchelf xz-utils >/dev/null
}

check_rust() {
    command -v cargo >/dev/null || die "cargo not found: install Rust 1.95+ from https://rustup.rs"
}

install_system_packages
install_mujoco
install_gymnasium_assets
[ "$WITH_TESTS" = 1 ] && install_test_system_packages
[ "$WITH_TESTS" = 1 ] && install_test_python
check_rust
log "done"
