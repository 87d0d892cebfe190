"""Checks, with TensorBoard's own reader, that a run folder's event files
hold exactly the scalars of its metrics.csv and eval.csv (same tags, same
steps, the same values in float32). Prints what it compared; exits 1 on the
first difference."""
import csv
import sys

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

run = sys.argv[1]
acc = EventAccumulator(run, size_guidance={"scalars": 0})
acc.Reload()
tags = set(acc.Tags()["scalars"])

expected = {}
for name in ("metrics.csv", "eval.csv"):
    with open(f"{run}/{name}") as f:
        for row in csv.DictReader(f):
            for key, cell in row.items():
                if key in ("step", "wall_time") or cell == "":
                    continue
                expected.setdefault(key, []).append((int(row["step"]), np.float32(float(cell))))

if set(expected) != tags:
    sys.exit(f"tags differ: only in the CSVs {sorted(set(expected) - tags)}, only in the events {sorted(tags - set(expected))}")
points = 0
for tag, want in expected.items():
    got = [(e.step, np.float32(e.value)) for e in acc.Scalars(tag)]
    if got != want:
        first = next((i for i, (g, w) in enumerate(zip(got, want)) if g != w), min(len(got), len(want)))
        sys.exit(f"{tag}: {len(got)} events, {len(want)} CSV rows; first difference at {first}: "
                 f"{got[first] if first < len(got) else None} vs {want[first] if first < len(want) else None}")
    points += len(want)
print(f"{len(expected)} tags and {points} points match")
