#!/usr/bin/env bash
# CI's check of the GPU machine's tools, without a GPU (scripts/test.sh runs
# it with VDFP_GPU_PACK_CHECK=1, after the suite has built everything):
# - scripts/gpu_pack.sh packs the existing build and compiles nothing, the
#   pack holds the fallback libraries, and the pack plus the tracked tree stay
#   under 40 MiB (gpu_pack.sh itself fails past it);
# - scripts/gpu_check.sh stage 1, forced onto lavapipe, passes in under 120 s
#   and writes its JSON;
# - without that, on a machine with no hardware adapter, it exits 3 and
#   prints the Vulkan loader's diagnostics in full.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
fail() { echo "gpu_pack_check: $*" >&2; exit 1; }
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

bash scripts/gpu_pack.sh | tee "$out/pack.log"
grep -q '^packing the existing build' "$out/pack.log" || fail "gpu_pack.sh built instead of packing the existing build"
tar -tJf .gpu/pack.tar.xz > "$out/contents"
for f in bin/vdfp-gpu bin/hardware_gpu mujoco/libmujoco.so.3.17.0 fallback-lib/libvulkan.so.1 \
    fallback-lib/libX11.so.6 fallback-lib/libXext.so.6 fallback-lib/libxcb.so.1; do
    grep -qx "./$f" "$out/contents" || fail "the pack lacks $f"
done

began=$SECONDS
VDFP_GPU_CHECK_DEVICE=cpu-adapter OUT="$out/forced" bash scripts/gpu_check.sh 1 > "$out/forced.log" 2>&1 \
    || { cat "$out/forced.log"; fail "stage 1 on lavapipe failed"; }
took=$((SECONDS - began))
[ "$took" -lt 120 ] || fail "stage 1 on lavapipe took $took s (at most 120)"
grep -q '"name": "loop", "rc": 0' "$out/forced/steps.jsonl" || fail "stage 1 recorded no passing loop step"
grep -q '"check": "loop".*"steps_per_s"' "$out/forced/bench.jsonl" || fail "stage 1 wrote no bench JSON"
echo "gpu_check.sh stage 1 on lavapipe: passed in $took s"

if .gpu/bin/vdfp-gpu info 2>/dev/null | grep -q -- '--device gpu *-> adapter'; then
    echo "this machine has a hardware adapter: the no-adapter exit is not checked here"
    exit 0
fi
rc=0
OUT="$out/plain" bash scripts/gpu_check.sh 1 > "$out/plain.log" 2>&1 || rc=$?
[ "$rc" = 3 ] || { cat "$out/plain.log"; fail "with no hardware adapter gpu_check.sh exited $rc, not 3"; }
# The loader's diagnostics, every line of them, in what it printed.
[ -s "$out/plain/loader.log" ] || fail "no loader diagnostics written"
while IFS= read -r line; do
    grep -qxF -- "$line" "$out/plain.log" || fail "the printed diagnostics lack: $line"
done < "$out/plain/loader.log"
grep -q 'Vulkan Loader' "$out/plain/loader.log" || fail "the diagnostics are not the loader's: $(head -3 "$out/plain/loader.log")"
echo "gpu_check.sh with no hardware adapter: exit 3, $(wc -l < "$out/plain/loader.log") lines of loader diagnostics"
