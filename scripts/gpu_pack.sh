#!/usr/bin/env bash
# Packs what `scripts/gpu_check.sh` needs on a GPU machine that has no Rust
# toolchain and no network into `.gpu/pack.tar.xz` (`.gpu/` is ignored by
# git): the release binary and the GPU-capable test binaries, stripped, with
# their library path relative to themselves ($ORIGIN/../mujoco, not this
# build folder); MuJoCo's library and the task files from `.deps/`; and, as
# fallbacks that gpu_check.sh uses only where the GPU machine lacks them, the
# Vulkan loader and the X11 libraries NVIDIA's Vulkan driver links against.
#
# It packs the existing build: it compiles only when a binary is missing or
# older than a tracked source file (the commit a binary embeds never forces a
# rebuild), so after the README's `scripts/test.sh` it builds nothing.
# Run it after `scripts/setup.sh`, carry the checkout with `.gpu/` to the GPU
# machine, and run `bash scripts/gpu_check.sh 1` there (then stages 2 and 3).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
command -v patchelf >/dev/null || apt-get install -y -qq patchelf >/dev/null
# The most the pack plus the tracked tree may take: a device call carries 64 MiB in all.
limit_mib=40

# Test binaries that run on a hardware adapter: hardware_gpu always, the
# kernel suites with VDFP_TEST_DEVICE=gpu.
tests=(hardware_gpu kernels_dense kernels_conv kernels_lstm kernels_misc kernels_policy)
# A test's newest executable in target/release/deps (cargo names it TEST-HASH).
test_exe() {
    find target/release/deps -maxdepth 1 -type f -executable -name "$1-*" ! -name '*.d' -printf '%T@ %p\n' 2>/dev/null \
        | sort -n | tail -1 | cut -d' ' -f2-
}
binaries() {
    echo target/release/vdfp-gpu
    for t in "${tests[@]}"; do test_exe "$t"; done
}

# The newest tracked file a build reads, against the oldest binary.
newest_source=$(git ls-files -z -- src shaders tests benches configs build.rs Cargo.toml Cargo.lock .cargo \
    | xargs -0 stat -c '%Y %n' | sort -n | tail -1)
stale=""
for t in vdfp-gpu "${tests[@]}"; do
    b=$([ "$t" = vdfp-gpu ] && echo target/release/vdfp-gpu || test_exe "$t")
    if [ -z "$b" ] || [ ! -x "$b" ]; then
        stale="$t is not built"
        break
    fi
    if [ "$(stat -c %Y "$b")" -lt "${newest_source%% *}" ]; then
        stale="${newest_source#* } is newer than $b"
        break
    fi
done
if [ -n "$stale" ]; then
    echo "building ($stale)"
    args=(--bin vdfp-gpu)
    for t in "${tests[@]}"; do args+=(--test "$t"); done
    cargo build --release "${args[@]}"
else
    echo "packing the existing build: $(target/release/vdfp-gpu --version)"
fi

rm -rf .gpu
stage=.gpu/stage
mkdir -p $stage/bin $stage/fallback-lib $stage/mujoco
cp target/release/vdfp-gpu $stage/bin/
for t in "${tests[@]}"; do cp "$(test_exe "$t")" "$stage/bin/$t"; done
target/release/vdfp-gpu --version > $stage/BUILD
strip $stage/bin/*
# The binaries find MuJoCo beside them wherever the pack is unpacked.
for b in $stage/bin/*; do patchelf --set-rpath '$ORIGIN/../mujoco' "$b"; done
cp -L .deps/mujoco/lib/libmujoco.so.3.17.0 $stage/mujoco/  # the name the binaries ask for
cp -r .deps/gymnasium-assets $stage/assets

# Fallback libraries (amd64, Debian bookworm): the Vulkan loader, and libX11
# and libXext with what they link (NVIDIA's libGLX_nvidia needs them even
# headless). gpu_check.sh links in only those the GPU machine lacks.
fallback=(libvulkan1 libx11-6 libxext6 libxcb1 libxau6 libxdmcp6 libbsd0 libmd0)
lists=/tmp/vdfp-gpu-apt-lists
debs=$(mktemp -d)
trap 'rm -rf "$debs"' EXIT
mkdir -p "$lists/partial"
apt_opts=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 "-oDir::State::Lists=$lists")
apt-get "${apt_opts[@]}" update -qq
(cd "$debs" && apt-get "${apt_opts[@]}" download "${fallback[@]}" >/dev/null 2>&1) \
    || { echo "could not download the fallback libraries (${fallback[*]}) from Debian"; exit 1; }
for f in "$debs"/*.deb; do dpkg -x "$f" "$debs/root"; done
# The sonames only (libX11.so.6, ...), as real files.
find "$debs/root" -name 'lib*.so.[0-9]' -exec cp -L {} $stage/fallback-lib/ \;
for lib in libvulkan.so.1 libX11.so.6 libXext.so.6 libxcb.so.1 libXau.so.6 libXdmcp.so.6 libbsd.so.0 libmd.so.0; do
    [ -f "$stage/fallback-lib/$lib" ] || { echo "the fallback packages lack $lib"; exit 1; }
done

tar -C $stage -cJf .gpu/pack.tar.xz .
rm -rf $stage
pack=$(stat -c %s .gpu/pack.tar.xz)
tree=$(git ls-files -z | xargs -0 stat -c %s | awk '{s += $1} END {print s}')
mib() { awk -v b="$1" 'BEGIN {printf "%.1f", b / 1048576}'; }
echo "packed .gpu/pack.tar.xz: $(mib "$pack") MiB; with the tracked tree ($(mib "$tree") MiB): $(mib $((pack + tree))) MiB (carry .gpu)"
if [ $((pack + tree)) -gt $((limit_mib * 1024 * 1024)) ]; then
    echo "the pack and the tree are over $limit_mib MiB: too close to the 64 MiB a GPU machine takes"
    exit 1
fi
