#!/usr/bin/env bash
# Regenerates every figure and table of RESULTS.md from the runs under
# results/: `vdfp-gpu report` on each experiment folder, writing its
# report/ folder (training and evaluation curves as PNG and SVG, results.md
# and results.csv with bootstrap confidence intervals).
#   VDFP_GPU   the vdfp-gpu binary (default: target/release/vdfp-gpu, built if missing)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
BIN="${VDFP_GPU:-target/release/vdfp-gpu}"
[ -x "$BIN" ] || cargo build --release
report() { "$BIN" report "$@"; }
# The main figure and delay panels: runs grouped by what their configs change (task, algorithm),
# beside the authors' numbers for the suite run of the same config.
for suite in main delay1 delay2; do
    if [ -d "results/$suite" ]; then report "results/$suite" --published "$suite"; fi
done
# The ablation table: one series per variant folder; `vdfp` links to the main figure's VDFP runs.
report results/ablation --group-by folder --published ablation
# The 200k study and the quick task: one series per folder (variants recorded by earlier versions).
report results/halfcheetah_200k --group-by folder
report results/quick/invertedpendulum --group-by folder
