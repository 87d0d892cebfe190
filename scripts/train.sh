#!/usr/bin/env bash
# Sets everything up (idempotent) and runs the main job: `vdfp-gpu train` on
# its embedded default config. Extra arguments go to `vdfp-gpu train`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cargo run --release -- train "$@"
