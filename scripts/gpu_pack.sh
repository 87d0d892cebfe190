#!/usr/bin/env bash
# Packs what `scripts/gpu_check.sh` needs on a GPU machine that has no Rust
# toolchain and no network into `.gpu/pack.tar.gz` (`.gpu/` is ignored by
# git): the release binary and the GPU-capable test binaries, stripped, with
# their library path relative to themselves ($ORIGIN/../mujoco, not this
# build folder); MuJoCo's library and the task files from `.deps/`; and the
# Vulkan loader packages. Run it after `scripts/setup.sh`, copy the checkout
# with `.gpu/` to the GPU machine, and run `bash scripts/gpu_check.sh` there.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
command -v patchelf >/dev/null || apt-get install -y -qq patchelf >/dev/null
rm -rf .gpu
stage=.gpu/stage
mkdir -p $stage/bin $stage/debs $stage/mujoco

# Test binaries that run on a hardware adapter: hardware_gpu always, the
# kernel suites with VDFP_TEST_DEVICE=gpu.
tests=(hardware_gpu kernels_dense kernels_conv kernels_lstm kernels_misc kernels_policy)
args=(--bin vdfp-gpu)
for t in "${tests[@]}"; do args+=(--test "$t"); done
cargo build --release "${args[@]}"
cp target/release/vdfp-gpu $stage/bin/
for t in "${tests[@]}"; do
    # cargo prints each test executable it built as JSON; take this test's.
    exe=$(cargo test --release --no-run --test "$t" --message-format=json 2>/dev/null \
        | python3 -c 'import json,sys; print([m["executable"] for m in map(json.loads, sys.stdin) if m.get("reason") == "compiler-artifact" and m.get("executable")][-1])')
    cp "$exe" "$stage/bin/$t"
done
strip $stage/bin/*
# The binaries find MuJoCo beside them wherever the pack is unpacked.
for b in $stage/bin/*; do patchelf --set-rpath '$ORIGIN/../mujoco' "$b"; done
cp -L .deps/mujoco/lib/libmujoco.so.3.17.0 $stage/mujoco/  # the name the binaries ask for
cp -r .deps/gymnasium-assets $stage/assets

# The Vulkan loader (amd64 packages): a bare GPU machine may lack it.
lists=/tmp/vdfp-gpu-apt-lists
mkdir -p "$lists/partial"
apt_opts=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 "-oDir::State::Lists=$lists")
apt-get "${apt_opts[@]}" update -qq
(cd $stage/debs && apt-get "${apt_opts[@]}" download libvulkan1 >/dev/null)
tar -C $stage -czf .gpu/pack.tar.gz .
rm -rf $stage
size=$(stat -c %s .gpu/pack.tar.gz)
echo "packed .gpu/pack.tar.gz: $((size / 1024 / 1024)) MiB (carry .gpu; the working tree and it must stay under 64 MiB)"
[ "$size" -lt $((48 * 1024 * 1024)) ] || { echo "the pack is over 48 MiB: too close to the 64 MiB a GPU machine takes"; exit 1; }
