#!/usr/bin/env bash
# Prints a run's learning curve as a Markdown table: per 10k-step bin, the
# mean training-episode return (undiscounted, with exploration noise, as the
# paper plots) and the deterministic evaluation at the bin's end; then the
# mean training return over steps (100k, 200k], the paper's 200k figure.
# Usage: scripts/curve.sh RUN_DIR [BIN]   (its metrics.csv, or metrics.csv.gz as committed runs keep it)
set -euo pipefail
run="$1"; bin="${2:-10000}"
echo "| steps | episodes | mean training return | evaluation (mean +- std) |"
echo "|---:|---:|---:|---:|"
awk -F, -v bin="$bin" -v evalfile="$run/eval.csv" '
  BEGIN { while ((getline line < evalfile) > 0) { split(line, f, ","); if (f[1] ~ /^[0-9]+$/) ev[f[1]] = sprintf("%.0f +- %.0f", f[2], f[3]) } }
  NR > 1 { b = int(($1 - 1) / bin); s[b] += $3; n[b]++; if (b > maxb) maxb = b
           if ($1 > 100000 && $1 <= 200000) { late += $3; nl++ } }
  END { for (i = 0; i <= maxb; i++) { e = ((i + 1) * bin in ev) ? ev[(i + 1) * bin] : "-"
          printf "| %dk | %d | %.1f | %s |\n", (i + 1) * bin / 1000, n[i], (n[i] ? s[i] / n[i] : 0), e }
        if (nl) printf "\nmean training return over steps (100k, 200k]: %.1f (%d episodes)\n", late / nl, nl }
' <(gzip -dcf "$run/metrics.csv" 2>/dev/null || gzip -dc "$run/metrics.csv.gz")
