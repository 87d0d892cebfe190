#!/usr/bin/env bash
# Runs on a GPU machine (no Rust or network needed), from what `scripts/gpu_pack.sh` packed into
# `.gpu/`: the hardware-GPU tests, the kernel tests on the GPU, the kernel
# microbenchmarks and the training-loop benchmark (HalfCheetah L = 64 and
# Walker2d L = 256) on every executor. Everything it prints also goes to
# $OUT/gpu_check.log (or ./gpu_check.log without $OUT). About 6 minutes.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
[ -x .gpu/bin/vdfp-gpu ] || { echo "no .gpu/bin/vdfp-gpu: run scripts/gpu_pack.sh here first and carry .gpu"; exit 2; }
log="${OUT:-.}/gpu_check.log"
exec > >(tee "$log") 2>&1

if ! ldconfig -p | grep -q libvulkan.so.1; then
    for f in .gpu/debs/*.deb; do dpkg -x "$f" /; done
    ldconfig
fi
nvidia_icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
[ -e "$nvidia_icd" ] && export VK_DRIVER_FILES="$nvidia_icd"
export LD_LIBRARY_PATH="$PWD/.gpu/mujoco${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export VDFP_ASSETS_DIR="$PWD/.gpu/assets"
bin=.gpu/bin/vdfp-gpu
failed=0
step() {
    echo "== $*"
    "$@" || { echo "== FAILED (rc=$?): $*"; failed=1; }
}

step nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
step "$bin" info
step .gpu/bin/hardware_gpu --nocapture
for t in kernels_dense kernels_conv kernels_lstm kernels_misc kernels_policy; do
    VDFP_TEST_DEVICE=gpu step ".gpu/bin/$t" --test-threads 4
done
step timeout 150 "$bin" bench kernels --device gpu --budget-ms 200
step timeout 120 "$bin" bench train --device all --seconds 2
step timeout 120 "$bin" bench train --device gpu --seconds 2 --set 'vdfp.overlap_actor_update=true'
step timeout 150 "$bin" bench train --device all --seconds 2 --config configs/walker2d.toml
echo "== gpu_check done, failed=$failed"
exit $failed
