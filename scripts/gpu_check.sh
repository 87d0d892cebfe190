#!/usr/bin/env bash
# The GPU machine's check, in stages that are each one short call, from what
# `scripts/gpu_pack.sh` packed into `.gpu/pack.tar.xz` (no Rust or network
# needed there):
#
#   bash scripts/gpu_check.sh 1   # under 120 s: the system's facts, the
#                                 # adapter, the hardware-GPU tests, one 20 s
#                                 # training-loop benchmark
#   bash scripts/gpu_check.sh 2   # the kernel tests on the GPU, the knobs
#                                 # (fusion, level passes, record ahead, conv
#                                 # kernel) and 4 and 16 seeds in one set of dispatches
#   bash scripts/gpu_check.sh 3   # throughput long enough for evaluations and
#                                 # episode ends, Walker2d, the kernel microbenchmarks
#
# Every stage checks the adapter first; where there is no hardware adapter it
# prints the Vulkan loader's full diagnostics and exits 3. Each step has its
# own time limit inside the stage's budget. Under $OUT (./gpu-check without
# it): gpu_check-STAGE.log (everything printed), loader.log, steps.jsonl (one
# line per step: stage, name, exit code, seconds) and bench.jsonl (each
# `bench train --json` line as it is measured, with its step's name).
#
# VDFP_GPU_CHECK_DEVICE=cpu-adapter runs the stages on wgpu's CPU adapter
# (lavapipe) instead of a hardware GPU: how the script itself is tested
# without one.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
stage=${1:-1}
case "$stage" in
    1) budget=110 ;;
    2) budget=240 ;;
    3) budget=240 ;;
    *) echo "usage: scripts/gpu_check.sh [1|2|3]"; exit 2 ;;
esac
device=${VDFP_GPU_CHECK_DEVICE:-gpu}
out=${OUT:-./gpu-check}
mkdir -p "$out"
exec > >(tee "$out/gpu_check-$stage.log") 2>&1
echo "== gpu_check stage $stage on --device $device (budget ${budget} s)"

if [ ! -x .gpu/bin/vdfp-gpu ]; then
    [ -f .gpu/pack.tar.xz ] || { echo "no .gpu/pack.tar.xz: run scripts/gpu_pack.sh first and carry .gpu"; exit 2; }
    tar -C .gpu -xJf .gpu/pack.tar.xz
fi
echo "built as: $(cat .gpu/BUILD 2>/dev/null)"

# The fallback libraries the machine lacks, and only those, linked where the loader looks first.
mkdir -p .gpu/lib
rm -f .gpu/lib/*
for f in .gpu/fallback-lib/*; do
    name=$(basename "$f")
    if ! ldconfig -p | grep -q "[[:space:]]$name "; then
        ln -s "../fallback-lib/$name" ".gpu/lib/$name"
        echo "the machine lacks $name: using the pack's"
    fi
done
export LD_LIBRARY_PATH="$PWD/.gpu/lib:$PWD/.gpu/mujoco${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export VDFP_ASSETS_DIR="$PWD/.gpu/assets"

# Vulkan drivers: the loader's own search paths, XDG's, and the NVIDIA container toolkit's.
icd_dirs=(/etc/vulkan/icd.d /usr/local/etc/vulkan/icd.d /usr/share/vulkan/icd.d /usr/local/share/vulkan/icd.d
    /usr/local/nvidia/share/vulkan/icd.d /etc/glvnd/egl_vendor.d /usr/share/glvnd/egl_vendor.d)
IFS=: read -r -a xdg <<< "${XDG_DATA_DIRS:-}"
for d in "${xdg[@]}"; do [ -n "$d" ] && icd_dirs+=("$d/vulkan/icd.d"); done
echo "== Vulkan driver manifests"
for d in "${icd_dirs[@]}"; do [ -d "$d" ] && { echo "$d:"; ls -l "$d" | tail -n +2; }; done
nvidia_icd=$(for d in "${icd_dirs[@]}"; do ls "$d"/nvidia*.json 2>/dev/null; done | head -1)
if [ -z "$nvidia_icd" ] && ldconfig -p | grep -q libGLX_nvidia.so.0; then
    # The driver's libraries are there but not its manifest (a container that mounted only the former).
    nvidia_icd=$PWD/.gpu/nvidia_icd.json
    printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "libGLX_nvidia.so.0", "api_version": "1.3"}}\n' \
        > "$nvidia_icd"
    echo "no NVIDIA manifest but libGLX_nvidia.so.0 is installed: wrote $nvidia_icd"
fi
if [ -n "$nvidia_icd" ] && [ "$device" = gpu ]; then
    echo "using $nvidia_icd: $(tr -d '\n' < "$nvidia_icd")"
    # VK_DRIVER_FILES for loaders from 1.3.207 on, VK_ICD_FILENAMES for older ones.
    export VK_DRIVER_FILES="$nvidia_icd" VK_ICD_FILENAMES="$nvidia_icd"
    driver_lib=$(grep -o '"library_path"[^,}]*' "$nvidia_icd" | sed 's/.*: *"\(.*\)"/\1/')
    driver_path=$(ldconfig -p | awk -v l="$driver_lib" '$1 == l {print $NF; exit}')
    [ -f "$driver_lib" ] && driver_path=$driver_lib
    if [ -n "$driver_path" ]; then
        echo "== what the driver $driver_path links"
        ldd "$driver_path"
    else
        echo "the manifest's library $driver_lib is not installed"
    fi
fi

bin=.gpu/bin/vdfp-gpu
failed=0
# Prints the loader's diagnostics in full (also in loader.log).
loader_diagnostics() {
    echo "== the Vulkan loader's diagnostics ($out/loader.log)"
    VK_LOADER_DEBUG=error,warn,info,driver timeout 60 "$bin" info > "$out/loader.log" 2>&1
    cat "$out/loader.log"
}
# step NAME LIMIT CMD...: CMD under `timeout LIMIT` if that fits in what is
# left of the budget, recorded in steps.jsonl.
step() {
    local name=$1 limit=$2
    shift 2
    local left=$((budget - SECONDS))
    if [ "$left" -lt "$limit" ]; then
        echo "== SKIPPED $name (needs ${limit} s, ${left} s left): $*"
        printf '{"stage": %s, "name": "%s", "skipped": true}\n' "$stage" "$name" >> "$out/steps.jsonl"
        return
    fi
    echo "== [${SECONDS} s] $name: $*"
    local began=$SECONDS rc=0
    timeout "$limit" "$@" || rc=$?
    printf '{"stage": %s, "name": "%s", "rc": %s, "seconds": %s}\n' "$stage" "$name" "$rc" $((SECONDS - began)) \
        >> "$out/steps.jsonl"
    if [ "$rc" != 0 ]; then
        echo "== FAILED $name (rc=$rc)"
        failed=1
        if [ "$rc" = 124 ]; then echo "(its time limit of ${limit} s)"; fi
    fi
}
# bench NAME LIMIT ARGS...: `bench train --json` on the device, each line
# into bench.jsonl as it is measured.
bench() {
    local name=$1 limit=$2
    shift 2
    step "$name" "$limit" bash -c 'set -o pipefail; "$0" bench train --device "$1" --json --seconds 1 "${@:5}" \
        | sed -u "s/^{/{\"check\": \"$2\", \"stage\": $3, /" | tee -a "$4/bench.jsonl"' \
        "$bin" "$device" "$name" "$stage" "$out" "$@"
}

step system 20 bash -c 'nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv 2>&1 || true; ldd --version | head -1; uname -a'
step info 60 "$bin" info
want=$([ "$device" = gpu ] && echo 'hardware adapter' || echo "--device $device adapter")
if ! "$bin" info 2>/dev/null | grep -q -- "--device $device *-> adapter"; then
    echo "== no $want"
    loader_diagnostics
    echo "== stopping: no $want (the loader's diagnostics above say why)"
    exit 3
fi

case "$stage" in
    1)
        step hardware_gpu_tests 40 .gpu/bin/hardware_gpu --nocapture
        bench loop 45 --loop-seconds 20
        ;;
    2)
        test_device=$([ "$device" = gpu ] && echo gpu || echo cpu-adapter)
        for t in kernels_dense kernels_conv kernels_lstm kernels_misc kernels_policy; do
            VDFP_TEST_DEVICE=$test_device step "$t" 40 ".gpu/bin/$t" --test-threads 4
        done
        # What each knob buys on this GPU, against stage 1's loop.
        bench fusion_off 25 --loop-seconds 10 --fusion off
        bench record_ahead_off 25 --loop-seconds 10 --record-ahead off
        bench level_passes_off 25 --loop-seconds 10 --level-passes off
        bench conv_per_window 25 --loop-seconds 10 --conv-forward per-window
        # Seeds in one set of dispatches: the aggregate env steps/s.
        bench seeds_4 35 --loop-seconds 15 --seeds 4
        bench seeds_16 45 --loop-seconds 15 --seeds 16
        ;;
    3)
        # 100 s of the loop: evaluations (every 5000 steps) and episode ends
        # (every 1000) in proportion, as in a 1M-step run.
        bench throughput 130 --loop-seconds 100
        bench walker2d 40 --loop-seconds 20 --config configs/walker2d.toml
        step kernels 90 "$bin" bench kernels --device "$device" --budget-ms 100
        ;;
esac
[ "$failed" = 0 ] || loader_diagnostics
echo "== gpu_check stage $stage done in ${SECONDS} s, failed=$failed"
exit $failed
