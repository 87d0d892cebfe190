#!/usr/bin/env bash
# Runs on a GPU machine (no Rust or network needed), from what
# `scripts/gpu_pack.sh` packed into `.gpu/pack.tar.gz`, within 540 s: the
# system's facts (driver, glibc, the Vulkan loader's view), then, only if a
# hardware adapter is listed, the training loop's benchmark on the GPU
# (`bench train --json`, the real loop, HalfCheetah; then 4 and 16 seeds in
# one set of dispatches; then without fusion,
# without recording ahead and with one command buffer per program), the kernel
# microbenchmarks, the hardware-GPU tests and the kernel tests on the GPU,
# and the Walker2d loop. Each step has a time limit and is skipped when too
# little of the 540 s is left. Everything it prints also goes to
# $OUT/gpu_check.log (or ./gpu_check.log without $OUT).
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
budget=540
log="${OUT:-.}/gpu_check.log"
exec > >(tee "$log") 2>&1
if [ ! -x .gpu/bin/vdfp-gpu ]; then
    [ -f .gpu/pack.tar.gz ] || { echo "no .gpu/pack.tar.gz: run scripts/gpu_pack.sh first and carry .gpu"; exit 2; }
    tar -C .gpu -xzf .gpu/pack.tar.gz
fi

if ! ldconfig -p | grep -q libvulkan.so.1; then
    for f in .gpu/debs/*.deb; do dpkg -x "$f" /; done
    ldconfig
fi
# The loader's own search paths, and the NVIDIA container toolkit's.
icd_dirs=(/usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/share/vulkan/icd.d /usr/local/nvidia/share/vulkan/icd.d /usr/share/glvnd/egl_vendor.d)
echo "== Vulkan ICD files"
for d in "${icd_dirs[@]}"; do [ -d "$d" ] && ls -l "$d"; done
nvidia_icd=$(for d in "${icd_dirs[@]}"; do ls "$d"/nvidia*.json 2>/dev/null; done | head -1)
if [ -n "$nvidia_icd" ]; then
    echo "using $nvidia_icd"
    export VK_DRIVER_FILES="$nvidia_icd"
fi
export LD_LIBRARY_PATH="$PWD/.gpu/mujoco${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export VDFP_ASSETS_DIR="$PWD/.gpu/assets"
bin=.gpu/bin/vdfp-gpu
failed=0
# step LIMIT CMD...: runs CMD under `timeout LIMIT` if that fits in what is left of the budget.
step() {
    local limit=$1
    shift
    local left=$((budget - SECONDS))
    if [ "$left" -lt "$limit" ]; then
        echo "== SKIPPED (needs ${limit} s, ${left} s left): $*"
        return
    fi
    echo "== [${SECONDS} s] $*"
    timeout "$limit" "$@" || { echo "== FAILED (rc=$?): $*"; failed=1; }
}

step 20 nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
step 10 ldd --version
echo "== the Vulkan loader's diagnostics"
VK_LOADER_DEBUG=error,warn,driver timeout 30 "$bin" info 2>&1 | tail -40
step 30 "$bin" info
if ! "$bin" info 2>/dev/null | grep -q -- '--device gpu *-> adapter'; then
    echo "== no hardware adapter: stopping here (see the loader's diagnostics above)"
    exit 3
fi
step 90 "$bin" bench train --device gpu --json --loop-seconds 20 --seconds 1
# Seeds in one set of dispatches: the aggregate env steps/s of 4 and 16 seeds against the one above.
step 90 "$bin" bench train --device gpu --json --loop-seconds 15 --seconds 1 --seeds 4
step 120 "$bin" bench train --device gpu --json --loop-seconds 15 --seconds 1 --seeds 16
# The same loop without fusion, without recording ahead, and with one command
# buffer per program instead of one per dependency level: what each buys on this GPU.
step 45 "$bin" bench train --device gpu --json --loop-seconds 10 --seconds 1 --fusion off
step 45 "$bin" bench train --device gpu --json --loop-seconds 10 --seconds 1 --record-ahead off
step 45 "$bin" bench train --device gpu --json --loop-seconds 10 --seconds 1 --level-passes off
step 90 "$bin" bench train --device gpu --loop-seconds 15 --seconds 1
step 100 "$bin" bench kernels --device gpu --budget-ms 150
step 60 .gpu/bin/hardware_gpu --nocapture
for t in kernels_dense kernels_conv kernels_lstm kernels_misc kernels_policy; do
    VDFP_TEST_DEVICE=gpu step 40 ".gpu/bin/$t" --test-threads 4
done
step 90 "$bin" bench train --device gpu --json --loop-seconds 20 --seconds 1 --config configs/walker2d.toml
echo "== gpu_check done in ${SECONDS} s, failed=$failed"
exit $failed
