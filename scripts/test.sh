#!/usr/bin/env bash
# Sets everything up (idempotent) and runs the whole test suite.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh --tests
cargo test --release "$@"
# The Slurm path of `vdfp-gpu sweep` against a real single-node cluster (root; CI sets it).
if [ "${VDFP_SLURM_CHECK:-0}" = 1 ]; then
    bash scripts/slurm_check.sh
fi
# The GPU machine's pack and check, on lavapipe (CI sets it).
if [ "${VDFP_GPU_PACK_CHECK:-0}" = 1 ]; then
    bash scripts/gpu_pack_check.sh
fi
