#!/usr/bin/env bash
# Prints, for each run folder given, the mean training-episode return in the
# phases the authors' curves are compared by (RESULTS.md): pre-training
# (5k, 20k], the actor's first 15k updates (20k, 35k], (20k, 60k],
# (60k, 100k] and the paper's 200k figure (100k, 200k]; then the mean and
# sample std of each column over the runs.
# Usage: scripts/phases.sh RUN_DIR...
set -euo pipefail
echo "| run | (5k, 20k] | (20k, 35k] | (20k, 60k] | (60k, 100k] | (100k, 200k] |"
echo "|---|---:|---:|---:|---:|---:|"
for run in "$@"; do
    awk -F, -v name="$(basename "$run")" '
      function add(p, lo, hi) { if ($1 > lo && $1 <= hi) { s[p] += $3; n[p]++ } }
      NR > 1 { add(1, 5000, 20000); add(2, 20000, 35000); add(3, 20000, 60000); add(4, 60000, 100000); add(5, 100000, 200000) }
      END { printf "| %s |", name; for (p = 1; p <= 5; p++) printf " %s |", (n[p] ? sprintf("%.0f", s[p] / n[p]) : "-"); printf "\n" }
    ' <(gzip -dcf "$run/metrics.csv" 2>/dev/null || gzip -dc "$run/metrics.csv.gz")
done | awk -F'|' '
  { print; for (p = 3; p <= 7; p++) if ($p ~ /[0-9]/) { x[p, ++k[p]] = $p + 0 } }
  END { printf "| mean +- sample std |"
        for (p = 3; p <= 7; p++) { m = 0; for (i = 1; i <= k[p]; i++) m += x[p, i]; m /= k[p]
          v = 0; for (i = 1; i <= k[p]; i++) v += (x[p, i] - m) ^ 2; sd = k[p] > 1 ? sqrt(v / (k[p] - 1)) : 0
          printf " %.0f +- %.0f |", m, sd }
        printf "\n" }'
