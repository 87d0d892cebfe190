"""Runs an exported actor in ONNX Runtime. Writes COUNT random observations
of the model's input width to OBS (JSON lines), then prints the model's
action for each as a JSON line."""
import json
import sys

import numpy as np
import onnxruntime as ort

model, obs_path, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
(inp,) = session.get_inputs()
width = inp.shape[1]
rng = np.random.default_rng(7)
obs = rng.normal(0.0, 0.2, size=(count, width)).astype(np.float32)
with open(obs_path, "w") as f:
    for row in obs:
        f.write(json.dumps([float(x) for x in row]) + "\n")
(actions,) = session.run(["action"], {inp.name: obs})
for row in actions:
    print(json.dumps([float(x) for x in row]))
