#!/bin/bash
# Side-by-side training-loop benchmarks of two vdfp-gpu binaries on the
# native CPU twins, interleaved, so that their ratio is measured on the same
# machine at the same time (see BENCHMARKS.md).
#   [ROUNDS=4] [SECONDS_PER=2] scripts/bench_compare.sh OLD_BINARY NEW_BINARY
# Build an older commit's binary with, for example:
#   git worktree add /tmp/old <commit> && ln -s "$PWD/.deps" /tmp/old/.deps &&
#   (cd /tmp/old && CARGO_TARGET_DIR=/tmp/oldtarget cargo build --release)
set -euo pipefail
if [ $# -ne 2 ]; then
    echo "usage: [ROUNDS=4] [SECONDS_PER=2] $0 OLD_BINARY NEW_BINARY" >&2
    exit 2
fi
old=$1
new=$2
rounds=${ROUNDS:-4}
seconds=${SECONDS_PER:-2}
cd "$(dirname "$0")/.."
bench() { # label, binary, extra arguments...
    local label=$1 bin=$2
    shift 2
    "$bin" bench train --device cpu --seconds "$seconds" "$@" 2>&1 | grep native | sed "s/^/$label /"
}
for round in $(seq "$rounds"); do
    echo "== round $round"
    bench "old HC" "$old"
    bench "new HC paper-order" "$new"
    bench "new HC overlap-actor" "$new" --set vdfp.overlap_actor_update=true
    bench "old Walker" "$old" --config configs/walker2d.toml
    bench "new Walker paper-order" "$new" --config configs/walker2d.toml
done
for algo in ddpg td3 sac ppo; do
    bench "old $algo" "$old" --algo "$algo"
    bench "new $algo" "$new" --algo "$algo"
done
