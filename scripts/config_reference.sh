#!/usr/bin/env bash
# Writes docs/configuration.md: every config key with its default and what
# it means, as `vdfp-gpu train --print-config --explain` prints it (the
# meanings are the doc comments of the config structs; tests/cli.rs checks
# the file is current).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
BIN="${VDFP_GPU:-target/release/vdfp-gpu}"
{
    cat <<'HEAD'
# Configuration reference

A run's config is one TOML document: the embedded default (VDFP on
HalfCheetah-v5 with the paper's settings), then `--config FILE`, then each
`--set key=value`, in that order. Every key is checked: a misspelt one is
an error naming the nearest valid key, and out-of-range values name the
key. `[env]` picks the task and the reward delay (`none`, `sum:D` for
setting 1, `lag:D` for setting 2); `[env.params]` takes Gymnasium's keyword
arguments (`ctrl_cost_weight`, `healthy_z_range`, `reset_noise_scale`,
`frame_skip`, ...) and `time_feature`; each algorithm has its own section,
read when `algo` names it; `[run]` sets logging, evaluation and
checkpoints. What each algorithm's settings mean: [algorithms.md](algorithms.md).
`preset = "authors"` changes the defaults of the settings in which the
authors' code differs from the paper (listed in algorithms.md, "Two
presets"); keys you set yourself still win over it.
Above each key is what it means, with its valid range and units; keys
that are unset by default (`seeds`, each task setting of `[env.params]`,
`run.stop_at_return`, `sac.target_entropy`) are listed as comments at the
end of their section.

Every key and its default (`vdfp-gpu train --print-config --explain`;
regenerate this page with `bash scripts/config_reference.sh`):

```toml
HEAD
    "$BIN" train --print-config --explain
    echo '```'
} > docs/configuration.md
echo "wrote docs/configuration.md"
