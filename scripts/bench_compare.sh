#!/bin/bash
# Side-by-side training-loop benchmarks of two vdfp-gpu binaries on the
# native CPU twins, one after the other, so that their ratio is measured on
# the same machine at the same time (see BENCHMARKS.md).
#   scripts/bench_compare.sh OLD_BINARY NEW_BINARY
# Build an older commit's binary with, for example:
#   git worktree add /tmp/old <commit> && ln -s "$PWD/.deps" /tmp/old/.deps &&
#   (cd /tmp/old && CARGO_TARGET_DIR=/tmp/oldtarget cargo build --release)
set -euo pipefail
if [ $# -ne 2 ]; then
    echo "usage: $0 OLD_BINARY NEW_BINARY" >&2
    exit 2
fi
old=$1
new=$2
cd "$(dirname "$0")/.."
for cfg in "" "--config configs/walker2d.toml"; do
    for bin in "$old" "$new"; do
        echo "== $bin vdfp $cfg"
        # shellcheck disable=SC2086 # $cfg is two words or none
        "$bin" bench train --device cpu --seconds 3 $cfg 2>&1 | grep -E "native|VDFP"
    done
done
for algo in ddpg td3 sac ppo; do
    for bin in "$old" "$new"; do
        echo "== $bin $algo"
        "$bin" bench train --device cpu --seconds 2 --algo "$algo" 2>&1 | grep -E "native"
    done
done
